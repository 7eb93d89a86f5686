"""The simulator's skills: the body contract (`observe`, `act`, `drive`) plus sim-only `reset` and `truth`.

Every call runs on the simulator's one thread (it owns the GL context and the body), so calls
never interleave inside the simulator.
"""

from __future__ import annotations

import math

from agentvln.services.sim.state import SimState
from agentvln.shared.contracts.body import (ActMotion, ActRequest, ActResult, BodyError, DriveOutcome, DrivenVelocity,
                                            DriveRequest, DriveResult, Observation,
                                            ObserveRequest, observation)
from agentvln.shared.contracts.sim import (ResetRequest, ResetResult, SimError, TopdownRequest, TopdownResult, Truth,
                                           TruthRequest)
from agentvln.shared.files import FileRefused, FileTooLarge
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("sim")


def _state(ctx: SkillContext) -> SimState:
    return ctx.state  # type: ignore[no-any-return]


@skills.skill(tau=Tau.PERCEPTION)
async def observe(request: ObserveRequest, ctx: SkillContext) -> Observation:
    """The latest RGB-D frame with camera intrinsics and pose (camera to world), and the body state."""
    state = _state(ctx)

    def run() -> Observation:
        if request.seq is not None:
            frame = state.world.held_frame(request.seq)
            if frame is None:
                raise SkillError(BodyError.STALE_FRAME, f"frame {request.seq} is no longer held (the last "
                                 f"{state.world.recent.maxlen} rendered are; the newest is {state.world.seq})")
            if request.instances and frame.instance is None:
                raise SkillError(BodyError.STALE_FRAME, f"frame {request.seq} was rendered without instance ids")
        else:
            frame = state.world.observe(instances=request.instances)
        assert state.world.scene is not None
        categories = state.world.scene.instance_categories() if request.instances else None
        return observation(frame, state.body_state(), request, categories)

    return await state.run(run)


@skills.skill(tau=Tau.PLANNING)
async def act(request: ActRequest, ctx: SkillContext) -> ActResult:
    """Execute one motion primitive on the body (forward metres or turn degrees), with collision."""
    state = _state(ctx)
    await state.ensure_estop_known()
    state.refuse_if_estopped()
    if request.action == "forward" or request.forward is not None:
        action, amount = "forward", request.forward
    else:
        action = "turn"
        if request.turn is not None:
            amount = math.radians(request.turn)
        else:
            amount = state.world.turn_step * (1 if request.action == "left" else -1)

    def run() -> ActResult:
        result = state.world.act(action, amount)
        return ActResult(moved=result.moved, turned=math.degrees(result.turned), collided=result.collided,
                         state=state.body_state())

    result = await state.run(run)
    state.publish_command(request, ActMotion(moved=result.moved, turned=result.turned, collided=result.collided))
    await state.publish_after_motion()
    return result


@skills.skill(tau=Tau.PLANNING)
async def drive(request: DriveRequest, ctx: SkillContext) -> DriveResult:
    """Velocity mode: hold (v, omega) until the next command; the body stops when commands stop arriving."""
    state = _state(ctx)
    await state.ensure_estop_known()
    state.refuse_if_estopped()
    v, omega, clamped = state.command_velocity(request.v, request.omega)
    state.follower.follow(ctx.commander)  # held until the next command, the deadman, or this caller's loss
    state.publish_command(DrivenVelocity(v=request.v, omega=request.omega), DriveOutcome(v=v, omega=omega, clamped=clamped))
    return DriveResult(v=v, omega=omega, clamped=clamped, deadman_s=state.settings.deadman_s)


@skills.skill(tau=Tau.PLANNING)
async def reset(request: ResetRequest, ctx: SkillContext) -> ResetResult:
    """Load an episode (by id from a file, or by content) or a scene and place the body (simulator only)."""
    state = _state(ctx)

    def run() -> ResetResult:
        world = state.world
        try:
            if request.episode is not None:  # by content: validated (and size-bounded) by the contract
                world.load_episode(request.episode)
            elif request.episode_id is not None:
                path = request.episodes_file or state.settings.episodes_file
                if path is None:
                    raise SkillError(SimError.NO_EPISODES_FILE, "give episodes_file (none is configured)")
                episode = state.episodes.episode(path, str(request.episode_id))
                world.load_episode(episode)
            else:
                assert request.scene_id is not None
                pose = request.pose
                world.load(request.scene_id, pose.x if pose else None, pose.y if pose else None,
                           pose.yaw if pose else 0.0)
        except KeyError as exc:
            raise SkillError(SimError.UNKNOWN_EPISODE, str(exc.args[0])) from None
        except FileRefused as exc:
            raise SkillError(SimError.EPISODES_FILE_REFUSED, f"{exc} (episodes_dirs, or the episodes_file setting)"
                             ) from None
        except FileTooLarge as exc:
            raise SkillError(SimError.EPISODES_FILE_TOO_LARGE, str(exc)) from None
        except ValueError as exc:
            raise SkillError(SimError.BAD_RESET, str(exc)) from None
        assert world.scene is not None
        ep = world.episode
        return ResetResult(scene_id=world.scene.scene_id, episode_id=str(ep.episode_id) if ep else None,
                           instruction=ep.instruction.instruction_text if ep else None, state=state.body_state())

    result = await state.run(run)
    state.stop_velocity()
    await state.publish_after_motion()
    return result


@skills.skill(tau=Tau.PERCEPTION)
async def truth(request: TruthRequest, ctx: SkillContext) -> Truth:
    """Privileged ground truth of the episode (geodesic distance to goal, success, path); never for the brain."""
    state = _state(ctx)
    t = await state.run(lambda: state.world.truth(request.points, request.path, request.navigable))
    return t if request.trajectory else t.model_copy(update={"trajectory": None})


@skills.skill(tau=Tau.PERCEPTION)
async def topdown(request: TopdownRequest, ctx: SkillContext) -> TopdownResult:
    """A top-down picture of the scene with the agent (and optionally its path and the goal), as PNG."""
    state = _state(ctx)

    def run() -> TopdownResult:
        from agentvln.services.sim.topdown import png_bytes, render_topdown

        world = state.world
        body, scene, episode = world.require_body(), world.scene, world.episode
        assert scene is not None
        image = render_topdown(
            scene, pixels_per_metre=request.pixels_per_metre,
            path=body.trajectory if request.trajectory else (), agent=(body.x, body.y, body.yaw),
            reference=episode.reference if (request.reference and episode) else (),
            goal=episode.goal if (request.reference and episode) else None,
            goal_radius=episode.goals[0].radius if (request.reference and episode) else 0.0)
        return TopdownResult(png=png_bytes(image), width=image.shape[1], height=image.shape[0],
                             pixels_per_metre=request.pixels_per_metre)

    return await state.run(run)

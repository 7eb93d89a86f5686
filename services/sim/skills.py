"""The simulator's skills: the body contract (`observe`, `act`, `drive`) plus sim-only `reset` and `truth`.

Every call runs on the simulator's one thread (it owns the GL context and the body), so calls
never interleave inside the simulator.
"""

from __future__ import annotations

import math
from pathlib import Path

from pydantic import BaseModel, Field, field_validator, model_validator

from agentvln.services.sim.state import SimState
from agentvln.services.sim.world import Truth
from agentvln.shared.arrays import Blob
from agentvln.shared.body import ActRequest, ActResult, DriveRequest, DriveResult, Observation, ObserveRequest
from agentvln.shared.messages import BodyState
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("sim")


def _state(ctx: SkillContext) -> SimState:
    return ctx.state  # type: ignore[no-any-return]


@skills.skill(tau=Tau.PERCEPTION)
async def observe(request: ObserveRequest, ctx: SkillContext) -> Observation:
    """The latest RGB-D frame with camera intrinsics and pose (camera to world), and the body state."""
    state = _state(ctx)

    def run() -> Observation:
        frame = state.world.observe(instances=request.instances)
        assert state.world.scene is not None
        categories = state.world.scene.instance_categories() if request.instances else None
        return Observation(frame=frame, state=state.body_state(), categories=categories)

    return await state.run(run)


@skills.skill(tau=Tau.PLANNING)
async def act(request: ActRequest, ctx: SkillContext) -> ActResult:
    """Execute one motion primitive on the body (forward metres or turn degrees), with collision."""
    state = _state(ctx)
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
    state.publish_command("act", request.model_dump(exclude_none=True),
                          result.model_dump(include={"moved", "turned", "collided"}))
    await state.publish_after_motion()
    return result


@skills.skill(tau=Tau.PLANNING)
async def drive(request: DriveRequest, ctx: SkillContext) -> DriveResult:
    """Velocity mode: hold (v, omega) until the next command; the body stops when commands stop arriving."""
    state = _state(ctx)
    state.refuse_if_estopped()
    v, omega, clamped = state.command_velocity(request.v, request.omega)
    state.publish_command("drive", request.model_dump(), {"v": v, "omega": omega, "clamped": clamped})
    return DriveResult(v=v, omega=omega, clamped=clamped, deadman_s=state.settings.deadman_s)


class Pose2D(BaseModel):
    x: float
    y: float
    yaw: float = Field(default=0.0, description="radians")

    @model_validator(mode="after")
    def _finite(self) -> Pose2D:
        if not all(math.isfinite(v) for v in (self.x, self.y, self.yaw)):
            raise ValueError("pose values must be finite")
        return self


class ResetRequest(BaseModel):
    """Load an episode (by id, from ``episodes_file`` or the service's configured file), or a scene and pose."""

    episode_id: str | int | None = None
    episodes_file: str | None = Field(default=None, description="R2R-CE .json(.gz) path readable by the service")
    scene_id: str | None = Field(default=None, description="e.g. apt1-000042")
    pose: Pose2D | None = Field(default=None, description="with scene_id; default: a free spot near the centre")

    @model_validator(mode="after")
    def _one_target(self) -> ResetRequest:
        if (self.episode_id is None) == (self.scene_id is None):
            raise ValueError("give either episode_id or scene_id")
        if self.pose is not None and self.scene_id is None:
            raise ValueError("pose goes with scene_id")
        return self


class ResetResult(BaseModel):
    scene_id: str
    episode_id: str | None
    instruction: str | None
    state: BodyState


@skills.skill(tau=Tau.PLANNING)
async def reset(request: ResetRequest, ctx: SkillContext) -> ResetResult:
    """Load an episode or a scene and place the body (simulator only)."""
    state = _state(ctx)

    def run() -> ResetResult:
        world = state.world
        try:
            if request.episode_id is not None:
                path = request.episodes_file or state.settings.episodes_file
                if path is None:
                    raise SkillError("no_episodes_file", "give episodes_file (none is configured)")
                episode = world.episode_from(Path(path), str(request.episode_id))
                world.load_episode(episode)
            else:
                assert request.scene_id is not None
                pose = request.pose
                world.load(request.scene_id, pose.x if pose else None, pose.y if pose else None,
                           pose.yaw if pose else 0.0)
        except KeyError as exc:
            raise SkillError("unknown_episode", str(exc.args[0])) from None
        except ValueError as exc:
            raise SkillError("bad_reset", str(exc)) from None
        assert world.scene is not None
        ep = world.episode
        return ResetResult(scene_id=world.scene.scene_id, episode_id=str(ep.episode_id) if ep else None,
                           instruction=ep.instruction.instruction_text if ep else None, state=state.body_state())

    result = await state.run(run)
    state.stop_velocity()
    await state.publish_after_motion()
    return result


class TruthRequest(BaseModel):
    trajectory: bool = Field(default=False, description="include the full trajectory")
    points: list[tuple[float, float]] | None = Field(default=None, max_length=1000,
                                                     description="world points to give the goal geodesic of")
    path: bool = Field(default=False, description="include the shortest path from here to the goal")

    @field_validator("points")
    @classmethod
    def _finite_points(cls, value: list[tuple[float, float]] | None) -> list[tuple[float, float]] | None:
        if value is not None and not all(math.isfinite(c) for p in value for c in p):
            raise ValueError("points must be finite")
        return value


@skills.skill(tau=Tau.PERCEPTION)
async def truth(request: TruthRequest, ctx: SkillContext) -> Truth:
    """Privileged ground truth of the episode (geodesic distance to goal, success, path); never for the brain."""
    state = _state(ctx)
    t = await state.run(lambda: state.world.truth(request.points, request.path))
    return t if request.trajectory else t.model_copy(update={"trajectory": None})


class TopdownRequest(BaseModel):
    pixels_per_metre: float = Field(default=50.0, ge=5.0, le=200.0)
    trajectory: bool = Field(default=True, description="draw the path walked so far")
    reference: bool = Field(default=False, description="draw the episode's reference path and goal (privileged)")


class TopdownResult(BaseModel):
    png: Blob = Field(description="PNG image, north (+y) up; base64 in JSON")
    width: int
    height: int
    pixels_per_metre: float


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

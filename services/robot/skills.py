"""The real robot's skills: the body contract (`observe`, `act`, `drive`), as the simulator serves it.

`act` runs a primitive closed-loop on odometry through the velocity gate, so the brain's
fine-grained Forward / Left / Right (self-correction) and the planner's discrete mode work on a
legged base too; `drive` is the planner's velocity mode. Both refuse while the e-stop is latched,
and only one of them moves the robot at a time.
"""

from __future__ import annotations

import math

from agentvln.services.robot.motion import run_primitive
from agentvln.services.robot.state import RobotState
from agentvln.shared.contracts.body import (ActMotion, ActRequest, ActResult, BodyError, DriveOutcome, DrivenVelocity,
                                            DriveRequest, DriveResult, Observation,
                                            ObserveRequest, observation)
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("robot")


def _state(ctx: SkillContext) -> RobotState:
    return ctx.state  # type: ignore[no-any-return]


@skills.skill(tau=Tau.PERCEPTION)
async def observe(request: ObserveRequest, ctx: SkillContext) -> Observation:
    """The newest RGB-D frame (colour, aligned metric depth, real intrinsics, camera pose at capture) and the body state."""
    state = _state(ctx)
    if request.instances:
        raise SkillError(BodyError.NO_INSTANCES, "a real camera has no instance ids (they are a simulator stand-in)")
    frame = state.latest_frame() if request.seq is None else state.held_frame(request.seq)
    return observation(frame, state.body_state(), request)


@skills.skill(tau=Tau.PLANNING)
async def act(request: ActRequest, ctx: SkillContext) -> ActResult:
    """One primitive (forward metres or turn degrees), closed-loop on odometry within the velocity limits."""
    state = _state(ctx)
    await state.ensure_estop_known()
    state.refuse_if_estopped()
    s = state.settings
    if request.action == "forward":
        forward, turn = s.forward_step, 0.0
    elif request.action in ("left", "right"):
        forward, turn = 0.0, math.radians(s.turn_step_deg) * (1 if request.action == "left" else -1)
    else:
        forward, turn = request.forward or 0.0, math.radians(request.turn or 0.0)
    if forward == 0.0 and turn == 0.0:
        return ActResult(moved=0.0, turned=0.0, collided=False, state=state.body_state())
    if state.motion.locked():
        raise SkillError(BodyError.BUSY, "another motion is running on this body")
    async with state.motion:
        try:
            result = await run_primitive(state.gate, state.planar_pose, forward=forward, turn=turn,
                                         speed=min(s.primitive_v, s.max_v), turn_rate=min(s.primitive_omega, s.max_omega),
                                         stop=lambda: ctx.cancelled)  # a cancel, or the caller gone
        except LookupError as exc:
            raise SkillError(BodyError.NO_POSE, str(exc)) from None
        except PermissionError:
            raise SkillError(BodyError.ESTOP, "the e-stop was engaged during the motion") from None
    state.collided = result.collided
    reply = ActResult(moved=result.moved, turned=math.degrees(result.turned), collided=result.collided,
                      state=state.body_state())
    state.publish_command(request, ActMotion(moved=reply.moved, turned=reply.turned, collided=reply.collided))
    state.publish_state(force=True)
    return reply


@skills.skill(tau=Tau.PLANNING)
async def drive(request: DriveRequest, ctx: SkillContext) -> DriveResult:
    """Velocity mode: hold (v, omega), clamped and acceleration-limited, until the next command; the deadman stops it."""
    state = _state(ctx)
    await state.ensure_estop_known()
    state.refuse_if_estopped()
    if state.motion.locked():
        raise SkillError(BodyError.BUSY, "a primitive is running on this body")
    try:
        v, omega, clamped = state.gate.command(request.v, request.omega)
    except PermissionError:
        raise SkillError(BodyError.ESTOP, "the e-stop is engaged; release it before moving") from None
    state.follower.follow(ctx.commander)  # held until the next command, the deadman, or this caller's loss
    state.publish_command(DrivenVelocity(v=request.v, omega=request.omega), DriveOutcome(v=v, omega=omega, clamped=clamped))
    return DriveResult(v=v, omega=omega, clamped=clamped, deadman_s=state.settings.deadman_s)

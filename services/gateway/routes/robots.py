"""Robots: their live skills (from discovery), body state, map, and the e-stop latch."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Response

from agentvln.shared.contracts.perception import MapRequest, MapResult
from agentvln.services.gateway.deps import GatewayState, Mutating, Reading, ReadingMedia, StateDep
from agentvln.services.gateway.models import ErrorBody, EstopRequest, EstopStatus, RobotStatus
from agentvln.shared.skills import SkillCallError, SkillDescription

router = APIRouter(prefix="/v1", tags=["robots"])
Robot = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-.]+$")]
RobotQuery = Annotated[str | None, Query(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-.]+$")]
ERRORS = {401: {"model": ErrorBody}, 404: {"model": ErrorBody}, 503: {"model": ErrorBody}}


def _known(state: GatewayState, robot: str) -> None:
    if robot not in state.hub.brains and robot not in state.hub.body_states and robot != state.settings.robot:
        raise HTTPException(404, f"unknown robot {robot!r} (no brain or body of it has been seen)")


def _estop_status(state: GatewayState, robot: str) -> EstopStatus:
    for row in state.store.estops():
        if row.robot == robot:
            return EstopStatus(robot=robot, engaged=row.engaged, changed=row.changed, reason=row.reason)
    return EstopStatus(robot=robot, engaged=False, changed=None)


@router.get("/robots", dependencies=Reading, response_model=list[RobotStatus])
async def read_robots(state: StateDep) -> list[RobotStatus]:
    """Robots seen on the network: brain liveness, e-stop, latest body state."""
    names = sorted({state.settings.robot, *state.hub.brains, *state.hub.body_states})
    return [RobotStatus(robot=n, brain=state.hub.brains.get(n, False), estop=_estop_status(state, n).engaged,
                        body=state.hub.body_states.get(n)) for n in names]


@router.get("/skills", dependencies=Reading, responses=ERRORS)
async def read_skills(state: StateDep, robot: RobotQuery = None) -> list[SkillDescription]:
    """The robot's live skills with their JSON schemas and tau class (from liveliness discovery)."""
    name = robot or state.settings.robot
    found = await state.hub.client(name).describe_all(timeout=min(3.0, state.settings.skill_timeout_s))
    if not found and robot is not None:
        _known(state, name)
    return found


@router.get("/robots/{robot}/map.png", dependencies=ReadingMedia, responses={
    **ERRORS, 200: {"content": {"image/png": {}}, "description": "occupancy map with the trajectory"}})
async def read_map(robot: Robot, state: StateDep) -> Response:
    """The perception service's occupancy map (north up) with the camera trajectory drawn."""
    _known(state, robot)
    try:
        reply = await state.hub.client(robot).call("perception/map", MapRequest(png=True, trajectory=True),
                                                   output=MapResult, timeout=state.settings.skill_timeout_s)
    except SkillCallError as exc:
        raise HTTPException(503, f"perception/map of {robot}: {exc}") from None
    return Response(bytes(reply.png or b""), media_type="image/png", headers={"Cache-Control": "no-store"})


@router.get("/estop", dependencies=Reading, response_model=list[EstopStatus])
async def read_estops(state: StateDep) -> list[EstopStatus]:
    """The e-stop latch of every robot the gateway has set it for."""
    return [EstopStatus(robot=r.robot, engaged=r.engaged, changed=r.changed, reason=r.reason)
            for r in state.store.estops()]


@router.post("/estop", dependencies=Mutating, response_model=EstopStatus, responses=ERRORS)
async def engage_estop(state: StateDep, body: EstopRequest | None = None) -> EstopStatus:
    """Latch the e-stop: the body stops now and refuses motion until released."""
    body = body or EstopRequest()
    robot = body.robot or state.settings.robot
    latched = state.hub.engage(robot, body.reason)  # published first, recorded after
    return EstopStatus(robot=robot, engaged=True, changed=latched.changed, reason=latched.reason)


@router.delete("/estop", dependencies=Mutating, response_model=EstopStatus, responses=ERRORS)
async def release_estop(state: StateDep, robot: RobotQuery = None) -> EstopStatus:
    """Release the e-stop latch; motion skills work again."""
    name = robot or state.settings.robot
    state.hub.release(name)
    return _estop_status(state, name)

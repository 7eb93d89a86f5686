"""What the planner holds: the body it drives, the e-stop, the one motion allowed at a time."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import TypeVar

import zenoh
from agentvln.services.planner.search import KeepOut
from agentvln.services.planner.settings import PlannerSettings
from agentvln.shared.contracts.body import (BodyError, DriveRequest, DriveResult, Observation, ObserveRequest,
                                            VelocityCommand)
from agentvln.shared.contracts.planner import PlannerError
from agentvln.shared.messages import DEFAULT_GEOMETRY, BodyGeometry, BodyState
from agentvln.shared.skills import SkillCallError, SkillClient, SkillContext, SkillError, SkillReplyError
from agentvln.shared.safety import EstopLatch, refusal_detail
from pydantic import BaseModel, ValidationError

log = logging.getLogger(__name__)
ResultT = TypeVar("ResultT", bound=BaseModel)


class PlannerState:
    def __init__(self, settings: PlannerSettings, session: zenoh.Session) -> None:
        self.settings = settings
        self.session = session
        self.client = SkillClient(session, settings.keys)
        self.latch = EstopLatch(session, settings.keys, self.on_estop, authority=settings.estop_authority)
        self.estop = self.latch.engaged  # latched until the authority's state is heard (estop_authority)
        self.motion = asyncio.Lock()
        self.active: SkillContext | None = None
        self.body_state: BodyState | None = None
        self._keepout = KeepOut(settings.keepout, self.geometry.radius, settings.keepout_margin)
        self._velocity_seq = 0
        # the navigate loop's clock and control-period sleep: a test runs them on virtual time
        self.clock: Callable[[], float] = time.monotonic
        self.sleep: Callable[[float], Awaitable[None]] = asyncio.sleep

    # -- the body's geometry -----------------------------------------------------------------

    @property
    def geometry(self) -> BodyGeometry:
        """The body's radius and steps (from its state), each overridden by a setting that is given."""
        said = self.body_state.geometry if self.body_state is not None else None
        g = said or DEFAULT_GEOMETRY
        s = self.settings
        if s.robot_radius is None and s.forward_step is None and s.turn_step_deg is None:
            return g
        return BodyGeometry(camera_height=g.camera_height, radius=s.robot_radius or g.radius,
                            forward_step=s.forward_step or g.forward_step, turn_step_deg=s.turn_step_deg or g.turn_step_deg)

    @property
    def keepout(self) -> KeepOut:
        """The zones with the disc of the body's radius (rebuilt when a body says another)."""
        radius = self.geometry.radius
        if self._keepout.radius != radius:
            self._keepout = KeepOut(self.settings.keepout, radius, self.settings.keepout_margin)
        return self._keepout

    # -- inputs -------------------------------------------------------------------------------

    def on_estop(self, engaged: bool) -> None:
        self.estop = engaged
        if engaged and self.active is not None:
            self.active.cancel()  # the motion loop ends with reason estop at its next step

    def on_body_state(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValidationError):
            self.body_state = BodyState.model_validate_json(sample.payload.to_bytes())

    # -- motion -------------------------------------------------------------------------------

    def refuse_if_estopped(self) -> None:
        if self.estop:
            raise SkillError(PlannerError.ESTOP, refusal_detail(self.latch))

    @contextlib.asynccontextmanager
    async def exclusive(self, ctx: SkillContext) -> AsyncIterator[None]:
        """Only one motion skill moves the body at a time; a second one is refused, not queued.
        A planner that has not heard the e-stop authority yet asks it first."""
        await self.latch.ensure_known()
        self.refuse_if_estopped()
        if self.motion.locked():
            raise SkillError(PlannerError.BUSY, "another motion skill is running; cancel it or call stop first")
        async with self.motion:
            self.active = ctx
            try:
                yield
            finally:
                self.active = None

    async def body(self, skill: str, request: BaseModel, output: type[ResultT], timeout: float = 10.0) -> ResultT:
        """A body skill's typed result; its e-stop refusal stays ``estop``, any other failure is
        ``body_error`` with the body's own code as ``data.cause``."""
        return await self._call(self.settings.body, skill, request, output, timeout, PlannerError.BODY_ERROR)

    async def drive(self, v: float, omega: float) -> None:
        """One velocity-mode tick: a put on the body's velocity stream (``velocity_transport = stream``:
        no round trip in the control period), or an answered `drive` query (``query``)."""
        if self.settings.velocity_transport == "query":
            await self.body("drive", DriveRequest(v=v, omega=omega), DriveResult)
            return
        self.refuse_if_estopped()
        self._velocity_seq += 1
        command = VelocityCommand(v=v, omega=omega, seq=self._velocity_seq, commander=self.client.commander)
        self.session.put(self.settings.keys.body_velocity, command.model_dump_json(), encoding="application/json")

    async def pose(self) -> BodyState:
        """The body's latest state (from its topic; asked for when none has arrived)."""
        if self.body_state is None:
            self.body_state = (await self.body("observe", ObserveRequest(), Observation)).state
        return self.body_state

    async def perception(self, skill: str, request: BaseModel, output: type[ResultT],
                         timeout: float = 10.0) -> ResultT:
        """A perception skill's typed result; a failure is ``perception_error`` (``data.cause``: its code),
        except a pixel goal's frame that perception no longer holds (``stale_frame``) or a pixel outside it."""
        return await self._call(self.settings.perception, skill, request, output, timeout,
                                PlannerError.PERCEPTION_ERROR)

    async def _call(self, service: str, skill: str, request: BaseModel, output: type[ResultT], timeout: float,
                    failure: PlannerError) -> ResultT:
        try:
            return await self.client.call(f"{service}/{skill}", request, output=output, timeout=timeout)
        except SkillReplyError as exc:
            if exc.code in _KEPT_CODES:
                raise SkillError(exc.code, exc.detail) from None
            raise SkillError(failure, str(exc), data={"cause": exc.code}) from None
        except SkillCallError as exc:  # no reply, a timeout, an undecodable reply
            raise SkillError(failure, str(exc), data={"cause": type(exc).__name__}) from None


_KEPT_CODES = frozenset({BodyError.ESTOP.value, PlannerError.STALE_FRAME.value, PlannerError.PIXEL_OUT_OF_IMAGE.value})
"""Callee codes the planner replies with as they are: the caller acts on them (an e-stop ends a task,
a stale frame asks for a new decision)."""


@contextlib.asynccontextmanager
async def planner_lifespan(settings: PlannerSettings, session: zenoh.Session) -> AsyncIterator[PlannerState]:
    state = PlannerState(settings, session)
    keys = settings.keys
    await state.latch.start()
    subs = [session.declare_subscriber(keys.body_state, zenoh.handlers.Callback(state.on_body_state, indirect=False))]
    try:
        yield state
    finally:
        for sub in subs:
            sub.undeclare()
        await state.latch.close()

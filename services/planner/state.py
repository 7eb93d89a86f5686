"""What the planner holds: the body it drives, the e-stop, the one motion allowed at a time."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator
from typing import Any

import zenoh
from agentvln.services.planner.search import KeepOut
from agentvln.services.planner.settings import PlannerSettings
from agentvln.shared.messages import BodyState
from agentvln.shared.skills import SkillCallError, SkillClient, SkillContext, SkillError
from agentvln.shared.zenoh_session import subscribe_estop
from pydantic import ValidationError

log = logging.getLogger(__name__)


class PlannerState:
    def __init__(self, settings: PlannerSettings, session: zenoh.Session) -> None:
        self.settings = settings
        self.session = session
        self.client = SkillClient(session, settings.keys)
        self.estop = False
        self.motion = asyncio.Lock()
        self.active: SkillContext | None = None
        self.body_state: BodyState | None = None
        self.candidates: dict[str, Any] | None = None
        self.keepout = KeepOut(settings.keepout, settings.robot_radius, settings.keepout_margin)

    # -- inputs -------------------------------------------------------------------------------

    def on_estop(self, engaged: bool) -> None:
        self.estop = engaged
        if engaged and self.active is not None:
            self.active.cancel()  # the motion loop ends with reason estop at its next step

    def on_body_state(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValidationError):
            self.body_state = BodyState.model_validate_json(sample.payload.to_bytes())

    def on_candidates(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            self.candidates = json.loads(sample.payload.to_bytes())

    # -- motion -------------------------------------------------------------------------------

    def refuse_if_estopped(self) -> None:
        if self.estop:
            raise SkillError("estop", "the e-stop is engaged; release it before moving")

    @contextlib.asynccontextmanager
    async def exclusive(self, ctx: SkillContext) -> AsyncIterator[None]:
        """Only one motion skill moves the body at a time; a second one is refused, not queued."""
        self.refuse_if_estopped()
        if self.motion.locked():
            raise SkillError("busy", "another motion skill is running; cancel it or call stop first")
        async with self.motion:
            self.active = ctx
            try:
                yield
            finally:
                self.active = None

    async def body(self, skill: str, request: dict[str, Any], timeout: float = 10.0) -> Any:
        try:
            return await self.client.call(f"{self.settings.body}/{skill}", request, timeout=timeout)
        except SkillCallError as exc:  # the body's own e-stop refusal keeps its code; anything else is body_error
            raise SkillError("estop" if getattr(exc, "code", None) == "estop" else "body_error", str(exc)) from None

    async def pose(self) -> BodyState:
        """The body's latest state (from its topic; asked for when none has arrived)."""
        if self.body_state is None:
            reply = await self.body("observe", {})
            self.body_state = BodyState.model_validate(reply["state"])
        return self.body_state

    async def perception(self, skill: str, request: dict[str, Any], timeout: float = 10.0) -> Any:
        try:
            return await self.client.call(f"{self.settings.perception}/{skill}", request, timeout=timeout)
        except SkillCallError as exc:
            raise SkillError("perception_error", str(exc)) from None


@contextlib.asynccontextmanager
async def planner_lifespan(settings: PlannerSettings, session: zenoh.Session) -> AsyncIterator[PlannerState]:
    state = PlannerState(settings, session)
    keys = settings.keys
    subs = [subscribe_estop(session, keys.estop, state.on_estop),
            session.declare_subscriber(keys.body_state, zenoh.handlers.Callback(state.on_body_state, indirect=False)),
            session.declare_subscriber(keys.candidates, zenoh.handlers.Callback(state.on_candidates, indirect=False))]
    try:
        yield state
    finally:
        for sub in subs:
            sub.undeclare()

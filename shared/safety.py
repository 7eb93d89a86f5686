"""A service's view of the latched e-stop: engaged by anyone at once, released only by its authority.

The authority is the gateway: it latches the e-stop behind its token-protected HTTP API, records
every engage it hears on the topic (and sends it again), and serves its state on
``<ns>/<robot>/safety/estop/state``. A body or the planner (``estop_authority = gateway``, the
default) starts latched and refuses motion until that state has been heard (it asks every
``poll_s`` until an answer comes, and once more before a motion); afterwards an engage on
``<ns>/<robot>/safety/estop`` latches at once, and a release on the topic only makes it ask the
authority again: it releases when every answer says released and no engage arrived meanwhile. So
a peer that puts ``false`` (once or continuously) releases nothing, and a restarted service comes
up latched while the authority says engaged. ``estop_authority = none`` is the standalone mode (no
gateway): the service starts released and a release on the topic is honoured as it is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any, Literal

import zenoh
from pydantic import ValidationError

from agentvln.shared.contracts.safety import EstopState, parse_estop_message
from agentvln.shared.keys import Keys
from agentvln.shared.skills.client import gather_replies

log = logging.getLogger(__name__)
Authority = Literal["gateway", "none"]
WAITING = "waiting for the e-stop authority's state (the gateway; estop_authority = none runs without one)"


class EstopLatch:
    """The e-stop as one service sees it; ``on_change(engaged)`` runs on zenoh's thread (an engage: no hop)
    or the event loop (a release, after the authority said so)."""

    def __init__(self, session: zenoh.Session, keys: Keys, on_change: Callable[[bool], None], *,
                 authority: Authority = "gateway", poll_s: float = 0.25, timeout_s: float = 1.0) -> None:
        self.session, self.keys, self.on_change = session, keys, on_change
        self.authority = authority != "none"
        self.poll_s, self.timeout_s = poll_s, timeout_s
        self.engaged = self.authority  # latched until the authority has been heard
        self.known = not self.authority
        self.reason = WAITING if self.authority else ""
        self._lock = threading.Lock()
        self._engages = 0  # engages heard on the topic: a check that started before one does not release
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subscriber: Any = None
        self._poller: asyncio.Task[None] | None = None
        self._checker: asyncio.Task[None] | None = None
        self._again = False

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._subscriber = self.session.declare_subscriber(
            self.keys.estop, zenoh.handlers.Callback(self._on_sample, indirect=False))
        if self.authority:
            self._poller = asyncio.create_task(self._poll_until_known())

    async def close(self) -> None:
        for task in (self._poller, self._checker):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        if self._subscriber is not None:
            with contextlib.suppress(zenoh.ZError):
                self._subscriber.undeclare()

    # -- inputs ----------------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """On zenoh's thread: an engage latches now; a release is checked with the authority."""
        try:
            message = parse_estop_message(sample.payload.to_bytes())
        except ValueError as exc:
            log.warning("ignoring %s", exc)
            return
        if message.engaged:
            with self._lock:
                self._engages += 1
            self._set(True, f"engaged on the e-stop topic by {message.source or 'an unnamed peer'}")
        elif not self.authority:
            self._set(False, "")
        elif self._loop is not None and self.engaged:
            with contextlib.suppress(RuntimeError):  # the loop has closed
                self._loop.call_soon_threadsafe(self._check_soon)

    def _set(self, engaged: bool, reason: str) -> None:
        with self._lock:
            changed = engaged != self.engaged
            self.engaged, self.reason = engaged, reason
        if changed:
            log.warning("e-stop %s%s", "ENGAGED" if engaged else "released", f": {reason}" if reason else "")
            self.on_change(engaged)

    def engage(self, reason: str) -> None:
        """This service engages it itself (``planner/stop {"estop": "engage"}``), before telling the topic."""
        with self._lock:
            self._engages += 1
        self._set(True, reason)

    def release_standalone(self) -> bool:
        """Release here at once; only without an authority (True when released)."""
        if self.authority:
            return False
        self._set(False, "")
        return True

    # -- the authority ---------------------------------------------------------------------------

    async def check(self) -> EstopState | None:
        """Ask the authority and take up its state: engaged if any answer says so, released only when
        every answer says released and no engage came meanwhile. None when nobody answered."""
        with self._lock:
            engages = self._engages
        try:
            replies = await gather_replies(lambda h: self.session.get(
                self.keys.estop_state, h, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.timeout_s), self.timeout_s)
        except (asyncio.TimeoutError, zenoh.ZError):
            return None
        states = []
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                states.append(EstopState.model_validate_json(reply.ok.payload.to_bytes()))
            except (ValidationError, ValueError):
                log.warning("ignoring a malformed e-stop state on %s", self.keys.estop_state)
        if not states:
            return None
        engaged = next((s for s in states if s.engaged), None)
        self.known = True
        if engaged is not None:
            self._set(True, f"the e-stop authority says engaged: {engaged.reason or 'no reason given'}")
            return engaged
        with self._lock:
            fresh = self._engages == engages
        if fresh:
            self._set(False, "")
        return states[0]

    async def ensure_known(self) -> None:
        """Before a motion: ask the authority now if its state has not been heard yet."""
        if not self.known:
            await self.check()

    def _check_soon(self) -> None:
        """A release on the topic: one check at a time, one more after it if more releases came."""
        if self._checker is not None and not self._checker.done():
            self._again = True
            return
        self._checker = asyncio.ensure_future(self._checks())

    async def _checks(self) -> None:
        while True:
            self._again = False
            await self.check()
            if not self._again:
                return

    async def _poll_until_known(self) -> None:
        while not self.known:
            await self.check()
            if not self.known:
                await asyncio.sleep(self.poll_s)


def refusal_detail(latch: EstopLatch) -> str:
    """Why a motion is refused, in words."""
    if not latch.known:
        return f"the e-stop is latched: {WAITING}"
    return f"the e-stop is engaged ({latch.reason or 'latched'}); release it through the gateway (DELETE /v1/estop)" \
        if latch.authority else "the e-stop is engaged; release it before moving"

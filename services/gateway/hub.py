"""Where Zenoh meets the HTTP side: task events into SQLite, catching up, e-stop, body state.

Events arrive on ``<ns>/*/task/*/event`` from every robot's brain. Pub/sub drops what nobody
heard, so the hub also asks the brain (`brain/events`) for whatever it missed: gaps in a task's
sequence numbers, tasks left unfinished across a gateway restart, tasks submitted elsewhere.
A brain that vanishes (its liveliness token goes) fails its unfinished tasks after a grace period,
and its robot is told to stop at once.

Anyone on the router can publish on those keys, so a live event is recorded only for a task the
gateway knows or the robot's brain confirms (``brain/get``), of that robot, not after the task's
end, and at most ``max_seq_ahead`` past its last event; beyond that only the brain's own log
(``brain/events``) is believed. What ``brain/events`` and ``brain/list`` answer is the brain's.

The hub is also the e-stop's authority: it latches it per robot (in SQLite, so a restart keeps it),
serves that state on ``<ns>/<robot>/safety/estop/state`` (what bodies and the planner check a
release against), records every engage it hears on the topic from anyone, sends it again, and
answers a release on the topic that it did not make with the engage (docs/security.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import AsyncIterator
from typing import Any, Literal

import zenoh
from pydantic import ValidationError

from agentvln.shared.contracts.brain import (MAX_SEQ, BrainError, EventList, EventsRequest, ListRequest, TaskList,
                                             TaskRef)
from agentvln.services.gateway.metrics import Metrics
from agentvln.services.gateway.settings import GatewaySettings
from agentvln.services.gateway.store import TaskStore
from agentvln.shared.keys import Keys
from agentvln.shared.contracts.brain import DecisionRecord, StateRecord, TaskEvent
from agentvln.shared.contracts.planner import StopRequest, StopResult
from agentvln.shared.contracts.safety import EstopState, parse_estop_message
from agentvln.shared.messages import BodyState, Task, TaskState, estop_payload
from agentvln.shared.skills import SkillCallError, SkillClient, SkillReplyError

log = logging.getLogger(__name__)
GAP_WAIT_S = 3.0  # how long a follower waits for a missing event before moving past it
MAX_CONFIRMING = 16  # brain/get confirmations of unknown task ids in flight; more unknown ids wait for brain/list
DENIED_KEPT = 1024  # task ids a brain said it does not have, remembered so a repeated forgery costs no query
Refused = Literal["unknown_task", "no_brain", "other_robot", "key_mismatch", "after_end", "seq_ahead"]


class EventHub:
    def __init__(self, settings: GatewaySettings, session: zenoh.Session, store: TaskStore, metrics: Metrics) -> None:
        self.settings = settings
        self.session = session
        self.store = store
        self.metrics = metrics
        self.ns = settings.namespace
        self.body_states: dict[str, BodyState] = {}
        self.brains: dict[str, bool] = {}  # robot -> brain alive
        self._brain_tokens: dict[str, set[str]] = {}  # robot -> zids of the brain sessions holding its token
        self._brain_lost: dict[str, float] = {}
        self._signals: dict[str, asyncio.Event] = {}
        self._clients: dict[str, SkillClient] = {}
        self._backfilling: set[str] = set()
        self._confirming: set[str] = set()
        self._denied: OrderedDict[str, None] = OrderedDict()
        self._failing: set[str] = set()  # task ids whose reconciliation raised (logged once each)
        self._tasks: set[asyncio.Task[Any]] = set()
        self._declared: list[Any] = []
        self.loop: asyncio.AbstractEventLoop | None = None
        self._started = time.time()
        # the e-stop latch per robot, read on zenoh's threads (the state queryable, the topic) and written
        # before anything is published, so an answer never lags what the hub has said or heard
        self._estop_lock = threading.Lock()
        self._estops: dict[str, EstopState] = {}

    # -- lifecycle -----------------------------------------------------------------------------

    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        cb = zenoh.handlers.Callback
        for row in self.store.estops():
            self._estops[row.robot] = EstopState(engaged=row.engaged, changed=row.changed, reason=row.reason)
        self._declared = [
            self.session.declare_queryable(f"{self.ns}/*/safety/estop/state", cb(self._on_estop_query, indirect=False)),
            self.session.declare_subscriber(f"{self.ns}/*/safety/estop", cb(self._on_estop_sample, indirect=False)),
            self.session.declare_subscriber(f"{self.ns}/*/task/*/event", cb(self._on_event_sample, indirect=False)),
            self.session.declare_subscriber(f"{self.ns}/*/body/state", cb(self._on_body_sample, indirect=False)),
            self.session.liveliness().declare_subscriber(f"{self.ns}/*/alive/brain/submit/*",
                                                         cb(self._on_brain_sample, indirect=False), history=True),
        ]
        for row in self.store.estops():  # the latch survives a gateway restart
            if row.engaged:
                self.publish_estop(row.robot, True)
        self._spawn(self._sync_forever())
        self._spawn(self._estop_heartbeat())

    async def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        for declared in self._declared:
            with contextlib.suppress(Exception):
                declared.undeclare()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def client(self, robot: str) -> SkillClient:
        if robot not in self._clients:
            self._clients[robot] = SkillClient(self.session, Keys(self.ns, robot))
        return self._clients[robot]

    # -- zenoh callbacks (zenoh's threads) -------------------------------------------------------

    def _on_event_sample(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")  # <ns>/<robot>/task/<id>/event
        payload = sample.payload.to_bytes()
        assert self.loop is not None
        self.loop.call_soon_threadsafe(self._ingest_raw, parts[1], parts[3], payload)

    def _on_body_sample(self, sample: zenoh.Sample) -> None:
        robot = str(sample.key_expr).split("/")[1]
        try:
            state = BodyState.model_validate_json(sample.payload.to_bytes())
        except ValidationError:
            return
        self.body_states[robot] = state

    def _on_brain_sample(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")  # <ns>/<robot>/alive/brain/submit/<zid>
        alive = sample.kind == zenoh.SampleKind.PUT
        assert self.loop is not None
        self.loop.call_soon_threadsafe(self._brain_token, parts[1], parts[-1], alive)

    # -- events ----------------------------------------------------------------------------------

    def _ingest_raw(self, robot: str, key_task: str, payload: bytes) -> None:
        try:
            event = TaskEvent.model_validate_json(payload)
        except ValidationError as exc:
            self.metrics.bad_events.inc()
            log.warning("ignoring a malformed task event from %s: %s", robot, exc.errors()[:1])
            return
        refused = self._refusal(event, robot, key_task)
        if refused is not None:
            self._refuse(refused, event, robot)
            return
        self.ingest(event, robot, live=True)

    def _refusal(self, event: TaskEvent, robot: str, key_task: str) -> Refused | Literal["pending"] | None:
        """Why a live event is not recorded, or None. Unknown tasks are asked about, far seqs fetched."""
        if event.task_id != key_task:
            return "key_mismatch"
        row = self.store.get(event.task_id)
        if row is None:
            if event.task_id in self._denied:
                return "unknown_task"
            self._confirm(robot, event.task_id)
            return "pending"  # if the brain confirms the task, the backfill brings this event from its log
        if row.robot != robot:
            return "other_robot"
        if row.task.state.terminal:
            end = self.store.end_seq(event.task_id)
            if end is not None and event.seq > end:
                return "after_end"
        if event.seq > row.last_seq + self.settings.max_seq_ahead:
            self._spawn(self.backfill(robot, event.task_id))  # the brain's log has it, if it is real
            return "seq_ahead"
        return None

    def _refuse(self, reason: Refused | Literal["pending"], event: TaskEvent, robot: str) -> None:
        if reason == "pending":
            return
        self.metrics.refused_events.labels(reason).inc()
        log.info("not recording event %d of task %s from %s: %s", event.seq, event.task_id, robot, reason)

    def _confirm(self, robot: str, task_id: str) -> None:
        """Ask the robot's brain about a task id the store lacks (once at a time, a bounded number at once)."""
        if task_id in self._confirming or task_id in self._denied or len(self._confirming) >= MAX_CONFIRMING:
            return
        self._confirming.add(task_id)
        self._spawn(self._confirm_task(robot, task_id))

    async def _confirm_task(self, robot: str, task_id: str) -> None:
        try:
            task = await self.client(robot).call("brain/get", TaskRef(task_id=task_id), output=Task,
                                                 timeout=self.settings.skill_timeout_s)
        except (SkillReplyError, ValidationError) as exc:  # unknown_task, or an id no brain could have made
            if isinstance(exc, ValidationError) or exc.code == BrainError.UNKNOWN_TASK:
                self._denied[task_id] = None
                while len(self._denied) > DENIED_KEPT:
                    self._denied.popitem(last=False)
                self.metrics.refused_events.labels("unknown_task").inc()
                log.info("not recording events of task %s from %s: its brain does not know it", task_id, robot)
            return
        except SkillCallError as exc:  # no brain answers for that robot: nothing to believe
            self.metrics.refused_events.labels("no_brain").inc()
            log.info("not recording events of task %s from %s: no brain confirms it (%s)", task_id, robot, exc)
            return
        finally:
            self._confirming.discard(task_id)
        if task.task_id != task_id:
            return
        if self.store.get(task_id) is None:
            self.store.upsert_task(task, robot)
        await self.backfill(robot, task_id)  # the events, from the brain's log
        self.notify(task_id)

    def ingest(self, event: TaskEvent, robot: str, live: bool = False) -> bool:
        row = self.store.get(event.task_id)
        if not self.settings.keep_frames and isinstance(event.data, DecisionRecord):
            event.data.frame_jpeg = None
        if not self.store.add_event(event, robot):
            return False
        self.metrics.observe_event(event, robot, live)
        if row is None or not row.task.instruction:
            self._spawn(self._fetch_record(robot, event.task_id))
        if row is not None and event.seq > row.last_seq + 1:
            self._spawn(self.backfill(robot, event.task_id))
        self.notify(event.task_id)
        return True

    def notify(self, task_id: str) -> None:
        signal = self._signals.pop(task_id, None)
        if signal is not None:
            signal.set()

    def signal(self, task_id: str) -> asyncio.Event:
        """An event set at the next change of this task (take it before reading the store)."""
        return self._signals.setdefault(task_id, asyncio.Event())

    async def _fetch_record(self, robot: str, task_id: str) -> None:
        with contextlib.suppress(SkillCallError):
            task = await self.client(robot).call("brain/get", TaskRef(task_id=task_id), output=Task,
                                                 timeout=self.settings.skill_timeout_s)
            self.store.upsert_task(task, robot)
            self.notify(task_id)

    async def backfill(self, robot: str, task_id: str) -> None:
        """Fetch the events of a task the store lacks from the brain's log."""
        if task_id in self._backfilling:
            return
        self._backfilling.add(task_id)
        try:
            while True:
                seqs = self.store.event_seqs(task_id)
                after = _contiguous_end(seqs)
                try:
                    reply = await self.client(robot).call(
                        "brain/events", EventsRequest(task_id=task_id, after=after, limit=200), output=EventList,
                        timeout=self.settings.skill_timeout_s)
                except SkillReplyError as exc:
                    if exc.code == BrainError.UNKNOWN_TASK:
                        self._orphan(robot, task_id, "error: the brain no longer knows this task (it restarted)")
                    return
                for event in reply.events:
                    if event.task_id == task_id:
                        self.ingest(event, robot)
                if reply.task.task_id == task_id:
                    self.store.upsert_task(reply.task, robot)
                self.notify(task_id)
                if not reply.more:
                    return
        except SkillCallError as exc:
            log.info("cannot catch up task %s yet: %s", task_id, exc)
        finally:
            self._backfilling.discard(task_id)

    def _orphan(self, robot: str, task_id: str, reason: str) -> None:
        """End a task whose brain is gone, with an event of the gateway's own (data.source = gateway)."""
        row = self.store.get(task_id)
        if row is None or row.task.state.terminal:
            return
        if row.last_seq >= MAX_SEQ:  # no seq left for an event (a row of a release that did not bound them)
            self.store.end_task(task_id, TaskState.FAILED, reason)
            self.notify(task_id)
            log.warning("task %s failed: %s", task_id, reason)
            return
        event = TaskEvent(task_id=task_id, seq=row.last_seq + 1, kind="state", state=TaskState.FAILED,
                          message=reason, data=StateRecord(source="gateway"))
        self.ingest(event, robot)
        log.warning("task %s failed: %s", task_id, reason)

    # -- reconciliation ------------------------------------------------------------------------

    async def sync_once(self) -> None:
        for robot, alive in list(self.brains.items()):
            if alive:
                await self._discover(robot)
        now = time.time()
        for row in self.store.unfinished():
            try:
                await self._reconcile(row.robot, row.task.task_id, row.updated, now)
            except Exception:  # noqa: BLE001 - one task's failure must not hold up the others
                if row.task.task_id not in self._failing:
                    self._failing.add(row.task.task_id)
                    log.exception("reconciling task %s failed (said once; the others go on)", row.task.task_id)

    async def _reconcile(self, robot: str, task_id: str, updated: float, now: float) -> None:
        if self.brains.get(robot):
            if now - updated > self.settings.sync_interval_s:  # quiet: something may have been missed
                await self.backfill(robot, task_id)
        elif now - self._brain_lost.get(robot, self._started) > self.settings.brain_grace_s:
            self._orphan(robot, task_id, f"error: the brain of {robot} went away")

    async def _discover(self, robot: str) -> None:
        """Tasks the brain has that the store does not (submitted while the gateway was away)."""
        try:
            reply = await self.client(robot).call("brain/list", ListRequest(limit=100), output=TaskList,
                                                  timeout=self.settings.skill_timeout_s)
        except SkillCallError:
            return
        for task in reply.tasks:
            row = self.store.get(task.task_id)
            if row is None or (not row.task.state.terminal and task.state.terminal) or not row.task.instruction:
                self.store.upsert_task(task, robot)
                await self.backfill(robot, task.task_id)

    async def _sync_forever(self) -> None:
        while True:
            try:
                await self.sync_once()
            except Exception:  # reconciliation must never stop
                log.exception("task reconciliation failed")
            await asyncio.sleep(self.settings.sync_interval_s)

    async def brain_alive(self, robot: str) -> bool:
        """Known alive, or found alive now (the liveliness history may not have arrived yet)."""
        if self.brains.get(robot):
            return True
        refs = await self.client(robot).list_skills(timeout=0.5)
        alive = any(ref.service == "brain" and ref.name == "submit" for ref in refs)
        if alive:
            self.brains[robot] = True
        return alive

    def _brain_token(self, robot: str, zid: str, alive: bool) -> None:
        """One brain session's token came or went: a restarted brain's new token may arrive before
        the old one's lease ends, so the robot's brain is alive while any of its tokens is."""
        tokens = self._brain_tokens.setdefault(robot, set())
        (tokens.add if alive else tokens.discard)(zid)
        if bool(tokens) != bool(self.brains.get(robot)):
            self._brain_changed(robot, bool(tokens))

    def _brain_changed(self, robot: str, alive: bool) -> None:
        self.brains[robot] = alive
        if alive:
            self._brain_lost.pop(robot, None)
            self._spawn(self._discover(robot))
        else:
            self._brain_lost[robot] = time.time()
            if any(row.robot == robot for row in self.store.unfinished()):
                self._spawn(self._stop_motion(robot))

    async def _stop_motion(self, robot: str) -> None:
        """A brain with a task under way vanished: stop its robot now (the planner also stops by itself
        when its commander goes; this covers a planner that does not watch, or a brain that lingers)."""
        try:
            reply = await self.client(robot).call(f"{self.settings.planner}/stop", StopRequest(), output=StopResult,
                                                  timeout=self.settings.skill_timeout_s)
        except SkillCallError as exc:
            log.warning("the brain of %s went away mid-task and %s/stop failed: %s", robot, self.settings.planner, exc)
            return
        log.warning("the brain of %s went away mid-task: %s/stop sent (a motion was %s)", robot,
                    self.settings.planner, "running" if reply.stopped else "not running")

    # -- e-stop ----------------------------------------------------------------------------------

    def publish_estop(self, robot: str, engaged: bool) -> None:
        self.session.put(Keys(self.ns, robot).estop, estop_payload(engaged, source="gateway"),
                         encoding="application/json")

    def estop_state(self, robot: str) -> EstopState:
        with self._estop_lock:
            return self._estops.get(robot) or EstopState(engaged=False)

    def _latch(self, robot: str, engaged: bool, reason: str) -> EstopState:
        state = EstopState(engaged=engaged, changed=time.time(), reason=reason)
        with self._estop_lock:
            self._estops[robot] = state
        return state

    def engage(self, robot: str, reason: str) -> EstopState:
        """Latch (the HTTP API, or an engage heard on the topic): the state first, then the topic, then the store."""
        state = self._latch(robot, True, reason)
        self.publish_estop(robot, True)
        self.store.set_estop(robot, True, reason)
        return state

    def release(self, robot: str) -> EstopState:
        """Release (the HTTP API only): bodies and the planner check the state this now answers."""
        state = self._latch(robot, False, "released")
        self.store.set_estop(robot, False, "released")
        self.publish_estop(robot, False)
        return state

    def _on_estop_query(self, query: zenoh.Query) -> None:
        """On zenoh's thread: the latched state of the robot the key names."""
        try:
            robot = str(query.key_expr).split("/")[1]
            query.reply(query.key_expr, self.estop_state(robot).model_dump_json(), encoding="application/json")
        except Exception:  # never leave a query unanswered by an exception
            log.exception("answering %s failed", query.key_expr)
        finally:
            query.drop()

    def _on_estop_sample(self, sample: zenoh.Sample) -> None:
        """On zenoh's thread: an engage from anyone is latched here at once (so the state answers it
        before any release check can ask); a release the hub did not make is answered with the engage."""
        robot = str(sample.key_expr).split("/")[1]
        try:
            message = parse_estop_message(sample.payload.to_bytes())
        except ValueError:
            return
        current = self.estop_state(robot)
        assert self.loop is not None
        if message.engaged and not current.engaged:
            reason = f"engaged on the e-stop topic by {message.source or 'an unnamed peer'}"
            self._latch(robot, True, reason)
            self.loop.call_soon_threadsafe(self._peer_engaged, robot, reason)
        elif not message.engaged and current.engaged:
            self.loop.call_soon_threadsafe(self._refuse_release, robot, message.source)

    def _peer_engaged(self, robot: str, reason: str) -> None:
        if self.estop_state(robot).engaged:  # not released through the API since
            log.warning("e-stop of %s %s: recorded and sent again", robot, reason)
            self.engage(robot, reason)

    def _refuse_release(self, robot: str, source: str | None) -> None:
        if self.estop_state(robot).engaged:
            log.warning("a release of %s's e-stop on the topic (by %s) was not the gateway's: engaging again",
                        robot, source or "an unnamed peer")
            self.publish_estop(robot, True)

    async def _estop_heartbeat(self) -> None:
        """Zenoh does not latch: re-send an engaged e-stop so a body that (re)starts late gets it too."""
        while True:
            await asyncio.sleep(self.settings.estop_repeat_s)
            with self._estop_lock:
                engaged = [robot for robot, state in self._estops.items() if state.engaged]
            for robot in engaged:
                self.publish_estop(robot, True)

    # -- following -------------------------------------------------------------------------------

    async def follow(self, task_id: str, after: int, *, live: bool = True,
                     idle_s: float = 15.0) -> AsyncIterator[TaskEvent | None]:
        """A task's events in order after ``after``, then live ones until it ends.

        Yields None after ``idle_s`` without events (the caller sends a keep-alive). A missing
        event is waited for ``GAP_WAIT_S`` (the backfill usually brings it) before moving on.
        """
        gap_since: float | None = None
        while True:
            signal = self.signal(task_id)
            events = self.store.events_after(task_id, after)
            wait_s = idle_s
            if events and events[0].seq != after + 1:
                gap_since = gap_since or time.monotonic()
                waited = time.monotonic() - gap_since
                ready, wait_s = (events, idle_s) if waited >= GAP_WAIT_S else ([], GAP_WAIT_S - waited)
            else:
                ready = _contiguous_prefix(events, after)
            if ready:
                gap_since = None
                for event in ready:
                    yield event
                    after = event.seq
                    if event.kind == "state" and event.state is not None and event.state.terminal:
                        return
                continue
            row = self.store.get(task_id)
            if row is None or (not events and (not live or (row.task.state.terminal and row.last_seq <= after))):
                return
            try:
                await asyncio.wait_for(signal.wait(), timeout=wait_s)
            except asyncio.TimeoutError:
                if not events:
                    yield None


def _contiguous_prefix(events: list[TaskEvent], after: int) -> list[TaskEvent]:
    out = []
    for event in events:
        if event.seq != after + 1 + len(out):
            break
        out.append(event)
    return out


def _contiguous_end(seqs: list[int]) -> int:
    """The last seq of the unbroken run 0, 1, 2, ... (-1 when 0 is missing)."""
    end = -1
    for seq in seqs:
        if seq != end + 1:
            break
        end = seq
    return end

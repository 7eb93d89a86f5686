"""Serving skills as Zenoh queryables, from an asyncio event loop and a pool of worker threads.

Zenoh hands each query to a tiny callback on its own thread; the callback only hands the work
over, so many queries are in flight at once (a plain callback queryable serialises them on its one
callback thread: docs/skill-protocol.md). Queries of ``async def`` skills go to the service's event
loop; queries of plain ``def`` skills (blocking or CPU-heavy handlers) go straight to a worker
thread, which decodes, validates, runs the handler, encodes and replies with no event loop in
between. Either way a call costs one thread hand-over, and no handler, slow or blocking, ever runs
on zenoh's own thread (that would stall the whole session). Every query is answered
exactly once - a reply or a JSON ``reply_err`` - and then finalised, so a caller never waits for a
reply that is not coming. Large replies are staged in zenoh's shared memory when it is on
(``zenoh_session.outgoing``).

Work per request is bounded before it starts (docs/security.md): the payload's size is checked
before it is copied; every call, async or def, first takes one of ``max_concurrency`` slots (at
most ``max_queued`` more wait for one, the rest are answered ``overloaded``); only then is the
payload decoded, with bounded items and depth (``codec.decode``), and a large payload of an async
skill is decoded on a decode thread, not on the event loop its control loops share.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import queue
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import zenoh
from pydantic import BaseModel, ValidationError
from pydantic_core import to_jsonable_python

from agentvln.shared.codec import (
    DEFAULT_MAX_DEPTH,
    DEFAULT_MAX_ITEMS,
    DEFAULT_MAX_PAYLOAD_BYTES,
    CodecError,
    Encoding,
    check_size,
    decode,
    encode_message,
    parse_encoding,
)
from agentvln.shared.keys import Keys, check_segment
from agentvln.shared.skills.commanders import Commanders
from agentvln.shared.skills.declare import Skill, SkillContext
from agentvln.shared.skills.errors import SkillError
from agentvln.shared.skills.protocol import (
    PARAM_CALL_ID,
    PARAM_CANCEL,
    PARAM_COMMANDER,
    PARAM_DESCRIBE,
    CancelReply,
    ErrorCode,
    ProgressEvent,
    SkillErrorBody,
    Tau,
)
from agentvln.shared.zenoh_session import outgoing

log = logging.getLogger(__name__)
_JSON = zenoh.Encoding.APPLICATION_JSON
_ZENOH_ENCODING = {Encoding.JSON: _JSON, Encoding.MSGPACK: zenoh.Encoding(Encoding.MSGPACK.value)}
INLINE_DECODE_MAX_BYTES = 8 * 1024
"""An async skill's payload up to this size is decoded on the event loop (a millisecond at most:
no hand-over for the small calls that are most of them); a larger one on a decode thread."""
_Prepared = tuple[Encoding, BaseModel, SkillContext]


class _Reply:
    """One query's single answer; the first reply wins, later ones are dropped.

    It also holds the call's concurrency slot, if it took one: ``release()`` gives it back (once).
    """

    def __init__(self, query: zenoh.Query, key: zenoh.KeyExpr) -> None:
        self.query = query
        self.key = key
        self._lock = threading.Lock()
        self._done = False
        self._release: Callable[[], None] | None = None

    def hold(self, release: Callable[[], None]) -> None:
        self._release = release

    def release(self) -> None:
        with self._lock:
            release, self._release = self._release, None
        if release is not None:
            release()

    def _claim(self) -> bool:
        with self._lock:
            if self._done:
                return False
            self._done = True
            return True

    def ok(self, payload: bytes | zenoh.ZBytes, encoding: Encoding) -> None:
        if self._claim():
            try:
                self.query.reply(self.key, payload, encoding=_ZENOH_ENCODING[encoding])
            finally:
                self.query.drop()

    def err(self, code: str, detail: str = "", data: dict[str, Any] | None = None) -> None:
        if self._claim():
            try:
                body = SkillErrorBody(error=code, detail=detail, data=data).model_dump_json(exclude_none=True)
            except ValidationError:  # extras that are not JSON: the error still goes out, without them
                body = SkillErrorBody(error=code, detail=detail).model_dump_json(exclude_none=True)
            try:
                self.query.reply_err(body, encoding=_JSON)
            finally:
                self.query.drop()


def _call_id(given: str | None) -> str:
    if not given:
        return uuid.uuid4().hex
    try:
        return check_segment(given, "call_id")
    except ValueError as exc:
        raise SkillError(ErrorCode.BAD_PARAMETERS.value, str(exc)) from None


class _Admission:
    """At most ``slots`` calls run at once and at most ``queued`` more wait, first come first
    served; the rest are refused at once. Thread-safe: zenoh threads enter, any thread leaves.

    A waiting call holds only its zenoh query (its payload is not copied or decoded until it runs).
    """

    def __init__(self, slots: int, queued: int) -> None:
        self._lock = threading.Lock()
        self._free = slots
        self._queued = queued
        self._waiting: deque[tuple[Callable[[], None], _Reply]] = deque()

    def enter(self, start: Callable[[], None], reply: _Reply) -> bool:
        """Run ``start`` now or once a slot frees up (it must not raise); False: refused."""
        with self._lock:
            if self._free <= 0:
                if len(self._waiting) >= self._queued:
                    return False
                self._waiting.append((start, reply))
                return True
            self._free -= 1
        start()
        return True

    def leave(self) -> None:
        """A call ended: its slot goes to the first waiting call, or back to the pool."""
        with self._lock:
            if not self._waiting:
                self._free += 1
                return
            start, _ = self._waiting.popleft()
        start()

    def drain(self) -> list[_Reply]:
        """Take every waiting call out (on close), for the caller to answer."""
        with self._lock:
            waiting = [reply for _, reply in self._waiting]
            self._waiting.clear()
        return waiting


class _Workers(concurrent.futures.Executor):
    """Worker threads for def handlers, as daemons.

    ``ThreadPoolExecutor`` joins its threads at interpreter exit, so one handler that never returns
    would keep a stopped service alive; here ``close()`` answers such a call with shutting_down and
    the process exits without waiting for it.
    """

    def __init__(self, max_workers: int, name: str) -> None:
        self._max = max_workers
        self._name = name
        self._work: queue.SimpleQueue[tuple[concurrent.futures.Future[Any], Callable[[], Any]] | None]
        self._work = queue.SimpleQueue()
        self._idle = threading.Semaphore(0)
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._closed = False

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[Any]:
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise RuntimeError("cannot schedule new work after shutdown")
            self._work.put((future, lambda: fn(*args, **kwargs)))
            if not self._idle.acquire(timeout=0) and len(self._threads) < self._max:
                thread = threading.Thread(target=self._run, name=f"{self._name}_{len(self._threads)}", daemon=True)
                thread.start()
                self._threads.append(thread)
        return future

    def _run(self) -> None:
        while (item := self._work.get()) is not None:
            future, call = item
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(call())
                except BaseException as exc:  # the future carries it to whoever waits
                    future.set_exception(exc)
            del item, future, call
            self._idle.release()

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            self._closed = True
            if cancel_futures:
                while True:
                    try:
                        item = self._work.get_nowait()
                    except queue.Empty:
                        break
                    if item is not None:
                        item[0].cancel()
            for _ in self._threads:
                self._work.put(None)
        if wait:
            for thread in self._threads:
                thread.join()


class SkillServer:
    """Serves a set of skills for one robot until ``close()``."""

    def __init__(self, session: zenoh.Session, keys: Keys, skills: Iterable[Skill[Any, Any]], *,
                 state: Any = None, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
                 max_items: int = DEFAULT_MAX_ITEMS, max_depth: int = DEFAULT_MAX_DEPTH,
                 max_concurrency: int = 64, max_queued: int = 64, worker_threads: int = 4,
                 decode_threads: int = 2) -> None:
        self.session = session
        self.keys = keys
        self.skills = list(skills)
        self.state = state
        self.max_payload_bytes = max_payload_bytes
        self.max_items = max_items
        self.max_depth = max_depth
        self._admission = _Admission(max_concurrency, max_queued)
        self._executor = _Workers(worker_threads, "skill-worker")
        self._decoder = _Workers(decode_threads, "skill-decode")  # large async-skill payloads
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self._inflight: dict[str, SkillContext] = {}  # call id -> its context, for ?cancel
        self._tasks: set[asyncio.Task[None]] = set()  # strong refs: the loop only keeps weak ones
        self._closing = False
        self._jobs: dict[concurrent.futures.Future[None], _Reply] = {}  # blocking calls on the workers
        # planning skills stop with their caller: its commander token is watched while the call runs
        self.commanders: Commanders | None = (Commanders(session, keys)
                                              if any(s.tau is Tau.PLANNING for s in self.skills) else None)

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Declare every skill's queryable and liveliness token."""
        self._loop = asyncio.get_running_loop()
        if self.commanders is not None:
            self.commanders.start()
        zid = str(self.session.zid())
        for skill in self.skills:
            key = self.keys.skill(skill.service, skill.name)
            handler = zenoh.handlers.Callback(self._on_query_for(skill, key), indirect=False)
            self._entities.append(self.session.declare_queryable(key, handler))
            self._entities.append(self.session.liveliness().declare_token(self.keys.alive(skill.service, skill.name, zid)))
            log.info("serving %s at %s", skill.qualified_name, key)

    async def close(self, grace: float = 2.0) -> None:
        """Stop taking queries, cancel what is in flight, and answer whatever is left."""
        self._closing = True
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError:  # the session may already be closed
                pass
        self._entities.clear()
        if self.commanders is not None:
            self.commanders.close()
        for reply in self._admission.drain():  # waiting for a slot: they never start
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
        for ctx in list(self._inflight.values()):
            ctx.cancel()
        if self._jobs:
            await asyncio.to_thread(concurrent.futures.wait, list(self._jobs), grace)
        for job, reply in list(self._jobs.items()):  # still running, or queued and never to start
            job.cancel()
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
        tasks = list(self._tasks)
        if tasks:  # a task cancelled here answers its query with shutting_down
            _, pending = await asyncio.wait(tasks, timeout=grace)
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._decoder.shutdown(wait=False, cancel_futures=True)

    # -- query path --------------------------------------------------------------------------

    def _on_query_for(self, skill: Skill[Any, Any], key: str) -> Callable[[zenoh.Query], None]:
        description = skill.describe(key).model_dump_json().encode()
        key_expr = zenoh.KeyExpr(key)

        def on_query(query: zenoh.Query) -> None:
            """On a zenoh thread: answer control queries at once, admit calls and hand them over.

            ``describe`` and ``cancel`` never wait behind busy handlers (a cancel is a safety path).
            A call over the size limit is refused here, before its payload is copied.
            """
            reply = _Reply(query, key_expr)
            try:
                params = query.parameters
                if PARAM_DESCRIBE in params:
                    reply.ok(description, Encoding.JSON)
                    return
                if PARAM_CANCEL in params:
                    reply.ok(self._cancel(skill, params.get(PARAM_CANCEL) or "").model_dump_json().encode(), Encoding.JSON)
                    return
                if self._loop is None or self._loop.is_closed() or self._closing:
                    reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
                    return
                payload = query.payload
                check_size(len(payload) if payload is not None else 0, self.max_payload_bytes)
                if not self._admission.enter(lambda: self._start(skill, query, reply), reply):
                    reply.err(ErrorCode.OVERLOADED.value, "the service is handling as many calls as it takes; "
                                                          "try again later")
            except CodecError as exc:
                reply.err(exc.code, exc.detail)
            except Exception as exc:  # never leave a query unanswered
                log.exception("control query on %s failed", key)
                reply.err(ErrorCode.SKILL_FAILED.value, f"{type(exc).__name__}: {exc}")

        return on_query

    def _start(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply) -> None:
        """Start an admitted call (it holds a slot): to a worker, the decode pool or the loop. Never raises."""
        reply.hold(self._admission.leave)
        loop = self._loop
        try:
            if loop is None or loop.is_closed() or self._closing:
                raise RuntimeError("closed")
            if skill.blocking:  # a def handler: straight to a worker thread, no event loop in between
                self._track(self._executor.submit(self._answer_sync, skill, query, reply), reply)
            elif query.payload is not None and len(query.payload) > INLINE_DECODE_MAX_BYTES:
                self._track(self._decoder.submit(self._prepare_for_loop, skill, query, reply, loop), reply)
            else:
                loop.call_soon_threadsafe(self._spawn, skill, query, reply, None)
        except RuntimeError:  # the loop or the executor closed between the check and the call
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
            reply.release()
        except Exception as exc:  # never leave a query unanswered, nor its slot taken
            log.exception("starting a call of %s failed", skill.qualified_name)
            reply.err(ErrorCode.SKILL_FAILED.value, f"{type(exc).__name__}: {exc}")
            reply.release()

    def _track(self, job: concurrent.futures.Future[None], reply: _Reply) -> None:
        self._jobs[job] = reply
        job.add_done_callback(self._job_done)

    def _job_done(self, job: concurrent.futures.Future[None]) -> None:
        self._jobs.pop(job, None)  # a job cancelled by close() was answered there; its slot no longer matters

    def _prepare_for_loop(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply,
                          loop: asyncio.AbstractEventLoop) -> None:
        """On a decode thread: decode and validate a large payload, then hand the call to the loop."""
        try:
            prepared = self._prepare(skill, query)
        except Exception as exc:
            self._fail(skill, reply, exc)
            reply.release()
            return
        try:
            loop.call_soon_threadsafe(self._spawn, skill, query, reply, prepared)
        except RuntimeError:  # the loop has closed
            self._done(prepared[2])
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
            reply.release()

    def _spawn(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply, prepared: _Prepared | None) -> None:
        if self._closing:  # close() has already gathered the tasks it waits for
            if prepared is not None:
                self._done(prepared[2])
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
            reply.release()
            return
        task = asyncio.ensure_future(self._answer(skill, query, reply, prepared))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply,
                      prepared: _Prepared | None) -> None:
        try:
            await self._run(skill, prepared or self._prepare(skill, query), reply)
        except asyncio.CancelledError:
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
            raise
        except Exception as exc:
            self._fail(skill, reply, exc)
        finally:
            reply.err(ErrorCode.SKILL_FAILED.value, "the skill ended without replying")  # no-op if answered
            reply.release()

    def _answer_sync(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply) -> None:
        """On a worker thread: a def handler's whole call, with no event loop in between."""
        try:
            encoding, request, ctx = self._prepare(skill, query)
            try:
                started = time.perf_counter()
                result = skill.call(request, ctx)
                log.debug("%s %s took %.1f ms", skill.qualified_name, ctx.call_id, (time.perf_counter() - started) * 1e3)
            finally:
                self._done(ctx)
            self._send(skill, result, encoding, reply)
        except Exception as exc:
            self._fail(skill, reply, exc)
        finally:
            reply.err(ErrorCode.SKILL_FAILED.value, "the skill ended without replying")  # no-op if answered
            reply.release()

    def _fail(self, skill: Skill[Any, Any], reply: _Reply, exc: Exception) -> None:
        if isinstance(exc, SkillError):
            reply.err(exc.code, exc.detail, exc.data)
        elif isinstance(exc, CodecError):
            reply.err(exc.code, exc.detail)
        else:  # a handler bug must not take the service down
            log.error("skill %s failed", skill.qualified_name, exc_info=exc)
            reply.err(ErrorCode.SKILL_FAILED.value, f"{type(exc).__name__}: {exc}")

    def _cancel(self, skill: Skill[Any, Any], call_id: str) -> CancelReply:
        """Thread-safe: runs on a zenoh thread; ``SkillContext.cancel`` hands over to the loop."""
        hits = [cid for cid, ctx in list(self._inflight.items())
                if ctx.skill is skill and (not call_id or cid == call_id)]
        for cid in hits:
            ctx = self._inflight.get(cid)
            if ctx is not None:
                ctx.cancel()
        return CancelReply(cancelled=hits)

    def _prepare(self, skill: Skill[Any, Any], query: zenoh.Query) -> _Prepared:
        """Decode and validate the request with bounded work, and register the call (thread-safe).

        A payload that makes a validator recurse too deeply is malformed, not a handler's bug.
        """
        call_id = _call_id(query.parameters.get(PARAM_CALL_ID))
        encoding = parse_encoding(str(query.encoding) if query.encoding is not None else None)
        payload = query.payload
        raw = payload.to_bytes() if payload is not None else b""
        value = decode(raw, encoding, max_bytes=self.max_payload_bytes, max_items=self.max_items,
                       max_depth=self.max_depth)
        del raw
        try:
            request = self._validate_input(skill, value)
        except RecursionError:
            raise CodecError(ErrorCode.MALFORMED_PAYLOAD.value, "the payload is nested too deeply") from None
        ctx = SkillContext(skill, call_id, self.state, self._publisher(skill, call_id))
        if self._inflight.setdefault(call_id, ctx) is not ctx:  # setdefault: one atomic step under the GIL
            raise SkillError(ErrorCode.BAD_PARAMETERS.value, f"call_id {call_id!r} is already in flight")
        try:
            self._watch_commander(skill, ctx, query.parameters.get(PARAM_COMMANDER))
        except SkillError:
            self._inflight.pop(call_id, None)
            raise
        return encoding, request, ctx

    def _send(self, skill: Skill[Any, Any], result: Any, encoding: Encoding, reply: _Reply) -> None:
        message = encode_message(self._validate_output(skill, result), encoding)
        reply.ok(outgoing(message), encoding)

    async def _run(self, skill: Skill[Any, Any], prepared: _Prepared, reply: _Reply) -> None:
        encoding, request, ctx = prepared
        try:
            started = time.perf_counter()
            result = await skill.invoke(request, ctx, self._run_blocking)
            log.debug("%s %s took %.1f ms", skill.qualified_name, ctx.call_id, (time.perf_counter() - started) * 1e3)
        finally:
            self._done(ctx)
        self._send(skill, result, encoding, reply)

    def _done(self, ctx: SkillContext) -> None:
        self._inflight.pop(ctx.call_id, None)
        if ctx.unwatch is not None:
            ctx.unwatch()

    def _watch_commander(self, skill: Skill[Any, Any], ctx: SkillContext, commander: str | None) -> None:
        """A planning call names its caller's commander token: it is cancelled when that token goes."""
        if not commander or self.commanders is None or skill.tau is not Tau.PLANNING:
            return
        try:
            check_segment(commander, "commander")
        except ValueError as exc:
            raise SkillError(ErrorCode.BAD_PARAMETERS.value, str(exc)) from None
        ctx.commander = commander
        ctx.unwatch = self.commanders.watch(commander, ctx.lose_commander)

    async def _run_blocking(self, fn: Callable[[], Any]) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn)

    @staticmethod
    def _validate_input(skill: Skill[Any, Any], value: Any) -> BaseModel:
        try:
            return skill.input_model.model_validate(value)
        except ValidationError as exc:
            errors = exc.errors(include_url=False, include_input=False, include_context=False)
            detail = "; ".join(f"{'.'.join(map(str, e['loc'])) or '(body)'}: {e['msg']}" for e in errors)
            raise SkillError(ErrorCode.INVALID_INPUT.value, detail, {"errors": to_jsonable_python(errors)}) from None

    @staticmethod
    def _validate_output(skill: Skill[Any, Any], value: Any) -> BaseModel:
        if isinstance(value, skill.output_model):
            return value
        try:
            return skill.output_model.model_validate(value)
        except ValidationError as exc:
            log.error("skill %s returned an invalid result: %s", skill.qualified_name, exc)
            raise SkillError(ErrorCode.INVALID_OUTPUT.value, f"the skill returned an invalid result: {exc}") from None

    def _publisher(self, skill: Skill[Any, Any], call_id: str) -> Callable[[ProgressEvent], None]:
        def publish(event: ProgressEvent) -> None:
            key = self.keys.progress(skill.service, skill.name, call_id)
            try:
                self.session.put(key, event.model_dump_json(), encoding=_JSON)
            except zenoh.ZError:
                log.warning("could not publish progress on %s", key)

        return publish

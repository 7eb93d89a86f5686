"""Serving skills as Zenoh queryables, from an asyncio event loop.

Zenoh hands each query to a tiny callback on its own thread; the callback only schedules the
work onto the service's event loop, so many queries are in flight at once (a plain callback
queryable would serialise them, ../shared/reference/zenoh.md pitfall 7). Every query is answered
exactly once - a reply or a JSON ``reply_err`` - and then finalised, so a caller never waits for a
reply that is not coming.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import zenoh
from pydantic import BaseModel, ValidationError

from agentvln.shared.codec import DEFAULT_MAX_PAYLOAD_BYTES, CodecError, Encoding, decode, encode, parse_encoding
from agentvln.shared.keys import Keys, check_segment
from agentvln.shared.skills.declare import Skill, SkillContext
from agentvln.shared.skills.errors import SkillError
from agentvln.shared.skills.protocol import (
    PARAM_CALL_ID,
    PARAM_CANCEL,
    PARAM_DESCRIBE,
    CancelReply,
    ErrorCode,
    ProgressEvent,
    SkillErrorBody,
)

log = logging.getLogger(__name__)
_JSON = zenoh.Encoding.APPLICATION_JSON


class _Reply:
    """One query's single answer; the first reply wins, later ones are dropped."""

    def __init__(self, query: zenoh.Query, key: str) -> None:
        self.query = query
        self.key = key
        self._lock = threading.Lock()
        self._done = False

    def _claim(self) -> bool:
        with self._lock:
            if self._done:
                return False
            self._done = True
            return True

    def ok(self, payload: bytes, encoding: Encoding) -> None:
        if self._claim():
            try:
                self.query.reply(self.key, payload, encoding=encoding.value)
            finally:
                self.query.drop()

    def err(self, code: str, detail: str = "", data: dict[str, Any] | None = None) -> None:
        if self._claim():
            body = SkillErrorBody(error=code, detail=detail, data=data).model_dump_json(exclude_none=True)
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


class SkillServer:
    """Serves a set of skills for one robot until ``close()``."""

    def __init__(self, session: zenoh.Session, keys: Keys, skills: Iterable[Skill[Any, Any]], *,
                 state: Any = None, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
                 max_concurrency: int = 64, worker_threads: int = 4) -> None:
        self.session = session
        self.keys = keys
        self.skills = list(skills)
        self.state = state
        self.max_payload_bytes = max_payload_bytes
        self._slots = asyncio.Semaphore(max_concurrency)
        self._executor = ThreadPoolExecutor(max_workers=worker_threads, thread_name_prefix="skill-worker")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self._inflight: dict[str, SkillContext] = {}  # call id -> its context, for ?cancel
        self._tasks: set[asyncio.Task[None]] = set()  # strong refs: the loop only keeps weak ones
        self._closing = False

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Declare every skill's queryable and liveliness token."""
        self._loop = asyncio.get_running_loop()
        for skill in self.skills:
            key = self.keys.skill(skill.service, skill.name)
            handler = zenoh.handlers.Callback(self._on_query_for(skill, key), indirect=False)
            self._entities.append(self.session.declare_queryable(key, handler))
            self._entities.append(self.session.liveliness().declare_token(self.keys.alive(skill.service, skill.name)))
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
        for ctx in list(self._inflight.values()):
            ctx.cancel()
        tasks = list(self._tasks)
        if tasks:  # a task cancelled here answers its query with shutting_down
            _, pending = await asyncio.wait(tasks, timeout=grace)
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        self._executor.shutdown(wait=False, cancel_futures=True)

    # -- query path --------------------------------------------------------------------------

    def _on_query_for(self, skill: Skill[Any, Any], key: str) -> Callable[[zenoh.Query], None]:
        description = skill.describe(key).model_dump_json().encode()

        def on_query(query: zenoh.Query) -> None:
            """On a zenoh thread: answer control queries at once, schedule calls onto the loop.

            ``describe`` and ``cancel`` never wait behind busy handlers (a cancel is a safety path).
            """
            reply = _Reply(query, key)
            try:
                params = query.parameters
                if PARAM_DESCRIBE in params:
                    reply.ok(description, Encoding.JSON)
                    return
                if PARAM_CANCEL in params:
                    reply.ok(self._cancel(skill, params.get(PARAM_CANCEL) or "").model_dump_json().encode(), Encoding.JSON)
                    return
                loop = self._loop
                if loop is None or loop.is_closed() or self._closing:
                    reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
                    return
                loop.call_soon_threadsafe(self._spawn, skill, query, reply)
            except RuntimeError:  # the loop closed between the check and the call
                reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
            except Exception as exc:  # never leave a query unanswered
                log.exception("control query on %s failed", key)
                reply.err(ErrorCode.SKILL_FAILED.value, f"{type(exc).__name__}: {exc}")

        return on_query

    def _spawn(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply) -> None:
        task = asyncio.ensure_future(self._answer(skill, query, reply))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply) -> None:
        try:
            await self._run(skill, query, reply, _call_id(query.parameters.get(PARAM_CALL_ID)))
        except SkillError as exc:
            reply.err(exc.code, exc.detail, exc.data)
        except CodecError as exc:
            reply.err(exc.code, exc.detail)
        except asyncio.CancelledError:
            reply.err(ErrorCode.SHUTTING_DOWN.value, "the service is shutting down")
            raise
        except Exception as exc:  # a handler bug must not take the service down
            log.exception("skill %s failed", skill.qualified_name)
            reply.err(ErrorCode.SKILL_FAILED.value, f"{type(exc).__name__}: {exc}")
        finally:
            reply.err(ErrorCode.SKILL_FAILED.value, "the skill ended without replying")  # no-op if answered

    def _cancel(self, skill: Skill[Any, Any], call_id: str) -> CancelReply:
        """Thread-safe: runs on a zenoh thread; ``SkillContext.cancel`` hands over to the loop."""
        hits = [cid for cid, ctx in list(self._inflight.items())
                if ctx.skill is skill and (not call_id or cid == call_id)]
        for cid in hits:
            ctx = self._inflight.get(cid)
            if ctx is not None:
                ctx.cancel()
        return CancelReply(cancelled=hits)

    async def _run(self, skill: Skill[Any, Any], query: zenoh.Query, reply: _Reply, call_id: str) -> None:
        encoding = parse_encoding(str(query.encoding) if query.encoding is not None else None)
        raw = query.payload.to_bytes() if query.payload is not None else b""
        request = self._validate_input(skill, decode(raw, encoding, max_bytes=self.max_payload_bytes))
        if call_id in self._inflight:
            raise SkillError(ErrorCode.BAD_PARAMETERS.value, f"call_id {call_id!r} is already in flight")
        ctx = SkillContext(skill, call_id, self.state, self._publisher(skill, call_id))
        self._inflight[call_id] = ctx
        try:
            async with self._slots:
                started = time.perf_counter()
                result = await skill.invoke(request, ctx, self._run_blocking)
                log.debug("%s %s took %.1f ms", skill.qualified_name, call_id, (time.perf_counter() - started) * 1e3)
        finally:
            self._inflight.pop(call_id, None)
        reply.ok(encode(self._validate_output(skill, result), encoding), encoding)

    async def _run_blocking(self, fn: Callable[[], Any]) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn)

    @staticmethod
    def _validate_input(skill: Skill[Any, Any], value: Any) -> BaseModel:
        try:
            return skill.input_model.model_validate(value)
        except ValidationError as exc:
            errors = exc.errors(include_url=False, include_input=False, include_context=False)
            detail = "; ".join(f"{'.'.join(map(str, e['loc'])) or '(body)'}: {e['msg']}" for e in errors)
            raise SkillError(ErrorCode.INVALID_INPUT.value, detail, {"errors": errors}) from None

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
        key = self.keys.progress(skill.service, skill.name, call_id)

        def publish(event: ProgressEvent) -> None:
            try:
                self.session.put(key, event.model_dump_json(), encoding=_JSON)
            except zenoh.ZError:
                log.warning("could not publish progress on %s", key)

        return publish

"""Calling skills: ``await client.call("perception/measure", request, timeout=...)``.

Zero replies means the skill is not there or died mid-call (``SkillUnavailable``); Zenoh's
``Timeout`` error reply means it was too slow (``SkillTimeout``); a JSON error reply is the skill
saying no (``SkillReplyError``, or ``SkillInputRejected`` when the request never reached the
handler). A call that times out or whose awaiting task is cancelled also sends ``?cancel`` for its
call id, so a planning skill does not keep driving the robot for a caller that has gone.
``client.call_sync(...)`` is the same call for code without an event loop (it blocks its thread).

Large payloads go through zenoh as they are; a skill stages a large reply in zenoh's shared memory
when zenoh SHM is on (``AGENTVLN_ZENOH_SHM``), so a caller on the same host maps it, not copies it.
A reply is decoded with bounded work too (``max_reply_bytes``, ``max_reply_items``): whatever
answers on a skill's key is not trusted to be the skill (docs/security.md). Only a reply from the
session holding the skill's liveliness token counts: its zenoh id is the token's last key segment,
and zenoh tells each reply's sender (``Reply.replier_id``); replies from anyone else are dropped.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar, overload

import zenoh
from pydantic import BaseModel, ValidationError

from agentvln.shared.codec import (
    DEFAULT_MAX_DEPTH,
    CodecError,
    Encoding,
    check_size,
    decode,
    encode_message,
    parse_encoding,
)
from agentvln.shared.keys import Keys
from agentvln.shared.skills.errors import (
    SkillBadReply,
    SkillInputRejected,
    SkillNotFound,
    SkillReplyError,
    SkillTimeout,
    SkillUnavailable,
)
from agentvln.shared.skills.protocol import (
    PARAM_CALL_ID,
    PARAM_CANCEL,
    PARAM_COMMANDER,
    PARAM_DESCRIBE,
    CancelReply,
    ErrorCode,
    ProgressEvent,
    SkillDescription,
)
from agentvln.shared.zenoh_session import outgoing

log = logging.getLogger(__name__)
ModelT = TypeVar("ModelT", bound=BaseModel)

_INPUT_CODES = {c.value for c in (ErrorCode.MALFORMED_PAYLOAD, ErrorCode.INVALID_INPUT, ErrorCode.PAYLOAD_TOO_LARGE,
                                  ErrorCode.UNSUPPORTED_ENCODING, ErrorCode.BAD_PARAMETERS)}
_GRACE_S = 1.0  # beyond the zenoh timeout, in case the query is never finalised
DEFAULT_MAX_REPLY_BYTES = 256 * 1024 * 1024
"""Largest reply decoded (a 4096 x 4096 RGB-D frame from the demo's ``frame`` is 117 MB)."""
DEFAULT_MAX_REPLY_ITEMS = 2_000_000
"""Most items a reply may hold (twenty times what a request may: replies carry event and task lists)."""
_ZENOH_ENCODING = {e: zenoh.Encoding(e.value) for e in Encoding}
_REFRESH_S = 0.5  # at most this often per skill, a reply from an unknown sender looks the holders up again
_WARN_S = 10.0  # one warning per skill this often about replies from others
_HOLDERS_TIMEOUT_S = 1.0
_MAX_HOLDERS = 64  # zids remembered per skill (restarts add one each)
_EVERY_REPLY = zenoh.ConsolidationMode.NONE  # zenoh's default keeps one reply per key: maybe not the skill's


@dataclass(frozen=True)
class SkillRef:
    """A live skill, as discovery sees it."""

    service: str
    name: str
    key: str

    @property
    def qualified_name(self) -> str:
        return f"{self.service}/{self.name}"


def _settle(done: asyncio.Future[None]) -> None:
    if not done.done():
        done.set_result(None)


def _expire(done: asyncio.Future[None]) -> None:
    if not done.done():
        done.set_exception(asyncio.TimeoutError())


async def gather_replies(start: Callable[[zenoh.handlers.Callback], Any], timeout: float) -> list[Any]:
    """Run a zenoh get-like call with callbacks, and await all its replies without blocking the loop.

    Replies are collected on zenoh's thread; only the query's finalisation wakes the loop, once,
    and the awaiting task resumes in the next loop iteration (no ``wait_for`` task in between).
    """
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()
    replies: list[Any] = []
    handler = zenoh.handlers.Callback(replies.append, lambda: loop.call_soon_threadsafe(_settle, done),
                                      indirect=False)
    start(handler)
    timer = loop.call_later(timeout + _GRACE_S, _expire, done)
    try:
        await done
    finally:
        timer.cancel()
    return replies


_KEPT_TOKENS: list[Any] = []
"""Every commander token declared, kept until the process ends (zenoh undeclares them when their
session closes). A token dropped by the garbage collector undeclares itself on whatever thread
collects it, and a collection on a zenoh callback thread, which holds the session's lock, then
deadlocks that thread and the session: a whole test run once hung on it."""


class SkillClient:
    """Calls, describes and discovers the skills of one robot over a session it does not own."""

    def __init__(self, session: zenoh.Session, keys: Keys, *, max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES,
                 max_reply_items: int = DEFAULT_MAX_REPLY_ITEMS, max_reply_depth: int = DEFAULT_MAX_DEPTH) -> None:
        self.session = session
        self.keys = keys
        self.max_reply_bytes = max_reply_bytes
        self.max_reply_items = max_reply_items
        self.max_reply_depth = max_reply_depth
        self._id_prefix = uuid.uuid4().hex[:16]  # call ids: unique per client, cheap per call
        self._ids = itertools.count()
        self._refs: dict[str, SkillRef] = {}  # "service/skill" -> its ref (a pure function of the name)
        self._commander_token: Any = None
        self._holders: dict[str, tuple[frozenset[str], float]] = {}  # skill key -> token holders' zids, when seen
        self._warned: dict[str, float] = {}
        self._own = str(session.zid())

    def _new_call_id(self) -> str:
        return f"{self._id_prefix}-{next(self._ids)}"

    @property
    def commander(self) -> str:
        """This client's commander id: a planning skill it calls stops when this client's session goes.

        The liveliness token ``<ns>/<robot>/commander/<id>`` is declared before the first call that
        names it (and lives as long as the session); a velocity stream command carries the id itself.
        """
        if self._commander_token is None:
            self._commander_token = self.session.liveliness().declare_token(self.keys.commander(self._id_prefix))
            _KEPT_TOKENS.append(self._commander_token)
        return self._id_prefix

    def _call_parameters(self, call_id: str) -> str:
        return f"{PARAM_CALL_ID}={call_id};{PARAM_COMMANDER}={self.commander}"

    # -- calling -----------------------------------------------------------------------------

    @overload
    async def call(self, skill: str, request: BaseModel | dict[str, Any] | None = ..., *, output: type[ModelT],
                   timeout: float = ..., encoding: Encoding = ..., call_id: str | None = ...,
                   on_progress: Callable[[ProgressEvent], Any] | None = ...) -> ModelT: ...

    @overload
    async def call(self, skill: str, request: BaseModel | dict[str, Any] | None = ..., *, output: None = ...,
                   timeout: float = ..., encoding: Encoding = ..., call_id: str | None = ...,
                   on_progress: Callable[[ProgressEvent], Any] | None = ...) -> Any: ...

    async def call(self, skill: str, request: BaseModel | dict[str, Any] | None = None, *,
                   output: type[ModelT] | None = None, timeout: float = 10.0,
                   encoding: Encoding = Encoding.MSGPACK, call_id: str | None = None,
                   on_progress: Callable[[ProgressEvent], Any] | None = None) -> Any:
        """Call a skill and return its result (validated into ``output`` when given)."""
        ref = await self.resolve(skill)
        message = encode_message(request if request is not None else {}, encoding)
        call_id = call_id or self._new_call_id()
        return await self._call(ref, outgoing(message), output, timeout, encoding, call_id, on_progress)

    async def call_raw(self, skill: str, payload: bytes | zenoh.ZBytes, *, output: type[ModelT] | None = None,
                       timeout: float = 10.0, encoding: Encoding = Encoding.JSON, call_id: str | None = None,
                       on_progress: Callable[[ProgressEvent], Any] | None = None) -> Any:
        """Call with a payload already encoded (the CLI sends what a person typed, for the skill to judge)."""
        ref = await self.resolve(skill)
        return await self._call(ref, payload, output, timeout, encoding, call_id or self._new_call_id(), on_progress)

    async def _call(self, ref: SkillRef, payload: bytes | zenoh.ZBytes, output: type[ModelT] | None,
                    timeout: float, encoding: Encoding, call_id: str,
                    on_progress: Callable[[ProgressEvent], Any] | None) -> Any:
        await self._ensure_holders(ref)
        progress_sub = self._subscribe_progress(ref, call_id, on_progress) if on_progress else None
        try:
            replies = await self._get(ref, self._call_parameters(call_id), payload, encoding, timeout)
        except asyncio.CancelledError:
            await self._cancel_quietly(ref, call_id)
            raise
        except asyncio.TimeoutError:  # zenoh never finalised the query: treat as a timeout
            await self._cancel_quietly(ref, call_id)
            raise SkillTimeout(ref.qualified_name, timeout) from None
        finally:
            if progress_sub is not None:
                progress_sub.undeclare()
        try:
            return self._result(ref, await self._from_holder(ref, replies), output, timeout)
        except SkillTimeout:
            await self._cancel_quietly(ref, call_id)
            raise

    def call_sync(self, skill: str, request: BaseModel | dict[str, Any] | None = None, *,
                  output: type[ModelT] | None = None, timeout: float = 10.0,
                  encoding: Encoding = Encoding.MSGPACK, call_id: str | None = None,
                  on_progress: Callable[[ProgressEvent], Any] | None = None) -> Any:
        """``call`` for code without an event loop (a script, a CLI, a control thread): it blocks the
        calling thread, raises the same typed errors and cancels a timed-out call the same way.

        Skipping the hand-over to an event loop makes a tiny call about 0.1 ms cheaper on a busy
        machine. ``on_progress`` runs on a zenoh callback thread of its own. Calling it on a
        running event loop's thread is refused: it would stall every task on that loop.
        """
        _refuse_on_event_loop("call_sync")
        ref = self._resolve_sync(skill)
        message = encode_message(request if request is not None else {}, encoding)
        call_id = call_id or self._new_call_id()
        return self._call_sync(ref, outgoing(message), output, timeout, encoding, call_id, on_progress)

    def _call_sync(self, ref: SkillRef, payload: bytes | zenoh.ZBytes, output: type[ModelT] | None,
                   timeout: float, encoding: Encoding, call_id: str,
                   on_progress: Callable[[ProgressEvent], Any] | None) -> Any:
        self._ensure_holders_sync(ref)
        progress_sub = None
        if on_progress is not None:
            key = self.keys.progress(ref.service, ref.name, call_id)

            def deliver(sample: zenoh.Sample) -> None:
                _deliver_progress(sample, on_progress)

            progress_sub = self.session.declare_subscriber(key, zenoh.handlers.Callback(deliver, indirect=True))
        try:
            replies = self._get_sync(ref, self._call_parameters(call_id), payload, encoding, timeout)
        except BaseException:  # Ctrl-C in the middle: the skill must not go on for a caller that has gone
            self._cancel_sync_quietly(ref, call_id)
            raise
        finally:
            if progress_sub is not None:
                progress_sub.undeclare()
        try:
            return self._result(ref, self._from_holder_sync(ref, replies), output, timeout)
        except SkillTimeout:
            self._cancel_sync_quietly(ref, call_id)
            raise

    async def cancel(self, skill: str, call_id: str | None = None, timeout: float = 2.0) -> list[str]:
        """Cancel one in-flight call of a skill (or all of them); returns the call ids cancelled."""
        ref = await self.resolve(skill)
        selector = f"{PARAM_CANCEL}={call_id}" if call_id else PARAM_CANCEL
        await self._ensure_holders(ref)
        replies = await self._get(ref, selector, None, Encoding.JSON, timeout)
        return self._result(ref, await self._from_holder(ref, replies), CancelReply, timeout).cancelled

    async def describe(self, skill: str, timeout: float = 3.0) -> SkillDescription:
        ref = await self.resolve(skill)
        await self._ensure_holders(ref)
        replies = await self._get(ref, PARAM_DESCRIBE, None, Encoding.JSON, timeout)
        return self._result(ref, await self._from_holder(ref, replies), SkillDescription, timeout)

    # -- discovery ---------------------------------------------------------------------------

    async def list_skills(self, timeout: float = 1.0) -> list[SkillRef]:
        """Live skills of this robot, from their liveliness tokens."""
        replies = await gather_replies(
            lambda h: self.session.liveliness().get(self.keys.all_alive, h, timeout=timeout), timeout)
        return self._refs_from(replies)

    def _refs_from(self, replies: list[Any]) -> list[SkillRef]:
        """Skills from liveliness replies; their holders are noted for the calls that follow."""
        holders: dict[SkillRef, set[str]] = {}
        for reply in replies:
            if reply.ok is not None and (parsed := self.keys.parse_alive(str(reply.ok.key_expr))):
                service, name, zid = parsed
                holders.setdefault(SkillRef(service, name, self.keys.skill(service, name)), set()).add(zid)
        now = time.monotonic()
        for ref, zids in holders.items():
            self._holders[ref.key] = (frozenset(zids), now)
        return sorted(holders, key=lambda r: r.qualified_name)

    async def describe_all(self, timeout: float = 3.0) -> list[SkillDescription]:
        """Descriptions of every live skill (the brain's tool list)."""
        refs = await self.list_skills()
        found = await asyncio.gather(*(self.describe(r.qualified_name, timeout) for r in refs), return_exceptions=True)
        return [d for d in found if isinstance(d, SkillDescription)]

    async def resolve(self, skill: str) -> SkillRef:
        """``service/skill`` is used as is; a bare ``skill`` must match exactly one live skill."""
        if "/" in skill:
            return self._qualified_ref(skill)
        return self._only_match(skill, await self.list_skills())

    def _resolve_sync(self, skill: str, timeout: float = 1.0) -> SkillRef:
        if "/" in skill:
            return self._qualified_ref(skill)
        replies = list(self.session.liveliness().get(self.keys.all_alive, timeout=timeout))
        return self._only_match(skill, self._refs_from(replies))

    def _qualified_ref(self, skill: str) -> SkillRef:
        ref = self._refs.get(skill)
        if ref is None:
            service, _, name = skill.partition("/")
            try:
                ref = SkillRef(service, name, self.keys.skill(service, name))
            except ValueError as exc:
                raise SkillNotFound(skill, str(exc)) from None
            if len(self._refs) < 1024:
                self._refs[skill] = ref
        return ref

    @staticmethod
    def _only_match(skill: str, refs: list[SkillRef]) -> SkillRef:
        matches = [r for r in refs if r.name == skill]
        if len(matches) != 1:
            have = ", ".join(r.qualified_name for r in matches) or "none is live"
            raise SkillNotFound(skill, f"need exactly one live skill of that name ({have})")
        return matches[0]

    # -- whose replies count -----------------------------------------------------------------

    async def _ensure_holders(self, ref: SkillRef) -> None:
        """Look the skill's token holders up before its first call: a service that stops withdraws its
        token before it answers what is in flight (``shutting_down``)."""
        if ref.key not in self._holders:
            await self._lookup_holders(ref)

    def _ensure_holders_sync(self, ref: SkillRef) -> None:
        if ref.key not in self._holders:
            self._lookup_holders_sync(ref)

    def _lookup_holders_sync(self, ref: SkillRef) -> None:
        self._note_holders(ref, list(self.session.liveliness().get(
            self.keys.alive_holders(ref.service, ref.name), timeout=_HOLDERS_TIMEOUT_S)))

    async def _lookup_holders(self, ref: SkillRef) -> None:
        key = self.keys.alive_holders(ref.service, ref.name)
        self._note_holders(ref, await gather_replies(
            lambda h: self.session.liveliness().get(key, h, timeout=_HOLDERS_TIMEOUT_S), _HOLDERS_TIMEOUT_S))

    async def _from_holder(self, ref: SkillRef, replies: list[zenoh.Reply]) -> list[zenoh.Reply]:
        """The replies sent by the session holding ``ref``'s liveliness token (looked up again when
        someone else answered: the service may have restarted under a new zid)."""
        if replies and self._needs_lookup(ref, replies):
            await self._lookup_holders(ref)
        return self._keep_holders(ref, replies)

    def _from_holder_sync(self, ref: SkillRef, replies: list[zenoh.Reply]) -> list[zenoh.Reply]:
        if replies and self._needs_lookup(ref, replies):
            self._lookup_holders_sync(ref)
        return self._keep_holders(ref, replies)

    def _needs_lookup(self, ref: SkillRef, replies: list[zenoh.Reply]) -> bool:
        holders, seen = self._holders.get(ref.key, (frozenset(), 0.0))
        strangers = any(_sender(r) not in holders and not _is_timeout(r) for r in replies)
        return strangers and time.monotonic() - seen >= _REFRESH_S

    def _routers(self) -> set[str]:
        try:
            return {str(zid) for zid in self.session.info.routers_zid()}
        except zenoh.ZError:  # the session is closed
            return set()

    def _note_holders(self, ref: SkillRef, found: list[Any]) -> None:
        """Holders seen now, with those seen before (one that is stopping has withdrawn its token but
        still answers its calls); a long list of them starts again."""
        zids = set()
        for reply in found:
            if reply.ok is not None and (parsed := self.keys.parse_alive(str(reply.ok.key_expr))):
                if parsed[:2] == (ref.service, ref.name):
                    zids.add(parsed[2])
        before = self._holders.get(ref.key, (frozenset(), 0.0))[0]
        if len(before) + len(zids) <= _MAX_HOLDERS:
            zids |= before
        self._holders[ref.key] = (frozenset(zids), time.monotonic())

    def _keep_holders(self, ref: SkillRef, replies: list[zenoh.Reply]) -> list[zenoh.Reply]:
        """The holders' replies, then zenoh's own timeout errors (this session's or its router's); the
        rest dropped."""
        holders = self._holders.get(ref.key, (frozenset(), 0.0))[0]
        kept, timeouts, dropped = [], [], []
        for reply in replies:
            zid = _sender(reply)
            if zid is not None and zid in holders:
                kept.append(reply)
            elif _is_timeout(reply) and (zid in (None, self._own) or zid in self._routers()):
                timeouts.append(reply)  # zenoh's own, from this session or its router
            else:
                dropped.append(zid or "unknown")
        if dropped:
            now = time.monotonic()
            if now - self._warned.get(ref.key, -_WARN_S) >= _WARN_S:
                self._warned[ref.key] = now
                log.warning("ignored %d reply(ies) to %s from %s: not the session holding its liveliness token "
                            "(%s)", len(dropped), ref.qualified_name, ", ".join(sorted(set(dropped))),
                            ", ".join(sorted(holders)) or "none is live")
            if not kept and not timeouts:
                raise SkillUnavailable(ref.qualified_name, f"no reply from the session serving it ({len(dropped)} "
                                       "from others ignored)")
        return kept + timeouts

    # -- plumbing ----------------------------------------------------------------------------

    async def _get(self, ref: SkillRef, parameters: str, payload: bytes | zenoh.ZBytes | None, encoding: Encoding,
                   timeout: float) -> list[zenoh.Reply]:
        kwargs: dict[str, Any] = {"timeout": timeout, "consolidation": _EVERY_REPLY}
        if payload is not None:
            kwargs.update(payload=payload, encoding=_ZENOH_ENCODING[encoding])
        selector = f"{ref.key}?{parameters}" if parameters else ref.key
        return await gather_replies(lambda h: self.session.get(selector, h, **kwargs), timeout)

    def _get_sync(self, ref: SkillRef, parameters: str, payload: bytes | zenoh.ZBytes | None, encoding: Encoding,
                  timeout: float) -> list[zenoh.Reply]:
        """Blocking get: zenoh's own timeout finalises the query, so the iteration always ends."""
        kwargs: dict[str, Any] = {"timeout": timeout, "consolidation": _EVERY_REPLY}
        if payload is not None:
            kwargs.update(payload=payload, encoding=_ZENOH_ENCODING[encoding])
        selector = f"{ref.key}?{parameters}" if parameters else ref.key
        return list(self.session.get(selector, **kwargs))

    def _cancel_sync_quietly(self, ref: SkillRef, call_id: str) -> None:
        try:
            self._get_sync(ref, f"{PARAM_CANCEL}={call_id}", None, Encoding.JSON, 1.0)
        except BaseException:  # best effort: the caller is already leaving
            log.debug("cancel of %s %s not delivered", ref.qualified_name, call_id)

    def _result(self, ref: SkillRef, replies: list[zenoh.Reply], output: type[ModelT] | None, timeout: float) -> Any:
        name = ref.qualified_name
        if not replies:
            raise SkillUnavailable(name, "no reply: the skill is not served or its process died")
        reply = replies[0]
        if reply.err is not None:
            raise _error_from(name, reply.err, timeout)
        sample = reply.ok
        assert sample is not None  # a reply is either an error or a sample
        try:
            check_size(len(sample.payload), self.max_reply_bytes)  # before the copy
            value = decode(sample.payload.to_bytes(), parse_encoding(str(sample.encoding)),
                           max_bytes=self.max_reply_bytes, max_items=self.max_reply_items,
                           max_depth=self.max_reply_depth)
            return output.model_validate(value) if output is not None else value
        except (CodecError, ValidationError) as exc:
            raise SkillBadReply(name, f"unexpected reply: {exc}") from None
        except RecursionError:
            raise SkillBadReply(name, "unexpected reply: nested too deeply") from None

    async def _cancel_quietly(self, ref: SkillRef, call_id: str) -> None:
        try:
            await asyncio.shield(self._get(ref, f"{PARAM_CANCEL}={call_id}", None, Encoding.JSON, 1.0))
        except (Exception, asyncio.CancelledError):  # best effort: the caller is already leaving
            log.debug("cancel of %s %s not delivered", ref.qualified_name, call_id)

    def _subscribe_progress(self, ref: SkillRef, call_id: str, on_progress: Callable[[ProgressEvent], Any]) -> Any:
        loop = asyncio.get_running_loop()

        def deliver(sample: zenoh.Sample) -> None:
            _deliver_progress(sample, lambda event: loop.call_soon_threadsafe(on_progress, event))

        key = self.keys.progress(ref.service, ref.name, call_id)
        return self.session.declare_subscriber(key, zenoh.handlers.Callback(deliver, indirect=False))


def _sender(reply: zenoh.Reply) -> str | None:
    replier = reply.replier_id
    return str(replier.zid) if replier is not None else None


def _is_timeout(reply: zenoh.Reply) -> bool:
    return reply.err is not None and reply.err.payload.to_bytes().strip() == b"Timeout"


def _deliver_progress(sample: zenoh.Sample, to: Callable[[ProgressEvent], Any]) -> None:
    try:
        event = ProgressEvent.model_validate_json(sample.payload.to_bytes())
    except ValidationError:
        return
    to(event)


def _refuse_on_event_loop(what: str) -> None:
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return
    raise RuntimeError(f"{what} blocks its thread and would stall this event loop: await call() instead")


def _error_from(name: str, err: zenoh.ReplyError, timeout: float) -> Exception:
    text = err.payload.to_bytes()
    if str(err.encoding).startswith("application/json"):
        try:
            body = json.loads(text)
            code, detail = str(body["error"]), str(body.get("detail", ""))
        except (ValueError, KeyError, TypeError):
            return SkillBadReply(name, f"error reply without a code: {text[:200]!r}")
        cls = SkillInputRejected if code in _INPUT_CODES else SkillReplyError
        return cls(name, code, detail, body.get("data"))
    if text.strip() == b"Timeout":
        return SkillTimeout(name, timeout)
    return SkillReplyError(name, "zenoh_error", text.decode(errors="replace"))

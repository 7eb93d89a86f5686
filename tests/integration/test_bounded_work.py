"""Hostile payloads against a running service: bounded work per request (docs/security.md).

A service of this file ticks on its event loop (as the simulator's control loop does) and serves
an async and a def skill that take anything. Payload bombs sent by a raw zenoh session must be
refused with a clear code while the ticks keep coming, and the service must live on.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pydantic import BaseModel

from agentvln.shared.codec import DEFAULT_MAX_PAYLOAD_BYTES
from agentvln.shared.config import ServiceSettings
from agentvln.shared.service import Service
from agentvln.shared.skills import SkillClient, SkillReplyError, SkillSet, Tau
from tests.conftest import Network, start_service
from tests.support import REPO, Proc, wait_for

TICK_S = 0.02
LIMIT = DEFAULT_MAX_PAYLOAD_BYTES  # the service's payload limit (32 MiB): every bomb below fits under it
bombs = SkillSet("bombs")


class Anything(BaseModel):
    model_config = {"extra": "allow"}

    data: Any = None
    seconds: float = 0.0


class Took(BaseModel):
    running: int


_running = [0]
_running_lock = threading.Lock()


def _enter() -> None:
    with _running_lock:
        _running[0] += 1


def _leave() -> int:
    with _running_lock:
        _running[0] -= 1
        return _running[0] + 1


@bombs.skill(tau=Tau.PERCEPTION)
async def swallow(request: Anything) -> Took:
    """Take anything (an async handler, on the event loop)."""
    _enter()
    await asyncio.sleep(request.seconds)
    return Took(running=_leave())


@bombs.skill(tau=Tau.PERCEPTION)
def swallow_sync(request: Anything) -> Took:
    """Take anything (a def handler, on a worker thread); reports how many ran at once."""
    _enter()
    time.sleep(request.seconds)
    return Took(running=_leave())


@contextlib.asynccontextmanager
async def ticking(settings: ServiceSettings, session: zenoh.Session) -> AsyncIterator[None]:
    """Put a tick every TICK_S from the event loop: a stand-in for a control loop and its deadman."""
    key = f"{settings.keys.prefix}/test/tick"

    async def tick() -> None:
        while True:
            session.put(key, b"t")
            await asyncio.sleep(TICK_S)

    task = asyncio.create_task(tick())
    try:
        yield None
    finally:
        task.cancel()


BOMB_SERVICE = Service(name="bombs", skills=bombs, lifespan=ticking)


class Ticks:
    """Arrival times of the service's ticks, and the longest gap within a window."""

    def __init__(self, session: zenoh.Session, keys: Any) -> None:
        self.times: list[float] = []
        self._sub = session.declare_subscriber(f"{keys.prefix}/test/tick",
                                               lambda _s: self.times.append(time.monotonic()))

    def close(self) -> None:
        self._sub.undeclare()

    def longest_gap(self, since: float, until: float) -> float:
        inside = [since, *(t for t in self.times if since <= t <= until), until]
        return max(b - a for a, b in zip(inside, inside[1:], strict=False))


@pytest.fixture(scope="module")
def bomb_service(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> Proc:
    log = tmp_path_factory.mktemp("bombs") / "bombs.log"
    return start_service(network, session, f"{Path(__file__).resolve()}:BOMB_SERVICE", "bombs", 2, log,
                         env={"PYTHONPATH": str(REPO), "AGENTVLN_MAX_CONCURRENCY": "2", "AGENTVLN_MAX_QUEUED": "2",
                              "AGENTVLN_WORKER_THREADS": "4"})


@pytest.fixture
def ticks(session: zenoh.Session, network: Network, bomb_service: Proc) -> Iterator[Ticks]:
    t = Ticks(session, network.keys)
    try:
        wait_for(lambda: len(t.times) >= 5, 30, "the service's ticks")
        yield t
    finally:
        t.close()


def _array_of_empty_maps(size: int) -> bytes:
    n = size - 5
    return b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n


def _nested_empty_maps(size: int, inner: int = 60_000) -> bytes:
    """Arrays of ``inner`` empty maps, in an array: no one container is large."""
    one = b"\xdd" + inner.to_bytes(4, "big") + b"\x80" * inner
    outer = (size - 5) // len(one)
    return b"\xdd" + outer.to_bytes(4, "big") + one * outer


def _payload(what: str) -> tuple[bytes, str]:
    top = LIMIT - 1024
    if what == "msgpack-flat":
        data = _array_of_empty_maps(top - 16)
    elif what == "msgpack-nested":
        data = _nested_empty_maps(top - 16)
    elif what == "msgpack-deep":
        return b"\x81\xa4data" + b"\x91" * 1000 + b"\xc0", "application/msgpack"
    elif what == "json-deep":  # past Python's recursion limit: json.loads raises RecursionError
        return b'{"data": ' + b"[" * 50_000 + b"]" * 50_000 + b"}", "application/json"
    elif what == "json-nested":  # within it: pydantic and the handler would recurse through it
        return b'{"data": ' + b"[" * 500 + b"]" * 500 + b"}", "application/json"
    elif what == "json-wide":
        n = (top - 32) // 3
        return b'{"data": [' + b"{}," * n + b"{}]}", "application/json"
    else:
        raise ValueError(what)
    return b"\x81\xa4data" + data, "application/msgpack"


@pytest.mark.parametrize("skill", ["swallow", "swallow_sync"])
@pytest.mark.parametrize(("what", "code"), [
    ("msgpack-flat", "payload_too_large"),
    ("msgpack-nested", "payload_too_large"),
    ("msgpack-deep", "malformed_payload"),
    ("json-deep", "malformed_payload"),
    ("json-nested", "malformed_payload"),
    ("json-wide", "payload_too_large"),
])
def test_a_payload_bomb_is_refused_and_the_loop_keeps_ticking(session: zenoh.Session, network: Network,
                                                               bomb_service: Proc, ticks: Ticks, skill: str,
                                                               what: str, code: str) -> None:
    payload, encoding = _payload(what)
    key = network.keys.skill("bombs", skill)
    sent = time.monotonic()
    replies = list(session.get(key, payload=payload, encoding=encoding, timeout=30))
    answered = time.monotonic()
    assert len(replies) == 1 and replies[0].err is not None, "the bomb must be refused"
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == code, body
    assert len(body["detail"]) < 300  # no traceback, no echo of the payload
    wait_for(lambda: any(t > answered for t in ticks.times), 10, "a tick after the reply")
    gap = ticks.longest_gap(sent, answered)
    assert gap < 0.5, f"the event loop stalled for {gap:.2f} s (the deadman is 0.5 s)"
    ok = list(session.get(key, payload=b'{"data": 1}', encoding="application/json", timeout=10))
    assert ok[0].ok is not None and bomb_service.alive()


async def test_def_skills_honour_max_concurrency(client: SkillClient, bomb_service: Proc) -> None:
    """Two slots, two waiting: of eight slow def calls at once, four run (never more than two at a
    time) and four are refused as overloaded at once."""
    started = time.monotonic()
    results = await asyncio.gather(*(client.call("bombs/swallow_sync", {"seconds": 0.6}, timeout=20)
                                     for _ in range(8)), return_exceptions=True)
    done = [r for r in results if isinstance(r, dict)]
    refused = [r for r in results if isinstance(r, SkillReplyError)]
    assert len(done) == 4 and len(refused) == 4, results
    assert all(r.code == "overloaded" for r in refused)
    assert max(r["running"] for r in done) <= 2
    assert time.monotonic() - started >= 1.1  # two rounds of two
    assert (await client.call("bombs/swallow_sync", {}, timeout=10))["running"] == 1


async def test_async_skills_share_the_same_slots(client: SkillClient, bomb_service: Proc) -> None:
    results = await asyncio.gather(*(client.call("bombs/swallow", {"seconds": 0.6}, timeout=20)
                                     for _ in range(8)), return_exceptions=True)
    refused = [r for r in results if isinstance(r, SkillReplyError)]
    assert len(refused) == 4 and all(r.code == "overloaded" for r in refused), results
    assert max(r["running"] for r in results if isinstance(r, dict)) <= 2

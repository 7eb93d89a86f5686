"""A router process, the demo skill service process and a client: the skill framework end to end."""

from __future__ import annotations

import asyncio
import json
import time

import msgpack
import numpy as np
import pytest
import zenoh

from agentvln.shared.codec import Encoding
from agentvln.shared.keys import Keys
from agentvln.shared.messages import RGBDFrame
from agentvln.shared.skills import (
    SkillClient,
    SkillDescription,
    SkillInputRejected,
    SkillNotFound,
    SkillReplyError,
    SkillTimeout,
    SkillUnavailable,
    Tau,
)
from tests.support import Proc

pytestmark = pytest.mark.usefixtures("demo")


def raw_get(session: zenoh.Session, key: str, payload: bytes | None = None, encoding: str | None = None) -> zenoh.Reply:
    kwargs = {} if payload is None else {"payload": payload, "encoding": encoding}
    replies = list(session.get(key, timeout=5.0, **kwargs))
    assert len(replies) == 1
    return replies[0]


def error_body(reply: zenoh.Reply) -> dict:
    assert reply.err is not None, "expected an error reply"
    assert str(reply.err.encoding) == "application/json"
    return json.loads(reply.err.payload.to_bytes())


async def test_discovery_lists_every_demo_skill(client: SkillClient) -> None:
    names = [ref.qualified_name for ref in await client.list_skills()]
    assert names == ["demo/add", "demo/echo", "demo/fail", "demo/frame", "demo/wait"]


@pytest.mark.parametrize("encoding", [Encoding.JSON, Encoding.MSGPACK])
async def test_call_in_both_encodings(client: SkillClient, encoding: Encoding) -> None:
    assert (await client.call("demo/add", {"a": 2, "b": 40}, encoding=encoding))["sum"] == 42.0


@pytest.mark.parametrize(("encoding", "loads"), [
    ("application/json", json.loads),
    ("application/msgpack", msgpack.unpackb),
])
def test_reply_comes_in_the_request_encoding(session: zenoh.Session, network, encoding: str, loads) -> None:
    payload = json.dumps({"a": 1, "b": 2}).encode() if "json" in encoding else msgpack.packb({"a": 1, "b": 2})
    reply = raw_get(session, network.keys.skill("demo", "add"), payload, encoding)
    assert reply.ok is not None and str(reply.ok.encoding) == encoding
    assert loads(reply.ok.payload.to_bytes())["sum"] == 3.0


async def test_short_names_resolve_when_unique(client: SkillClient) -> None:
    assert (await client.call("add", {"a": 1, "b": 1}))["sum"] == 2.0
    with pytest.raises(SkillNotFound):
        await client.call("no_such_skill", {})


async def test_describe_gives_schemas_and_tau(client: SkillClient, session: zenoh.Session, network) -> None:
    description = await client.describe("demo/wait")
    assert description.tau is Tau.PLANNING and description.cancellable
    assert description.description.startswith("Wait for a while")
    assert description.input_schema["required"] == ["seconds"]
    assert "reason" in description.output_schema["properties"]
    raw = raw_get(session, network.keys.skill("demo", "add") + "?describe")
    assert SkillDescription.model_validate_json(raw.ok.payload.to_bytes()).tau is Tau.PERCEPTION
    assert len(await client.describe_all()) == 5


@pytest.mark.parametrize("encoding", [Encoding.JSON, Encoding.MSGPACK])
async def test_arrays_cross_intact(client: SkillClient, encoding: Encoding) -> None:
    data = np.random.default_rng(0).standard_normal((7, 5, 3)).astype(np.float32)
    reply = await client.call("demo/echo", {"data": data}, encoding=encoding)
    assert reply["checksum"] == int(data.view(np.uint8).sum())
    frame = await client.call("demo/frame", {"width": 64, "height": 48}, encoding=encoding, output=RGBDFrame)
    assert frame.rgb.shape == (48, 64, 3) and frame.depth.dtype == np.float32
    assert frame.depth[0, 0] == pytest.approx(0.5) and frame.rgb[0, 10, 0] == 10


async def test_fifty_concurrent_calls(client: SkillClient) -> None:
    results = await asyncio.gather(*(client.call("demo/add", {"a": i, "b": 1}) for i in range(50)))
    assert [r["sum"] for r in results] == [i + 1.0 for i in range(50)]


async def test_slow_calls_overlap_instead_of_queueing(client: SkillClient) -> None:
    start = time.monotonic()
    results = await asyncio.gather(*(client.call("demo/wait", {"seconds": 0.5}) for _ in range(20)))
    assert all(r["reason"] == "reached" for r in results)
    assert time.monotonic() - start < 5.0  # serialised they would take 10 s


async def test_raising_skill_errs_and_the_service_lives_on(client: SkillClient, demo: Proc) -> None:
    with pytest.raises(SkillReplyError) as bug:
        await client.call("demo/fail", {"kind": "bug"})
    assert bug.value.code == "skill_failed" and "ZeroDivisionError" in bug.value.detail
    with pytest.raises(SkillReplyError) as domain:
        await client.call("demo/fail", {"kind": "domain"})
    assert domain.value.code == "target_not_visible"
    assert not isinstance(domain.value, SkillInputRejected)
    assert (await client.call("demo/add", {"a": 1, "b": 1}))["sum"] == 2.0 and demo.alive()


@pytest.mark.parametrize(("payload", "encoding", "code"), [
    (b'{"a": 1, "b"', "application/json", "malformed_payload"),
    (b"\xff\xfe not json", None, "malformed_payload"),
    (b"\xc1", "application/msgpack", "malformed_payload"),
    (b"\x92\x01", "application/msgpack", "malformed_payload"),
    (b'{"a": "two", "b": 1}', "application/json", "invalid_input"),
    (b'[1, 2]', "application/json", "invalid_input"),
    (b'{"a": 1, "b": 1}', "application/cbor", "unsupported_encoding"),
])
def test_bad_requests_get_clear_errors(session: zenoh.Session, network, demo: Proc, payload: bytes,
                                       encoding: str | None, code: str) -> None:
    key = network.keys.skill("demo", "add")
    body = error_body(raw_get(session, key, payload, encoding))
    assert body["error"] == code and body["detail"]
    assert raw_get(session, key, b'{"a": 1, "b": 1}', "application/json").ok is not None and demo.alive()


def test_schema_errors_say_which_field(session: zenoh.Session, network) -> None:
    body = error_body(raw_get(session, network.keys.skill("demo", "add"), b'{"a": "x"}', "application/json"))
    assert body["error"] == "invalid_input"
    assert {tuple(e["loc"]) for e in body["data"]["errors"]} == {("a",), ("b",)}


async def test_oversize_payload_is_refused_before_decoding(client: SkillClient, demo: Proc) -> None:
    big = np.zeros(2 * 1024 * 1024, np.uint8)  # the demo service allows 1 MiB
    with pytest.raises(SkillInputRejected) as exc:
        await client.call("demo/echo", {"data": big})
    assert exc.value.code == "payload_too_large"
    small = await client.call("demo/echo", {"data": np.ones(1000, np.uint8)})
    assert small["checksum"] == 1000 and demo.alive()


@pytest.mark.parametrize("array", [
    {"dtype": "object", "shape": [1], "data": b"\x00" * 8},
    {"dtype": "float32", "shape": [4], "data": b"\x00" * 15},
    {"dtype": "float32", "shape": [-1], "data": b""},
    {"dtype": "float32", "shape": "nope", "data": b""},
])
def test_malformed_arrays_are_invalid_input(session: zenoh.Session, network, array: dict) -> None:
    payload = msgpack.packb({"data": array})
    body = error_body(raw_get(session, network.keys.skill("demo", "echo"), payload, "application/msgpack"))
    assert body["error"] == "invalid_input"


def test_bad_call_id_is_refused(session: zenoh.Session, network) -> None:
    body = error_body(raw_get(session, network.keys.skill("demo", "add") + "?call_id=a*b", b'{"a":1,"b":1}',
                              "application/json"))
    assert body["error"] == "bad_parameters"


async def test_progress_and_cancel(client: SkillClient) -> None:
    events = []
    call = asyncio.create_task(client.call("demo/wait", {"seconds": 20, "tick": 0.05}, call_id="cancel-me",
                                           on_progress=events.append, timeout=30))
    await asyncio.sleep(0.6)
    assert await client.cancel("demo/wait", "cancel-me") == ["cancel-me"]
    result = await asyncio.wait_for(call, 5)
    assert result["reason"] == "cancelled" and result["waited"] < 5
    assert len(events) >= 3 and [e.seq for e in events] == sorted(e.seq for e in events)
    assert await client.cancel("demo/wait", "cancel-me") == []  # nothing left in flight


async def _progress_stops(session: zenoh.Session, keys: Keys, call_id: str, start) -> float:
    """Start a call with ``start`` and return the seconds its progress went on after it was abandoned."""
    last = [0.0]
    sub = session.declare_subscriber(keys.progress("demo", "wait", call_id), lambda _s: last.__setitem__(0, time.monotonic()))
    try:
        await asyncio.sleep(0.3)  # let the subscription reach the router
        abandoned = await start()
        await asyncio.sleep(1.5)
        return last[0] - abandoned
    finally:
        sub.undeclare()


async def test_a_timed_out_call_is_cancelled_on_the_skill(client: SkillClient, session: zenoh.Session, network) -> None:
    async def start() -> float:
        with pytest.raises(SkillTimeout):
            await client.call("demo/wait", {"seconds": 30, "tick": 0.05}, call_id="slowpoke", timeout=0.5)
        return time.monotonic()

    assert await _progress_stops(session, network.keys, "slowpoke", start) < 0.5


async def test_an_abandoned_call_is_cancelled_on_the_skill(client: SkillClient, session: zenoh.Session, network) -> None:
    async def start() -> float:
        task = asyncio.create_task(client.call("demo/wait", {"seconds": 30, "tick": 0.05}, call_id="gone", timeout=60))
        await asyncio.sleep(0.5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return time.monotonic()

    assert await _progress_stops(session, network.keys, "gone", start) < 0.5


async def test_missing_skill_is_unavailable_at_once(client: SkillClient) -> None:
    start = time.monotonic()
    with pytest.raises(SkillUnavailable):
        await client.call("demo/not_served", {})
    assert time.monotonic() - start < 1.0

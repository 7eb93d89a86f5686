"""A router process, the demo skill service process and a client: the skill framework end to end."""

from __future__ import annotations

import asyncio
import gc
import json
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from pydantic import BaseModel

from agentvln.shared.codec import Encoding
from agentvln.shared.keys import Keys
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame
from agentvln.shared.service import Service
from agentvln.shared.skills import (
    SkillClient,
    SkillDescription,
    SkillError,
    SkillInputRejected,
    SkillNotFound,
    SkillReplyError,
    SkillSet,
    SkillTimeout,
    SkillUnavailable,
    Tau,
)
from tests.support import REPO, Proc

pytestmark = pytest.mark.usefixtures("demo")

# -- a service of def (blocking) handlers, served from this file by `agentvln serve` ---------

sync_skills = SkillSet("sync")


class Nap(BaseModel):
    n: int = 0
    seconds: float = 0.0
    fail: str = ""


class Napped(BaseModel):
    n: int
    thread: str


@sync_skills.skill(tau=Tau.PERCEPTION)
def quick(request: Nap) -> Napped:
    """Answer at once; sleeps (blocks its thread) when asked to."""
    if request.seconds:
        time.sleep(request.seconds)
    if request.fail == "domain":
        raise SkillError("no_such_thing", "asked to fail")
    if request.fail == "bug":
        raise ZeroDivisionError("division by zero")
    return Napped(n=request.n, thread=threading.current_thread().name)


@sync_skills.skill(tau=Tau.PERCEPTION)
def echo_frame(request: RGBDFrame) -> RGBDFrame:
    """Return the frame it was sent."""
    return request


SYNC_SERVICE = Service(name="sync", skills=sync_skills)

stopper_skills = SkillSet("stopper")


@stopper_skills.skill(tau=Tau.PERCEPTION)
def nap(request: Nap) -> Napped:
    """Block a worker thread for a while."""
    time.sleep(request.seconds)
    return Napped(n=request.n, thread=threading.current_thread().name)


STOPPER_SERVICE = Service(name="stopper", skills=stopper_skills)


@pytest.fixture(scope="module")
def sync_service(network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> Proc:
    from tests.conftest import start_service

    log = tmp_path_factory.mktemp("sync") / "sync.log"
    return start_service(network, session, f"{Path(__file__).resolve()}:SYNC_SERVICE", "sync", 2, log,
                         env={"PYTHONPATH": str(REPO), "AGENTVLN_WORKER_THREADS": "4"})


def big_frame() -> RGBDFrame:
    rng = np.random.default_rng(1)
    return RGBDFrame(seq=3, stamp=1.5, intrinsics=CameraIntrinsics.from_hfov(), pose=Pose(),
                     rgb=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                     depth=rng.random((480, 640), dtype=np.float32))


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
    # only demo's: the module's other services (sync, stopper) are live too once a test has started them
    names = [ref.qualified_name for ref in await client.list_skills() if ref.service == "demo"]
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
    assert sorted(d.name for d in await client.describe_all() if d.service == "demo") == \
        ["add", "echo", "fail", "frame", "wait"]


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


# -- def handlers: from zenoh's thread straight to a worker --------------------------------

@pytest.mark.parametrize("encoding", [Encoding.JSON, Encoding.MSGPACK])
async def test_def_handlers_run_on_worker_threads(client: SkillClient, sync_service: Proc, encoding: Encoding) -> None:
    reply = await client.call("sync/quick", {"n": 4}, encoding=encoding)
    assert reply["n"] == 4 and reply["thread"].startswith("skill-worker")


async def test_def_handler_errors_stay_typed(client: SkillClient, sync_service: Proc) -> None:
    with pytest.raises(SkillReplyError) as domain:
        await client.call("sync/quick", {"fail": "domain"})
    assert domain.value.code == "no_such_thing" and not isinstance(domain.value, SkillInputRejected)
    with pytest.raises(SkillReplyError) as bug:
        await client.call("sync/quick", {"fail": "bug"})
    assert bug.value.code == "skill_failed" and "ZeroDivisionError" in bug.value.detail
    with pytest.raises(SkillInputRejected) as bad:
        await client.call("sync/quick", {"n": "four"})
    assert bad.value.code == "invalid_input"
    assert (await client.call("sync/quick", {"n": 1}))["n"] == 1 and sync_service.alive()


async def test_a_blocking_def_handler_stalls_nothing(client: SkillClient, sync_service: Proc) -> None:
    slow = asyncio.create_task(client.call("sync/quick", {"n": -1, "seconds": 1.5}, timeout=10))
    await asyncio.sleep(0.3)  # the slow call now holds one worker thread
    start = time.monotonic()
    quick = await asyncio.gather(*(client.call("sync/quick", {"n": i}) for i in range(20)))
    description = await client.describe("sync/quick")
    assert time.monotonic() - start < 1.0 and not slow.done()  # answered while the slow call sleeps
    assert [r["n"] for r in quick] == list(range(20)) and description.name == "quick"
    assert (await slow)["n"] == -1


async def test_fifty_concurrent_def_handler_calls(client: SkillClient, sync_service: Proc) -> None:
    results = await asyncio.gather(*(client.call("sync/quick", {"n": i}) for i in range(50)))
    assert [r["n"] for r in results] == list(range(50))


async def test_a_frame_crosses_intact_both_ways(client: SkillClient, sync_service: Proc) -> None:
    frame = big_frame()  # 2.1 MB each way: staged in shared memory by both ends
    for _ in range(3):
        back = await client.call("sync/echo_frame", frame, output=RGBDFrame)
        assert np.array_equal(back.rgb, frame.rgb) and np.array_equal(back.depth, frame.depth)
        assert back.seq == 3 and back.intrinsics == frame.intrinsics


async def test_forty_concurrent_frames_all_arrive_intact(client: SkillClient,
                                                                            sync_service: Proc) -> None:
    frames = []
    for k in range(40):  # 86 MB each way at once, through the router
        frame = big_frame()
        frame.rgb[0, 0, 0] = k
        frame.seq = k
        frames.append(frame)
    backs = await asyncio.gather(*(client.call("sync/echo_frame", f, output=RGBDFrame, timeout=60) for f in frames))
    for k, back in enumerate(backs):
        assert back.seq == k and back.rgb[0, 0, 0] == k
        assert np.array_equal(back.depth, frames[k].depth)
    del backs
    gc.collect()


async def test_sigterm_answers_a_running_def_handler(client: SkillClient, network, session: zenoh.Session,
                                                     tmp_path: Path) -> None:
    from tests.conftest import start_service

    proc = start_service(network, session, f"{Path(__file__).resolve()}:STOPPER_SERVICE", "stopper", 1,
                         tmp_path / "stopper.log", env={"PYTHONPATH": str(REPO)})
    short = asyncio.create_task(client.call("stopper/nap", {"n": 1, "seconds": 0.8}, timeout=20))
    stuck = asyncio.create_task(client.call("stopper/nap", {"n": 2, "seconds": 30}, timeout=20))
    await asyncio.sleep(0.4)
    start = time.monotonic()
    proc.popen.terminate()
    assert (await short)["n"] == 1  # finished within the grace period: its reply still went out
    with pytest.raises((SkillReplyError, SkillUnavailable)) as gone:
        await stuck
    assert getattr(gone.value, "code", "shutting_down") == "shutting_down"
    assert time.monotonic() - start < 5.0
    assert proc.popen.wait(10) == 0


# -- the blocking client call ----------------------------------------------------------------

async def test_call_sync_behaves_like_call(client: SkillClient, sync_service: Proc) -> None:
    assert (await asyncio.to_thread(client.call_sync, "demo/add", {"a": 2, "b": 40}))["sum"] == 42.0
    back = await asyncio.to_thread(client.call_sync, "sync/echo_frame", big_frame(), output=RGBDFrame)
    assert back.depth.shape == (480, 640)
    assert (await asyncio.to_thread(client.call_sync, "add", {"a": 1, "b": 1}))["sum"] == 2.0
    with pytest.raises(SkillUnavailable):
        await asyncio.to_thread(client.call_sync, "demo/not_served", {})
    with pytest.raises(SkillReplyError):
        await asyncio.to_thread(client.call_sync, "demo/fail", {"kind": "domain"})
    with pytest.raises(RuntimeError, match="event loop"):  # it would block this loop
        client.call_sync("demo/add", {"a": 1, "b": 1})


async def test_a_timed_out_sync_call_is_cancelled_on_the_skill(client: SkillClient, session: zenoh.Session,
                                                               network) -> None:
    events = []

    def call() -> None:
        with pytest.raises(SkillTimeout):
            client.call_sync("demo/wait", {"seconds": 30, "tick": 0.05}, call_id="sync-slowpoke", timeout=0.5,
                             on_progress=events.append)

    async def start() -> float:
        await asyncio.to_thread(call)
        return time.monotonic()

    assert await _progress_stops(session, network.keys, "sync-slowpoke", start) < 0.5
    assert events and events[0].call_id == "sync-slowpoke"

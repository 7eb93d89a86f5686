"""Skill-call round trip through the Python router, next to a raw loopback TCP echo of the same bytes.

    .venv/bin/python benchmarks/skill_roundtrip.py [--rounds 5] [--json results.json]

Three processes besides this one: `agentvln router`, `agentvln serve` of the skills below, and a
TCP echo server. Each round measures, one call at a time, a tiny request and a 640x480 RGB +
float32 depth frame (RGBDFrame, msgpack, ~2.1 MB each way) through the skill framework, and the
same payload bytes echoed over a plain TCP socket (length-prefixed, TCP_NODELAY, scatter-gather
sends, no copies in the echo server). Rounds interleave the cases so machine noise hits them
alike; the ratios are the figures to compare.

Every skill comes twice: an ``async def`` handler (run on the service's event loop) and a plain
``def`` handler (``_worker``: run on a worker thread straight from zenoh's callback); ``_sync``
cases call with the blocking ``SkillClient.call_sync`` instead of ``await call``. The issue's frame
case is the frame echoed each way; a robot's usual shape, a tiny request answered with a frame
(``frame_reply``), is measured too, against TCP sending the same reply bytes.

Frames go through zenoh (staged in its shared memory when AGENTVLN_ZENOH_SHM allows); the by-reference
path this benchmark once compared against was removed when it bought under 5 % end to end
(benchmarks/decision_trip.py, docs/performance.md).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from pydantic import BaseModel

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from agentvln.shared.codec import Encoding, encode  # noqa: E402
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame  # noqa: E402
from agentvln.shared.service import Service  # noqa: E402
from agentvln.shared.skills import SkillSet, Tau  # noqa: E402

skills = SkillSet("bench")


class Ping(BaseModel):
    n: int = 0


@skills.skill(tau=Tau.PERCEPTION)
async def ping(request: Ping) -> Ping:
    """Answer at once (the tiny round trip)."""
    return request


@skills.skill(tau=Tau.PERCEPTION)
def ping_worker(request: Ping) -> Ping:
    """Answer at once, from a worker thread (a def handler)."""
    return request


@skills.skill(tau=Tau.PERCEPTION)
async def echo_frame(request: RGBDFrame) -> RGBDFrame:
    """Return the frame it was sent (the RGB-D round trip)."""
    return request


@skills.skill(tau=Tau.PERCEPTION)
def echo_frame_worker(request: RGBDFrame) -> RGBDFrame:
    """Return the frame it was sent, from a worker thread."""
    return request


class FrameRequest(BaseModel):
    seq: int = 0


_FRAME: list[RGBDFrame] = []


def latest_frame() -> RGBDFrame:
    if not _FRAME:
        _FRAME.append(make_frame())
    return _FRAME[0]


@skills.skill(tau=Tau.PERCEPTION)
async def get_frame(request: FrameRequest) -> RGBDFrame:
    """Return the latest frame (a tiny request answered with a frame, as a camera skill is)."""
    return latest_frame()


@skills.skill(tau=Tau.PERCEPTION)
def get_frame_worker(request: FrameRequest) -> RGBDFrame:
    """Return the latest frame, from a worker thread."""
    return latest_frame()


RAW_PING, RAW_ECHO, RAW_FRAME = "agentvln/bench/raw/ping", "agentvln/bench/raw/echo", "agentvln/bench/raw/frame"


@contextlib.asynccontextmanager
async def raw_floor(settings: object, session: zenoh.Session) -> AsyncIterator[None]:
    """Bare callback queryables beside the skills: the transport floor, with no framework at all."""

    def ping(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b"\x81\xa1n\x01", encoding="application/msgpack")

    def echo(query: zenoh.Query) -> None:  # the one copy any decoder must make, then straight back
        query.reply(query.key_expr, query.payload.to_bytes(), encoding="application/msgpack")

    frame_bytes = encode(latest_frame(), Encoding.MSGPACK)

    def frame(query: zenoh.Query) -> None:  # the frame's bytes, encoded once
        query.reply(query.key_expr, frame_bytes, encoding="application/msgpack")

    entities = [session.declare_queryable(RAW_PING, zenoh.handlers.Callback(ping, indirect=False)),
                session.declare_queryable(RAW_ECHO, zenoh.handlers.Callback(echo, indirect=False)),
                session.declare_queryable(RAW_FRAME, zenoh.handlers.Callback(frame, indirect=False))]
    try:
        yield None
    finally:
        for entity in entities:
            entity.undeclare()


SERVICE = Service(name="bench", skills=skills, lifespan=raw_floor)


# -- raw TCP baseline ------------------------------------------------------------------------

def _recv_exact(sock: socket.socket, buf: memoryview) -> None:
    got = 0
    while got < len(buf):
        n = sock.recv_into(buf[got:])
        if n == 0:
            raise ConnectionError("peer closed")
        got += n


def tcp_echo_server(port: int) -> None:
    """Echo each length-prefixed message; a message ``SEND`` + n asks for n bytes back instead.

    As strong as plain sockets get: the body is received into a reused buffer and sent back with
    its header in one scatter-gather ``sendmsg``, no copies in Python.
    """
    with socket.create_server(("127.0.0.1", port)) as server:
        conn, _ = server.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        header = bytearray(4)
        body = bytearray(1 << 16)
        with conn:
            while True:
                try:
                    _recv_exact(conn, memoryview(header))
                except ConnectionError:
                    return
                n = struct.unpack("!I", header)[0]
                if n > len(body):
                    body = bytearray(n)
                view = memoryview(body)[:n]
                _recv_exact(conn, view)
                if n == 8 and view[:4] == b"SEND":
                    size = struct.unpack("!I", view[4:])[0]
                    if size > len(body):
                        body = bytearray(size)
                    view = memoryview(body)[:size]
                    header = bytearray(struct.pack("!I", size))
                conn.sendmsg([header, view])


class TcpEcho:
    def __init__(self, port: int) -> None:
        deadline = time.monotonic() + 10
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port))
                break
            except ConnectionRefusedError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def roundtrip(self, payload: bytes) -> bytearray:
        """Send ``payload`` and receive the answer into a fresh buffer (what a caller keeps)."""
        self.sock.sendmsg([struct.pack("!I", len(payload)), payload])
        header = bytearray(4)
        _recv_exact(self.sock, memoryview(header))
        body = bytearray(struct.unpack("!I", header)[0])
        _recv_exact(self.sock, memoryview(body))
        return body

    def fetch(self, size: int) -> bytearray:
        """A tiny request answered with ``size`` bytes."""
        return self.roundtrip(b"SEND" + struct.pack("!I", size))


# -- harness ---------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_frame() -> RGBDFrame:
    rng = np.random.default_rng(0)
    return RGBDFrame(seq=0, stamp=time.time(), intrinsics=CameraIntrinsics.from_hfov(), pose=Pose(),
                     rgb=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                     depth=rng.random((480, 640), dtype=np.float32) * 5)


def percentiles(samples: list[float]) -> dict[str, float]:
    a = np.array(samples) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": len(samples)}


async def wait_ready(client: object, deadline_s: float = 60.0) -> None:
    """Wait until the benchmark's service answers (processes start slowly on a busy machine)."""
    from agentvln.shared.skills import SkillUnavailable

    deadline = time.monotonic() + deadline_s
    while True:
        try:
            await client.call("bench/ping", Ping(n=1), output=Ping, timeout=2.0)
            return
        except SkillUnavailable:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


CASES = ("skill_tiny", "skill_tiny_worker", "skill_tiny_worker_sync", "raw_zenoh_tiny", "tcp_tiny",
         "skill_frame", "skill_frame_worker", "skill_frame_worker_sync", "raw_zenoh_frame", "tcp_frame",
         "skill_frame_reply", "skill_frame_reply_worker", "raw_zenoh_frame_reply", "tcp_frame_reply")


def measure(endpoint: str, tcp_port: int, rounds: int, tiny_n: int, frame_n: int,
            only: set[str] | None = None) -> dict[str, list[float]]:
    """Time every case; async calls run on one event loop, blocking ones on this thread with no loop."""
    from agentvln.shared.config import ZenohSettings
    from agentvln.shared.skills import SkillClient
    from agentvln.shared.zenoh_session import open_session

    loop = asyncio.new_event_loop()
    settings = ZenohSettings(zenoh_connect=[endpoint], robot="bench")  # retry: the router may be slow to start
    session = open_session(settings)
    client = SkillClient(session, settings.keys)
    loop.run_until_complete(wait_ready(client))
    tcp = TcpEcho(tcp_port)
    frame = make_frame()
    frame_bytes = encode(frame, Encoding.MSGPACK)
    tiny_bytes = encode(Ping(n=1), Encoding.MSGPACK)
    samples: dict[str, list[float]] = {k: [] for k in CASES if not only or k in only}

    def raw(key: str, payload: bytes) -> None:  # sync get, as light as a zenoh client gets
        replies = list(session.get(key, payload=payload, encoding="application/msgpack"))
        replies[0].ok.payload.to_bytes()

    async def skill_frame(name: str) -> None:
        back = await client.call(name, frame, output=RGBDFrame)
        assert back.depth.shape == (480, 640)

    async def skill_frame_reply(name: str) -> None:
        back = await client.call(name, FrameRequest(seq=1), output=RGBDFrame)
        assert back.depth.shape == (480, 640)

    async def timed_async(fn: Any, n: int, out: list[float]) -> None:
        for _ in range(n):
            t = time.perf_counter()
            await fn()
            out.append(time.perf_counter() - t)

    def timed(is_async: bool, fn: Any, n: int, out: list[float]) -> None:
        if is_async:
            loop.run_until_complete(timed_async(fn, n, out))
            return
        for _ in range(n):
            t = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t)

    # (name, is_async, fn, calls per round)
    plan = [
        ("skill_tiny", True, lambda: client.call("bench/ping", Ping(n=1), output=Ping), tiny_n),
        ("skill_tiny_worker", True, lambda: client.call("bench/ping_worker", Ping(n=1), output=Ping), tiny_n),
        ("skill_tiny_worker_sync", False, lambda: client.call_sync("bench/ping_worker", Ping(n=1), output=Ping),
         tiny_n),
        ("raw_zenoh_tiny", False, lambda: raw(RAW_PING, tiny_bytes), tiny_n),
        ("tcp_tiny", False, lambda: tcp.roundtrip(tiny_bytes), tiny_n),
        ("skill_frame", True, lambda: skill_frame("bench/echo_frame"), frame_n),
        ("skill_frame_worker", True, lambda: skill_frame("bench/echo_frame_worker"), frame_n),
        ("skill_frame_worker_sync", False, lambda: client.call_sync("bench/echo_frame_worker", frame, output=RGBDFrame),
         frame_n),
        ("raw_zenoh_frame", False, lambda: raw(RAW_ECHO, frame_bytes), frame_n),
        ("tcp_frame", False, lambda: tcp.roundtrip(frame_bytes), frame_n),
        ("skill_frame_reply", True, lambda: skill_frame_reply("bench/get_frame"), frame_n),
        ("skill_frame_reply_worker", True, lambda: skill_frame_reply("bench/get_frame_worker"), frame_n),
        ("raw_zenoh_frame_reply", False, lambda: raw(RAW_FRAME, tiny_bytes), frame_n),
        ("tcp_frame_reply", False, lambda: tcp.fetch(len(frame_bytes)), frame_n),
    ]
    plan = [case for case in plan if case[0] in samples]
    try:
        for _name, is_async, fn, n in plan:  # warm up every path and the shared-memory pools
            timed(is_async, fn, 50 if n == tiny_n else 10, [])
        for r in range(rounds):
            for name, is_async, fn, n in plan:
                timed(is_async, fn, n, samples[name])
            print(f"round {r + 1}/{rounds} done", file=sys.stderr)
    finally:
        tcp.sock.close()
        session.close()
        loop.close()
    samples["_frame_bytes"] = [float(len(frame_bytes))]
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--tiny", type=int, default=500, help="tiny calls per case per round")
    parser.add_argument("--frames", type=int, default=40, help="frame calls per case per round")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--only", help="comma-separated cases to run (default: all)")
    args = parser.parse_args()

    agentvln = str(Path(sys.executable).parent / "agentvln")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tcp_port = free_port()
    env = {**os.environ, "AGENTVLN_ZENOH_CONNECT": endpoint, "AGENTVLN_ROBOT": "bench", "AGENTVLN_LOG_LEVEL": "WARNING"}
    procs = [
        subprocess.Popen([agentvln, "router", "--listen", endpoint], env=env),
        subprocess.Popen([agentvln, "serve", f"{Path(__file__).resolve()}:SERVICE"], env=env),
        subprocess.Popen([sys.executable, __file__, "--tcp-echo-server", str(tcp_port)]),
    ]
    try:
        only = set(args.only.split(",")) if args.only else None
        samples = measure(endpoint, tcp_port, args.rounds, args.tiny, args.frames, only)
    finally:
        for p in reversed(procs):  # the service first, while its router is still there
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    frame_bytes = int(samples.pop("_frame_bytes")[0])
    stats = {name: percentiles(s) for name, s in samples.items()}

    # (case, what it is compared with): the tiny target is absolute, the frame targets are ratios to TCP
    comparisons = [(c, "raw_zenoh_tiny") for c in ("skill_tiny", "skill_tiny_worker", "skill_tiny_worker_sync")]
    comparisons += [(c, "tcp_frame") for c in ("skill_frame", "skill_frame_worker", "skill_frame_worker_sync",
                                                 "raw_zenoh_frame")]
    comparisons += [(c, "tcp_frame_reply") for c in ("skill_frame_reply", "skill_frame_reply_worker",
                                                       "raw_zenoh_frame_reply")]
    comparisons = [(c, base) for c, base in comparisons if c in stats and base in stats]
    ratios = {f"{c}_p50_vs_{base}": stats[c]["p50_ms"] / stats[base]["p50_ms"] for c, base in comparisons}
    machine = f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\nskill round trip via the Python router ({machine}, load {load}); "
          f"frame = {frame_bytes:,} B msgpack")
    print(f"{'case':<26}{'p50 ms':>10}{'p99 ms':>10}{'n':>8}")
    for name, st in stats.items():
        print(f"{name:<26}{st['p50_ms']:>10.3f}{st['p99_ms']:>10.3f}{st['n']:>8}")
    for c, base in comparisons:
        r50 = stats[c]["p50_ms"] / stats[base]["p50_ms"]
        r99 = stats[c]["p99_ms"] / stats[base]["p99_ms"]
        if base == "raw_zenoh_tiny":
            print(f"{c:<26} p50 {stats[c]['p50_ms']:.3f} ms (target <= 0.5 ms); x{r50:.2f} the bare zenoh floor")
        else:
            print(f"{c:<26} p50 x{r50:.2f} {base} (target <= 1.5), p99 x{r99:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "load": load, "frame_bytes": frame_bytes,
                                         "stats": stats, "ratios": ratios}, indent=2))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--tcp-echo-server":
        tcp_echo_server(int(sys.argv[2]))
    else:
        main()

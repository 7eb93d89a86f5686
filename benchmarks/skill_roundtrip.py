"""Skill-call round trip through the Python router, next to a raw loopback TCP echo of the same bytes.

    .venv/bin/python benchmarks/skill_roundtrip.py [--rounds 5] [--json results.json]

Three processes besides this one: `agentvln router`, `agentvln serve` of the skills below, and a
TCP echo server. Each round measures, one call at a time, a tiny request and a 640x480 RGB +
float32 depth frame (RGBDFrame, msgpack, ~2.1 MB each way) through the skill framework, and the
same payload bytes echoed over a plain TCP socket (length-prefixed, TCP_NODELAY). Rounds
interleave the cases so machine noise hits them alike; the ratios are the figures to compare.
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
async def echo_frame(request: RGBDFrame) -> RGBDFrame:
    """Return the frame it was sent (the RGB-D round trip)."""
    return request


RAW_PING, RAW_ECHO = "agentvln/bench/raw/ping", "agentvln/bench/raw/echo"


@contextlib.asynccontextmanager
async def raw_floor(settings: object, session: zenoh.Session) -> AsyncIterator[None]:
    """Bare callback queryables beside the skills: the transport floor, with no framework at all."""

    def ping(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b"\x81\xa1n\x01", encoding="application/msgpack")

    def echo(query: zenoh.Query) -> None:  # the one copy any decoder must make, then straight back
        query.reply(query.key_expr, query.payload.to_bytes(), encoding="application/msgpack")

    entities = [session.declare_queryable(RAW_PING, zenoh.handlers.Callback(ping, indirect=False)),
                session.declare_queryable(RAW_ECHO, zenoh.handlers.Callback(echo, indirect=False))]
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
    with socket.create_server(("127.0.0.1", port)) as server:
        conn, _ = server.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        header = bytearray(4)
        with conn:
            while True:
                try:
                    _recv_exact(conn, memoryview(header))
                except ConnectionError:
                    return
                body = bytearray(struct.unpack("!I", header)[0])
                _recv_exact(conn, memoryview(body))
                conn.sendall(header + body)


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

    def roundtrip(self, payload: bytes) -> None:
        self.sock.sendall(struct.pack("!I", len(payload)) + payload)
        header = bytearray(4)
        _recv_exact(self.sock, memoryview(header))
        body = bytearray(struct.unpack("!I", header)[0])
        _recv_exact(self.sock, memoryview(body))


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


async def measure(endpoint: str, tcp_port: int, rounds: int, tiny_n: int, frame_n: int) -> dict[str, list[float]]:
    from agentvln.shared.config import ZenohSettings
    from agentvln.shared.skills import SkillClient
    from agentvln.shared.zenoh_session import open_session

    settings = ZenohSettings(zenoh_connect=[endpoint], robot="bench", zenoh_connect_retry=False)
    session = open_session(settings)
    client = SkillClient(session, settings.keys)
    tcp = TcpEcho(tcp_port)
    frame = make_frame()
    frame_bytes = encode(frame, Encoding.MSGPACK)
    tiny_bytes = encode(Ping(n=1), Encoding.MSGPACK)
    samples: dict[str, list[float]] = {
        k: [] for k in ("skill_tiny", "raw_zenoh_tiny", "tcp_tiny", "skill_frame", "raw_zenoh_frame", "tcp_frame")}

    def raw(key: str, payload: bytes) -> None:  # sync get, as light as a zenoh client gets
        replies = list(session.get(key, payload=payload, encoding="application/msgpack"))
        replies[0].ok.payload.to_bytes()

    try:
        for _ in range(50):  # warm up both paths and the shared-memory pools
            await client.call("bench/ping", Ping(n=1), output=Ping)
            tcp.roundtrip(tiny_bytes)
        for _ in range(5):
            await client.call("bench/echo_frame", frame, output=RGBDFrame)
            tcp.roundtrip(frame_bytes)
        for r in range(rounds):
            for _ in range(tiny_n):
                t = time.perf_counter()
                await client.call("bench/ping", Ping(n=1), output=Ping)
                samples["skill_tiny"].append(time.perf_counter() - t)
            for _ in range(tiny_n):
                t = time.perf_counter()
                raw(RAW_PING, tiny_bytes)
                samples["raw_zenoh_tiny"].append(time.perf_counter() - t)
            for _ in range(tiny_n):
                t = time.perf_counter()
                tcp.roundtrip(tiny_bytes)
                samples["tcp_tiny"].append(time.perf_counter() - t)
            for _ in range(frame_n):
                t = time.perf_counter()
                back = await client.call("bench/echo_frame", frame, output=RGBDFrame)
                samples["skill_frame"].append(time.perf_counter() - t)
            assert back.depth.shape == (480, 640)
            for _ in range(frame_n):
                t = time.perf_counter()
                raw(RAW_ECHO, frame_bytes)
                samples["raw_zenoh_frame"].append(time.perf_counter() - t)
            for _ in range(frame_n):
                t = time.perf_counter()
                tcp.roundtrip(frame_bytes)
                samples["tcp_frame"].append(time.perf_counter() - t)
            print(f"round {r + 1}/{rounds} done", file=sys.stderr)
    finally:
        tcp.sock.close()
        session.close()
    samples["_frame_bytes"] = [float(len(frame_bytes))]
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--tiny", type=int, default=500, help="tiny calls per case per round")
    parser.add_argument("--frames", type=int, default=40, help="frame calls per case per round")
    parser.add_argument("--json", type=Path, help="also write the figures here")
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
        time.sleep(2.0)
        samples = asyncio.run(measure(endpoint, tcp_port, args.rounds, args.tiny, args.frames))
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(10)
    frame_bytes = int(samples.pop("_frame_bytes")[0])
    stats = {name: percentiles(s) for name, s in samples.items()}
    ratios = {
        "frame_p50_vs_tcp": stats["skill_frame"]["p50_ms"] / stats["tcp_frame"]["p50_ms"],
        "frame_p99_vs_tcp": stats["skill_frame"]["p99_ms"] / stats["tcp_frame"]["p99_ms"],
        "raw_frame_p50_vs_tcp": stats["raw_zenoh_frame"]["p50_ms"] / stats["tcp_frame"]["p50_ms"],
        "tiny_p50_vs_raw_zenoh": stats["skill_tiny"]["p50_ms"] / stats["raw_zenoh_tiny"]["p50_ms"],
    }
    machine = f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"\nskill round trip via the Python router ({machine}); frame = {frame_bytes:,} B msgpack each way")
    print(f"{'case':<18}{'p50 ms':>10}{'p99 ms':>10}{'n':>8}")
    for name, s in stats.items():
        print(f"{name:<18}{s['p50_ms']:>10.3f}{s['p99_ms']:>10.3f}{s['n']:>8}")
    print(f"tiny  skill p50 {stats['skill_tiny']['p50_ms']:.3f} ms (target <= 0.5 ms); "
          f"x{ratios['tiny_p50_vs_raw_zenoh']:.2f} the bare zenoh floor")
    print(f"frame skill p50 x{ratios['frame_p50_vs_tcp']:.2f} the raw TCP echo (target <= 1.5), "
          f"p99 x{ratios['frame_p99_vs_tcp']:.2f}; bare zenoh floor x{ratios['raw_frame_p50_vs_tcp']:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "frame_bytes": frame_bytes, "stats": stats,
                                         "ratios": ratios}, indent=2))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--tcp-echo-server":
        tcp_echo_server(int(sys.argv[2]))
    else:
        main()

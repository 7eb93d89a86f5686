"""What zenoh shared memory saves: a 640x480 RGB-D frame (~2.1 MB) published to another process and
published back, through a router, with zenoh's shared memory on and off in the same run.

    .venv/bin/python benchmarks/zenoh_shm.py [--rounds 5] [--frames 40] [--json results.json]

Frames on pub/sub (``sensor/rgbd``: body -> perception, gateway, recorder) and large skill replies
(``observe``) go through zenoh, in its shared memory when it is on. In a container whose
memory-lock limit is below zenoh's pools (Docker's default 8 MiB; docker-compose.yml lifts it with
AGENTVLN_MEMLOCK=-1) the services turn zenoh's shared memory off: this is its price there.

Two routers and two echo processes run side by side, one pair per setting; rounds alternate the
settings so machine noise hits both alike. Needs the right to lock 33 MiB a process (root, or a
memlock limit that high): the "on" case is refused otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from agentvln.shared.config import ZenohSettings  # noqa: E402
from agentvln.shared.zenoh_session import memlock_budget_bytes, open_session  # noqa: E402

FRAME_BYTES = 640 * 480 * 3 + 640 * 480 * 4 + 256  # RGB uint8 + depth float32 + header
AGENTVLN = str(Path(sys.executable).parent / "agentvln")

ECHO = """
import sys, threading
from agentvln.shared.config import ZenohSettings
from agentvln.shared.zenoh_session import open_session
endpoint, shm = sys.argv[1], sys.argv[2]
session = open_session(ZenohSettings(zenoh_connect=[endpoint], zenoh_connect_retry=False, zenoh_shm=shm))
pong = session.declare_publisher("bench/pong")
sub = session.declare_subscriber("bench/ping", lambda s: pong.put(s.payload))
print("ready", flush=True)
sys.stdin.read()
session.close()
"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


class Pair:
    """A router and an echo process with zenoh shared memory ``shm`` ("on" / "off")."""

    def __init__(self, shm: str, port: int) -> None:
        self.shm = shm
        self.endpoint = f"tcp/127.0.0.1:{port}"
        env = {**os.environ, "AGENTVLN_ZENOH_SHM": shm}
        self.router = subprocess.Popen([AGENTVLN, "router", "--listen", self.endpoint], env=env,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while not listening(port):
            assert time.monotonic() < deadline and self.router.poll() is None, "the router did not start"
            time.sleep(0.05)
        self.echo = subprocess.Popen([sys.executable, "-c", ECHO, self.endpoint, shm], env=env, cwd=REPO,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.echo.stdout is not None and self.echo.stdout.readline().strip() == "ready"
        self.session = open_session(ZenohSettings(zenoh_connect=[self.endpoint], zenoh_connect_retry=False,
                                                  zenoh_shm=shm))
        self.got = threading.Event()
        self.sub = self.session.declare_subscriber("bench/pong", lambda s: self.got.set())
        self.pub = self.session.declare_publisher("bench/ping")
        self.frame = bytes(FRAME_BYTES)
        for _ in range(200):  # until the echo's subscription has reached this router
            if self.once(timeout=0.1) is not None:
                break

    def once(self, timeout: float = 5.0) -> float | None:
        self.got.clear()
        start = time.perf_counter()
        self.pub.put(self.frame)
        return time.perf_counter() - start if self.got.wait(timeout) else None

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()
        assert self.echo.stdin is not None
        self.echo.stdin.close()
        self.echo.wait(10)
        self.router.terminate()
        self.router.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--frames", type=int, default=40, help="frames per setting per round")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    budget = memlock_budget_bytes()
    if budget is not None and budget < 40 * 2**20:
        sys.exit(f"this process may lock only {budget / 2**20:.0f} MiB: run as root or raise the memlock limit")
    pairs = {shm: Pair(shm, free_port()) for shm in ("on", "off")}
    samples: dict[str, list[float]] = {shm: [] for shm in pairs}
    try:
        for r in range(args.rounds):
            for shm, pair in pairs.items():
                for _ in range(args.frames):
                    t = pair.once()
                    assert t is not None, f"frame lost with shm {shm}"
                    samples[shm].append(t)
            print(f"round {r + 1}/{args.rounds}: " + ", ".join(
                f"shm {shm} p50 {statistics.median(samples[shm][-args.frames:]) * 1e3:.2f} ms" for shm in pairs))
    finally:
        for pair in pairs.values():
            pair.close()
    p50 = {shm: statistics.median(v) * 1e3 for shm, v in samples.items()}
    p90 = {shm: statistics.quantiles(v, n=10)[-1] * 1e3 for shm, v in samples.items()}
    print(f"\n{FRAME_BYTES / 1e6:.1f} MB frame published and echoed back through a router "
          f"({platform.node()}, {os.cpu_count()} cores)")
    for shm in pairs:
        print(f"  zenoh shm {shm:3s}: p50 {p50[shm]:6.2f} ms  p90 {p90[shm]:6.2f} ms")
    print(f"  off / on: x{p50['off'] / p50['on']:.2f} (p50)")
    if args.json:
        args.json.write_text(json.dumps({"p50_ms": p50, "p90_ms": p90, "frame_bytes": FRAME_BYTES}, indent=2))


if __name__ == "__main__":
    main()

"""CPU of one container healthcheck: `python -m agentvln.shared.probe` against `agentvln skills
describe`, the same describe query, in the same run.

    .venv/bin/python benchmarks/healthcheck_probe.py [--runs 20]

A router and the demo skill service run as processes; each probe runs ``--runs`` times,
interleaved, and its CPU (user + system, from the children's rusage) and wall time are averaged.
Compose runs one probe per service every 10 s, so a probe's CPU x 5 services / 10 s is the share of
a core the healthchecks keep busy.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
PROBES = {
    "python -m agentvln.shared.probe": [sys.executable, "-m", "agentvln.shared.probe", "demo/add"],
    "agentvln skills describe": [str(BIN / "agentvln"), "skills", "describe", "demo/add"],
}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def timed(args: list[str], env: dict[str, str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert done.returncode == 0, args
    return after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "AGENTVLN_ZENOH_CONNECT": endpoint}
    router = subprocess.Popen([str(BIN / "agentvln"), "router", "--listen", endpoint], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    service = subprocess.Popen([str(BIN / "agentvln"), "serve", f"{REPO / 'examples' / 'demo_service.py'}:SERVICE"],
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        probe = PROBES["python -m agentvln.shared.probe"]
        deadline = time.monotonic() + 60
        while subprocess.run(probe, env=env, capture_output=True).returncode != 0:  # until the service answers
            assert time.monotonic() < deadline, "the demo service did not come up"
        cpu: dict[str, list[float]] = {name: [] for name in PROBES}
        wall: dict[str, list[float]] = {name: [] for name in PROBES}
        for _ in range(args.runs):
            for name, command in PROBES.items():
                c, w = timed(command, env)
                cpu[name].append(c)
                wall[name].append(w)
    finally:
        service.terminate()
        service.wait(10)
        router.terminate()
        router.wait(10)
    print(f"one healthcheck, mean of {args.runs} runs ({platform.node()}, {os.cpu_count()} cores)")
    for name in PROBES:
        c, w = statistics.mean(cpu[name]), statistics.mean(wall[name])
        print(f"  {name:32s} cpu {c:5.2f} s  wall {w:5.2f} s  5 services / 10 s: {c * 5 / 10:4.2f} core")
    base, light = (statistics.mean(cpu[n]) for n in ("agentvln skills describe", "python -m agentvln.shared.probe"))
    print(f"  describe / probe CPU: x{base / light:.1f}")


if __name__ == "__main__":
    main()

"""Velocity-mode control ticks as the body receives them: each tick a `drive` query (one round trip
inside the control period) against a put on the body's velocity stream, in the same run.

    .venv/bin/python benchmarks/velocity_ticks.py [--rounds 4] [--hz 10] [--json results.json]

A router, the simulator, perception and the planner run as processes (`agentvln serve`), the
planner in velocity mode. Each round resets the simulator to the same pose and navigates to the
farthest candidate waypoint in view, once per transport (the planner restarted with
AGENTVLN_PLANNER_VELOCITY_TRANSPORT); rounds alternate the order so machine noise hits both alike.
The body stamps every command it executes (``BodyCommand`` on ``body/command``); the figures are
the intervals between consecutive commands of one navigate: their mean against the nominal period
1/hz, their spread, and the 95th percentile of the lateness beyond the nominal period.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from agentvln.shared.config import ZenohSettings  # noqa: E402
from agentvln.shared.keys import Keys  # noqa: E402
from agentvln.shared.contracts.body import BodyCommand  # noqa: E402
from agentvln.shared.skills import SkillClient  # noqa: E402
from agentvln.shared.zenoh_session import open_session  # noqa: E402

AGENTVLN = str(Path(sys.executable).parent / "agentvln")
TRANSPORTS = ("query", "stream")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Stack:
    def __init__(self, hz: float) -> None:
        port = free_port()
        self.robot = f"bench-{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.logs = Path(tempfile.mkdtemp(prefix="velocity-ticks-"))
        self.env = {**os.environ, "AGENTVLN_ESTOP_AUTHORITY": "none",  # no gateway here: standalone services
                    "AGENTVLN_ZENOH_CONNECT": self.endpoint, "AGENTVLN_ROBOT": self.robot,
                    "AGENTVLN_PLANNER_BODY_MODE": "velocity", "AGENTVLN_PLANNER_CONTROL_HZ": str(hz)}
        self.procs = [self._start(["router", "--listen", self.endpoint], "router")]
        self.session = open_session(ZenohSettings(zenoh_connect=[self.endpoint], robot=self.robot))
        self.keys = Keys(robot=self.robot)
        self.client = SkillClient(self.session, self.keys)
        self.procs += [self._start(["serve", "sim"], "sim"), self._start(["serve", "perception"], "perception")]
        self.planner: subprocess.Popen | None = None
        self.commands: list[BodyCommand] = []
        self.sub = self.session.declare_subscriber(self.keys.body_command, self._on_command)

    def _start(self, args: list[str], name: str, **env: str) -> subprocess.Popen:
        out = (self.logs / f"{name}.log").open("a")
        return subprocess.Popen([AGENTVLN, *args], env={**self.env, **env}, stdout=out, stderr=subprocess.STDOUT)

    def _on_command(self, sample) -> None:  # noqa: ANN001 - a zenoh.Sample
        command = BodyCommand.model_validate_json(sample.payload.to_bytes())
        if command.kind == "drive":
            self.commands.append(command)

    async def ready(self, skill: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                await self.client.describe(skill)
                return
            except Exception:  # noqa: BLE001 - not up yet
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{skill} did not come up (logs in {self.logs})") from None
                await asyncio.sleep(0.2)

    async def use_planner(self, transport: str) -> None:
        if self.planner is not None:
            self.planner.terminate()
            self.planner.wait(20)
            await asyncio.sleep(0.5)  # its liveliness tokens go with it
        self.planner = self._start(["serve", "planner"], f"planner-{transport}",
                                   AGENTVLN_PLANNER_VELOCITY_TRANSPORT=transport)
        await self.ready("planner/navigate")

    async def navigate_once(self) -> tuple[list[float], dict]:
        await self.client.call("sim/reset", {"scene_id": "apt1-000002", "pose": {"x": 2.0, "y": 2.0, "yaw": 0.0}},
                               timeout=30)
        perceived = await self.client.call("perception/perceive", {"reset_map": True}, timeout=60)
        far = max(perceived["candidates"], key=lambda c: c["distance"])
        self.commands.clear()
        result = await self.client.call("planner/navigate", {"waypoint": far}, timeout=180)
        await asyncio.sleep(0.3)  # the last commands' samples
        stamps = [c.stamp for c in sorted(self.commands, key=lambda c: c.seq)]
        return [b - a for a, b in zip(stamps, stamps[1:], strict=False)], result

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()
        for proc in [self.planner, *reversed(self.procs)]:
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(20)


def summary(intervals: list[float], period: float) -> dict[str, float]:
    late = sorted(max(0.0, i - period) for i in intervals)
    return {"ticks": len(intervals), "mean_ms": statistics.fmean(intervals) * 1e3,
            "stdev_ms": statistics.stdev(intervals) * 1e3, "p95_late_ms": late[int(0.95 * (len(late) - 1))] * 1e3}


async def run(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    stack = Stack(args.hz)
    samples: dict[str, list[float]] = {t: [] for t in TRANSPORTS}
    try:
        await stack.ready("sim/reset")
        await stack.ready("perception/perceive")
        for r in range(args.rounds):
            for transport in (TRANSPORTS if r % 2 == 0 else TRANSPORTS[::-1]):
                await stack.use_planner(transport)
                intervals, result = await stack.navigate_once()
                samples[transport] += intervals
                print(f"round {r + 1}/{args.rounds} {transport:6s}: {result['reason']} after {result['steps']} ticks, "
                      f"interval p50 {statistics.median(intervals) * 1e3:.1f} ms", flush=True)
    finally:
        stack.close()
    return {t: summary(v, 1.0 / args.hz) for t, v in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--hz", type=float, default=10.0, help="the planner's control rate")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    figures = asyncio.run(run(args))
    print(f"\nvelocity ticks at the body, nominal period {1e3 / args.hz:.0f} ms ({platform.node()}, "
          f"{os.cpu_count()} cores)")
    for transport, f in figures.items():
        print(f"  {transport:6s}: {f['ticks']:4.0f} intervals, mean {f['mean_ms']:6.1f} ms, stdev {f['stdev_ms']:5.1f} ms, "
              f"p95 late {f['p95_late_ms']:5.1f} ms")
    q, s = figures["query"], figures["stream"]
    print(f"  mean period over nominal: query +{q['mean_ms'] - 1e3 / args.hz:.1f} ms, "
          f"stream +{s['mean_ms'] - 1e3 / args.hz:.1f} ms; stdev query / stream x{q['stdev_ms'] / s['stdev_ms']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()

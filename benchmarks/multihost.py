"""The robot split across an emulated link: what a link's bandwidth and delay cost, and a cut.

    sudo .venv/bin/python benchmarks/multihost.py [--rate-mbit 100] [--delay-ms 5] [--jitter-ms 0] \
        [--tasks 1] [--cut]

Builds the split of docs/deployment.md on two network namespaces (tests/robot_split.py: body,
perception, planner and a router on "robot"; brain (rules), gateway and a router on "server"; the
link a veth pair with ``tc tbf`` for bandwidth and a user-space relay for delay), then measures,
each from the server's side:
1. a tiny call across the link (the description of ``planner/navigate``) and a camera frame (``sim/observe``, RGB-D),
   against the same calls made on the robot's own host (the baseline, same run);
2. ``--tasks`` tasks through the gateway, start to end;
3. with ``--cut``: the link cut for 5 s in a navigate, and how long the body took to stop.
Needs root (namespaces); it removes every namespace it made, also when it fails. Prints one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.netns import Shape, unavailable  # noqa: E402
from tests.robot_split import Split, json_lines  # noqa: E402
from tests.support import wait_for  # noqa: E402


def calls(split: Split, n: int) -> dict[str, dict]:
    out = {}
    for name, args in (("describe planner/navigate", ["--skill", "planner/navigate", "--describe", "-n", str(n)]),
                       ("sim/observe (RGB-D)", ["--skill", "sim/observe", "-n", str(max(n // 2, 3))])):
        out[name] = {"across": split.probe(split.server, "rtt", *args), "local": split.probe(split.robot, "rtt", *args)}
    return out


def tasks(split: Split, n: int) -> list[dict]:
    out = []
    for _ in range(n):
        result = split.task()
        task = result["task"]
        out.append({"state": task["state"], "reason": task.get("reason"), "steps": task.get("steps"),
                    "decisions": task.get("decisions"), "seconds": round(task["finished"] - task["started"], 2)})
    return out


def cut(split: Split, logs: Path, seconds: float = 5.0) -> dict:
    assert split.link is not None
    body, task = logs / "body.jsonl", logs / "task.jsonl"
    watcher, runner = split.watch_body(body), split.start_task(task)
    try:
        wait_for(lambda: any(s.get("v", 0) > 0.05 for s in json_lines(body)), 180, "a drive", interval=0.05)
        at = time.monotonic()
        split.link.set_up(False)
        time.sleep(seconds)
        split.link.set_up(True)
        wait_for(lambda: any("ended" in line for line in json_lines(task)), 120, "the task to end")
    finally:
        runner.stop()
        watcher.stop()
    after = [s for s in json_lines(body) if "t" in s and s["t"] >= at]
    stop = next((s for s in after if s["v"] == 0 and s["omega"] == 0), None)
    final = json_lines(task)[-1]["task"]
    back = time.monotonic()
    split.wait_across()
    return {"stopped_after_s": None if stop is None else round(stop["t"] - at, 3),
            "task": {"state": final["state"], "reason": final.get("reason")},
            "services_dead": split.dead(), "both_sides_again_after_s": round(time.monotonic() - back, 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate-mbit", type=float, default=100.0)
    parser.add_argument("--delay-ms", type=float, default=5.0)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--tasks", type=int, default=1)
    parser.add_argument("--cut", action="store_true")
    args = parser.parse_args()
    if (why := unavailable()) is not None:
        print(f"cannot run: {why}", file=sys.stderr)
        return 2
    logs = Path(tempfile.mkdtemp(prefix="agentvln-multihost-"))
    split = Split(logs=logs, shape=Shape(rate_mbit=args.rate_mbit, delay_ms=args.delay_ms, jitter_ms=args.jitter_ms),
                  deadman_s=5.0 if args.cut else 0.5)
    report: dict = {"machine": platform.node(), "cpus": __import__("os").cpu_count(),
                    "load": list(__import__("os").getloadavg()), "shape": split.shape.model_dump(), "logs": str(logs)}
    try:
        started = time.monotonic()
        split.build()
        split.start_services()
        report["start_s"] = round(time.monotonic() - started, 1)
        report["calls"] = calls(split, args.calls)
        report["tasks"] = tasks(split, args.tasks)
        if args.cut:
            report["cut"] = cut(split, logs)
    finally:
        report["namespaces_left"] = split.close()
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

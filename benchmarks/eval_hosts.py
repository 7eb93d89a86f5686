"""Evaluation throughput with K body hosts against one: episodes per minute, overall and per host.

    sudo .venv/bin/python benchmarks/eval_hosts.py [--hosts 2] [--scenes 4] [--per-scene 5]

Builds the evaluator's host and ``--hosts`` body hosts as network namespaces (tests/eval_hosts.py:
a router and sim, perception, planner and brain per body), then runs ``agentvln eval --connect`` with
the oracle brain on the same episodes twice: over one body (body-a), then over all of them. Each run
reports its episodes per minute of wall time (the services already started) and, per robot, episodes
per minute of its own busy time (``summary.robots``). Needs root; it removes every namespace it made,
also when it fails. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.eval_hosts import LEASE_MS, Bodies  # noqa: E402
from tests.netns import unavailable  # noqa: E402


def _run(bodies: Bodies, episodes: Path, out: Path, robots: list[str]) -> dict:
    started = time.monotonic()
    done = bodies.evaluator.run(bodies.eval_args(episodes, out, robots), timeout=3600,
                                env={"AGENTVLN_ZENOH_LEASE_MS": LEASE_MS})
    seconds = time.monotonic() - started
    if done.returncode != 0:
        raise RuntimeError(f"eval over {robots} failed: {done.stderr[-3000:]}")
    summary = json.loads((out / "results.json").read_text())["summary"]
    return {"robots": len(robots), "episodes": summary["episodes"], "seconds": round(seconds, 1),
            "episodes_per_minute": round(summary["episodes"] / seconds * 60, 2), "per_robot": summary["robots"],
            "sr": summary.get("sr"), "outcomes": summary["outcomes"],
            "not_stopped": {e["episode_id"]: [e["robot"], e["outcome"][:200], round(e["wall_s"], 1)]
                            for e in json.loads((out / "results.json").read_text())["episodes"] if e["outcome"] != "stop"}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hosts", type=int, default=2)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--per-scene", type=int, default=5)
    args = parser.parse_args()
    if (why := unavailable()) is not None:
        print(json.dumps({"skipped": why}))
        return 1
    from agentvln.services.sim.episodes import generate_split, save_episodes

    with tempfile.TemporaryDirectory(prefix="eval-hosts-") as tmp:
        folder = Path(tmp)
        episodes = folder / "episodes.json.gz"
        save_episodes(episodes, [e for _, es in generate_split("val_unseen", args.scenes, args.per_scene) for e in es])
        bodies = Bodies(logs=folder, count=args.hosts)
        try:
            started = time.monotonic()
            bodies.build()
            ready = time.monotonic() - started
            one = _run(bodies, episodes, folder / "one", bodies.robots[:1])
            many = _run(bodies, episodes, folder / "many", bodies.robots)
        finally:
            assert bodies.close() == []
    print(json.dumps({"machine": {"cpus": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 1),
                                  "python": platform.python_version()},
                      "hosts_ready_s": round(ready, 1), "one_host": one, f"{args.hosts}_hosts": many,
                      "speedup": round(many["episodes_per_minute"] / one["episodes_per_minute"], 2)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

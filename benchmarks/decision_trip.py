"""Decision latency and episodes per minute end to end, this code against an earlier commit's in the
same run (how the one-trip decision path and the removal of local payloads were measured).

    .venv/bin/python benchmarks/decision_trip.py [--brains rules,random] [--scenes 2 --per-scene 4] [--rounds 2] \
        [--baseline-pythonpath DIR]

Each run is a real `agentvln eval` (a router and one robot's sim, perception, planner and brain as
processes) on the same val_unseen episodes; rounds alternate the order of the configurations so
machine noise hits them alike. Figures come from the brain's decision events that eval keeps in
results.json:

- decision latency: a decision's time before its motion skill, observe + perceive + policy + the
  brain's own work (the motion itself is the planner's and the body's, whatever the transport);
- observe_s / perceive_s: the two calls that carry the frame (colour to the brain, depth to perception);
- episodes per minute: episodes over the sum of their wall times (start-up excluded).

Outcomes must match across transports (same SR, steps): a difference means the runs are not comparable.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

AGENTVLN = str(Path(sys.executable).parent / "agentvln")


def configurations(baseline: str | None) -> dict[str, dict[str, str]]:
    """Label -> environment of each run: this code, and the baseline's code when given."""
    return {"this code": {}} | ({"baseline": {"PYTHONPATH": baseline}} if baseline else {})


def run_eval(brain: str, env: dict[str, str], out: Path, args: argparse.Namespace) -> dict[str, Any]:
    command = [AGENTVLN, "eval", "--brain", brain, "--split", "val_unseen", "--scenes", str(args.scenes),
               "--per-scene", str(args.per_scene), "--plots", "0", "--out", str(out)]
    done = subprocess.run(command, env={**os.environ, **env}, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return dict(json.loads((out / "results.json").read_text()))


def figures(results: dict[str, Any]) -> dict[str, float]:
    episodes = results["episodes"]
    latency = [d["latency"] for e in episodes for d in e["decision_log"] if d.get("latency")]
    before_motion = [x["observe_s"] + x["perceive_s"] + x["policy_s"] + x["brain_s"] for x in latency]
    wall = sum(e["wall_s"] for e in episodes)
    return {"episodes": len(episodes), "decisions": len(latency),
            "success": sum(int(e["metrics"]["sr"]) for e in episodes if e["metrics"]),
            "steps": sum(e["steps"] for e in episodes),
            "decision_ms": 1e3 * statistics.median(before_motion),
            "observe_ms": 1e3 * statistics.median(x["observe_s"] for x in latency),
            "perceive_ms": 1e3 * statistics.median(x["perceive_s"] for x in latency),
            "episodes_per_min": 60.0 * len(episodes) / wall if wall else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--brains", default="rules,random")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--per-scene", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="also write every run's figures here")
    parser.add_argument("--baseline-pythonpath", default=None,
                        help="an earlier commit's code as an import root (a folder holding agentvln/__init__.py "
                             "and links agentvln/shared, agentvln/services, ... to that checkout's folders): "
                             "run it too")
    args = parser.parse_args()
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}, {time.strftime('%Y-%m-%d %H:%M')}", file=sys.stderr)
    configs = configurations(args.baseline_pythonpath)
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="decision-trip-") as tmp:
        for brain in args.brains.split(","):
            for round_ in range(args.rounds):
                for label in list(configs) if round_ % 2 == 0 else list(configs)[::-1]:
                    out = Path(tmp) / f"{brain}-{round_}-{label.replace(' ', '-').replace(',', '')}"
                    row = {"brain": brain, "round": round_, "config": label,
                           **figures(run_eval(brain, configs[label], out, args))}
                    runs.append(row)
                    print(f"{brain:7s} round {round_} {label:28s} " + "  ".join(
                        f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
                        if k not in ("brain", "round", "config")), file=sys.stderr, flush=True)
    ratio = "baseline" in configs
    print("\n| brain | figure | " + " | ".join(configs) + (" | this code / baseline |" if ratio else " |"))
    print("|---|---|" + "---|" * (len(configs) + ratio))
    for brain in args.brains.split(","):
        for key in ("decision_ms", "observe_ms", "perceive_ms", "episodes_per_min"):
            means = {label: statistics.mean(r[key] for r in runs if r["brain"] == brain and r["config"] == label)
                     for label in configs}
            print(f"| {brain} | {key} | " + " | ".join(f"{v:.2f}" for v in means.values()) +
                  (f" | x{means['this code'] / means['baseline']:.3f} |" if ratio else " |"))
        outcomes = {(r["success"], r["steps"]) for r in runs if r["brain"] == brain}
        print(f"| {brain} | outcomes (successes, steps) | {sorted(outcomes)} |" + " |" * (len(configs) - 1 + ratio) +
              f" {'same in every run' if len(outcomes) == 1 else 'DIFFER'} |")
    if args.json is not None:
        args.json.write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main()

"""The evaluation benchmark of docs/benchmarks.md: brains, ablations and the map-fidelity ratio.

    .venv/bin/python benchmarks/eval_suite.py [--scenes 20] [--per-scene 5] [--out runs/bench]

Runs `agentvln eval` on the same val_unseen episodes for: oracle (depth-built map), oracle with the
simulator's privileged map, rules, rules without self-correction, rules without perception queries,
the random floor, and both oracles again with the simulator's sliding body; then prints `agentvln eval compare`
of all of them, the fidelity ratio
SR_depth / SR_privileged (target >= 0.97), and episodes per minute. Each run resumes if interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent / "agentvln"
SLIDING = {"AGENTVLN_SIM_SLIDING": "true"}  # habitat-sim's allow_sliding (the R2R-CE setting)
RUNS = [
    ("oracle", ["--brain", "oracle"], {}),
    ("oracle-privileged-map", ["--brain", "oracle", "--map-source", "truth"], {}),
    ("rules", ["--brain", "rules"], {}),
    ("rules-no-self-correction", ["--brain", "rules", "--ablate", "self_correction"], {}),
    ("rules-no-queries", ["--brain", "rules", "--ablate", "queries"], {}),
    ("random", ["--brain", "random", "--seed", "0"], {}),
    ("oracle-sliding", ["--brain", "oracle"], SLIDING),
    ("oracle-privileged-sliding", ["--brain", "oracle", "--map-source", "truth"], SLIDING),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--per-scene", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("runs/bench"))
    parser.add_argument("--only", nargs="*", help="run names to run (default: all)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from agentvln.services.sim.episodes import generate_split, save_episodes

    episodes = (args.out / f"val_unseen-{args.scenes}x{args.per_scene}.json.gz").resolve()
    if not episodes.exists():
        save_episodes(episodes, [e for _, es in generate_split("val_unseen", args.scenes, args.per_scene) for e in es])
    minutes = {}
    for name, flags, env in RUNS:
        if args.only and name not in args.only:
            continue
        started = time.monotonic()
        subprocess.run([str(BIN), "eval", "--episodes", str(episodes), "--out", str(args.out / name), "--label", name,
                        *flags], check=True, env={**os.environ, **env})
        minutes[name] = (time.monotonic() - started) / 60
    folders = [str(args.out / name) for name, _, _ in RUNS if (args.out / name / "results.json").exists()]
    table = subprocess.run([str(BIN), "eval", "compare", *folders, "--plot", str(args.out / "metrics.png")],
                           check=True, capture_output=True, text=True).stdout
    print(table)
    summary = {Path(f).name: json.loads((Path(f) / "results.json").read_text())["summary"] for f in folders}
    for depth, privileged in (("oracle", "oracle-privileged-map"), ("oracle-sliding", "oracle-privileged-sliding")):
        if depth in summary and privileged in summary:
            ratio = summary[depth]["sr"] / max(1e-9, summary[privileged]["sr"])
            print(f"skill-layer fidelity {depth}: SR_depth / SR_privileged = {ratio:.3f} (target >= 0.97)")
    for name, s in summary.items():
        print(f"{name}: {s['episodes']} episodes, {s['mean_wall_s']:.1f} s each = {60 / s['mean_wall_s']:.1f} "
              f"episodes/min per worker (reset to truth, excluding the services' start)")


if __name__ == "__main__":
    main()

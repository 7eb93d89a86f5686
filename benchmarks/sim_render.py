"""Simulator throughput: render rate at 640x480 and episode generation rate.

    .venv/bin/python benchmarks/sim_render.py [--frames 150] [--backend egl]

Renders from navigable poses spread over several rooms of a generated apartment (a fresh pose
each frame, so no caching helps), and generates val_unseen episodes. Targets (issue #3):
RGB + depth + ids >= 40 frames/s, RGB + depth >= 75 frames/s.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.sim.episodes import generate_split  # noqa: E402
from agentvln.services.sim.world import SimWorld  # noqa: E402


def poses(world: SimWorld, n: int) -> list[tuple[float, float, float]]:
    rng = np.random.default_rng(0)
    cells = np.argwhere(world.grid.navigable)
    picks = cells[rng.choice(len(cells), size=n)]
    return [(*world.grid.center_of(int(r), int(c)), float(rng.uniform(-np.pi, np.pi))) for r, c in picks]


def fps(world: SimWorld, points: list[tuple[float, float, float]], instances: bool) -> float:
    renderer = world.renderer
    for x, y, yaw in points[:10]:
        renderer.render(x, y, yaw, instances=instances)
    start = time.perf_counter()
    for x, y, yaw in points:
        renderer.render(x, y, yaw, instances=instances)
    return len(points) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--scenes", type=int, default=10, help="scenes for the episode-generation rate")
    args = parser.parse_args()

    world = SimWorld(backend=args.backend)
    world.load("apt1-000005")
    points = poses(world, args.frames)
    all_three, rgbd = [], []
    for _ in range(args.rounds):  # interleaved, so noise hits both alike
        all_three.append(fps(world, points, instances=True))
        rgbd.append(fps(world, points, instances=False))
    world.close()

    start = time.perf_counter()
    episodes = sum(len(e) for _, e in generate_split("val_unseen", args.scenes, 10))
    gen_s = time.perf_counter() - start

    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"simulator throughput ({machine}; MuJoCo {world.backend}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'unset')})")
    rounds = ", ".join(f"{v:.1f}" for v in all_three)
    print(f"RGB + depth + ids  {np.median(all_three):6.1f} frames/s (rounds: {rounds}; target >= 40)")
    print(f"RGB + depth        {np.median(rgbd):6.1f} frames/s (rounds: {', '.join(f'{v:.1f}' for v in rgbd)}; target >= 75)")
    print(f"episode generation {episodes / gen_s:6.1f} episodes/s ({episodes} episodes, {args.scenes} scenes, "
          f"{gen_s / args.scenes:.2f} s per scene incl. generation and nav grid)")


if __name__ == "__main__":
    main()

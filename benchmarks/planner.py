"""Global planning on a 400 x 400 costmap: pyastar2d (the planner's choice) against two references.

    .venv/bin/python benchmarks/planner.py

The costmap is a generated apartment's true navigability at 5 cm, tiled 2 x 2 and cropped to
400 x 400 cells (20 m x 20 m), with openings between the tiles; start and goal are the farthest pair of the largest free region. References
in the same run: SciPy's Dijkstra on the 8-connected grid graph (exact, C), and a plain heapq A*
in Python. Also: the per-step replanning overhead the navigate loop pays (costmap fetch excluded).
Target (issue #5): a global plan <= 10 ms.
"""

from __future__ import annotations

import heapq
import math
import platform
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.planner.search import Grid, astar, smooth, weights  # noqa: E402
from agentvln.services.sim.generator import generate  # noqa: E402
from agentvln.services.sim.navigation import NavGrid  # noqa: E402
from benchmarks.timing import median_ms  # noqa: E402


def costmap() -> np.ndarray:
    nav = NavGrid(generate(6)).navigable
    tile = np.zeros((200, 200), bool)
    h, w = min(200, nav.shape[0]), min(200, nav.shape[1])
    tile[:h, :w] = nav[:h, :w]
    big = np.block([[tile, tile], [tile, tile]])
    big[:, 190:210] = big[:, 190:210] | (big[:, 185:186] & big[:, 215:216])  # openings between tiles
    big[190:210, :] = big[190:210, :] | (big[185:186, :] & big[215:216, :])
    return np.where(big, 0, 254).astype(np.uint8)


def python_astar(w: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    h, wd = w.shape
    best = {start: 0.0}
    queue = [(0.0, 0.0, start)]
    steps = [(dr, dc, math.hypot(dr, dc)) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    while queue:
        _, g, cell = heapq.heappop(queue)
        if cell == goal:
            return g
        if g > best.get(cell, math.inf):
            continue
        for dr, dc, step in steps:
            r, c = cell[0] + dr, cell[1] + dc
            if 0 <= r < h and 0 <= c < wd and math.isfinite(w[r, c]):
                ng = g + step * w[r, c]
                if ng < best.get((r, c), math.inf):
                    best[(r, c)] = ng
                    heapq.heappush(queue, (ng + math.dist((r, c), goal), ng, (r, c)))
    return math.inf


def scipy_graph(w: np.ndarray) -> tuple[csr_matrix, np.ndarray]:
    ok = np.isfinite(w)
    index = np.full(w.shape, -1)
    index[ok] = np.arange(ok.sum())
    r, c = np.nonzero(ok)
    src, dst, cost = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        rr, cc = r + dr, c + dc
        inside = (rr < w.shape[0]) & (cc >= 0) & (cc < w.shape[1])
        good = inside.copy()
        good[inside] = ok[rr[inside], cc[inside]]
        src.append(index[r[good], c[good]])
        dst.append(index[rr[good], cc[good]])
        cost.append(np.full(good.sum(), math.hypot(dr, dc)))
    n = int(ok.sum())
    g = csr_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n))
    return g, index


def main() -> None:
    cost = costmap()
    grid = Grid(cost=cost, resolution=0.05, origin=(0.0, 0.0))
    w = weights(grid, allow_unknown=False)
    labels, count = ndimage.label(np.isfinite(w), structure=np.ones((3, 3)))
    largest = np.argmax(np.bincount(labels.ravel())[1:]) + 1
    free = np.argwhere(labels == largest)
    start = tuple(int(v) for v in free[0])
    goal = tuple(int(v) for v in free[np.argmax(np.hypot(*(free - free[0]).T))])
    path = astar(w, start, goal)
    assert path is not None
    t_astar = median_ms(lambda: astar(w, start, goal), 20)
    t_plan = median_ms(lambda: smooth(astar(w, start, goal), w), 20)
    t_weights = median_ms(lambda: weights(grid, allow_unknown=False), 20)
    graph, index = scipy_graph(w)
    t_dijkstra = median_ms(lambda: dijkstra(graph, directed=False, indices=int(index[start])), 5)
    t_python = median_ms(lambda: python_astar(w, start, goal), 1)
    print(f"global plan on a {cost.shape[0]}x{cost.shape[1]} costmap ({platform.machine()}, Python "
          f"{platform.python_version()}); path of {len(path)} cells, {len(smooth(path, w))} after smoothing")
    print(f"pyastar2d A*                      {t_astar:8.2f} ms")
    print(f"pyastar2d A* + smoothing          {t_plan:8.2f} ms (target <= 10)")
    print(f"costmap -> weights (per replan)   {t_weights:8.2f} ms")
    print(f"scipy Dijkstra (8-connected, C)   {t_dijkstra:8.2f} ms  x{t_dijkstra / t_astar:.1f} pyastar2d")
    print(f"heapq A* in Python                {t_python:8.1f} ms  x{t_python / t_astar:.0f} pyastar2d")


if __name__ == "__main__":
    main()

"""Global planning on the perception costmap: A* (pyastar2d, C++) and line-of-sight smoothing.

Costs follow Nav2's convention (uint8: 0 free ... 252 decaying inflation, 253 inscribed, 254 lethal,
255 unknown). Inscribed and lethal cells are impassable; unknown cells are passable at a premium
when the goal is a frontier (the way into the unknown), impassable otherwise. Keep-out polygons are
impassable always.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pyastar2d

INSCRIBED, LETHAL, UNKNOWN = 253, 254, 255


@dataclass(frozen=True)
class Grid:
    """A costmap with its placement in the world (row = y, col = x)."""

    cost: np.ndarray
    resolution: float
    origin: tuple[float, float]

    def cell(self, x: float, y: float) -> tuple[int, int]:
        return int(math.floor((y - self.origin[1]) / self.resolution)), int(math.floor((x - self.origin[0]) / self.resolution))

    def center(self, row: int, col: int) -> tuple[float, float]:
        return self.origin[0] + (col + 0.5) * self.resolution, self.origin[1] + (row + 0.5) * self.resolution

    def inside(self, row: int, col: int) -> bool:
        return 0 <= row < self.cost.shape[0] and 0 <= col < self.cost.shape[1]


def weights(grid: Grid, allow_unknown: bool, keepout: list[list[tuple[float, float]]] = (),
            unknown_cost: float = 4.0, inflation_cost: float = 6.0) -> np.ndarray:
    """A* weights (>= 1, inf impassable) from the costmap."""
    cost = grid.cost.astype(np.float32)
    w = 1.0 + inflation_cost * np.clip(cost, 0, 252) / 252.0
    w[grid.cost >= INSCRIBED] = np.inf
    if allow_unknown:
        w[grid.cost == UNKNOWN] = unknown_cost
    if keepout:
        mask = keepout_mask(grid, keepout)
        w[mask] = np.inf
    return w.astype(np.float32)


def keepout_mask(grid: Grid, polygons: list[list[tuple[float, float]]]) -> np.ndarray:
    mask = np.zeros(grid.cost.shape, np.uint8)
    for poly in polygons:
        pts = np.array([[(x - grid.origin[0]) / grid.resolution, (y - grid.origin[1]) / grid.resolution]
                        for x, y in poly], np.float64)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32).reshape(-1, 1, 2)], 1)
    return mask.astype(bool)


def in_keepout(point: tuple[float, float], polygons: list[list[tuple[float, float]]]) -> bool:
    for poly in polygons:
        contour = np.array(poly, np.float32).reshape(-1, 1, 2)
        if cv2.pointPolygonTest(contour, (float(point[0]), float(point[1])), False) >= 0:
            return True
    return False


def astar(w: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Cells from start to goal, or None. The start cell is always enterable (the robot is there)."""
    w = w.copy()
    w[start] = 1.0
    if not np.isfinite(w[goal]):
        return None
    path = pyastar2d.astar_path(w, start, goal, allow_diagonal=True)
    if path is None:
        return None
    return [(int(r), int(c)) for r, c in path]


def smooth(cells: list[tuple[int, int]], w: np.ndarray, max_weight: float = 1.5) -> list[tuple[int, int]]:
    """Drop intermediate cells while the straight line between kept ones stays on cheap cells.

    From each kept cell, the reach is found by doubling then bisecting, so a path of n cells costs
    O(log n) line checks per kept vertex (each chosen segment is checked, so the result is valid).
    """
    if len(cells) <= 2:
        return cells
    out = [cells[0]]
    i, last = 0, len(cells) - 1
    while i < last:
        good, step = i + 1, 1
        while good + step <= last and _line_cheap(w, cells[i], cells[good + step], max_weight):
            good += step
            step *= 2
        bad = min(good + step, last + 1)
        while bad - good > 1:  # bisect between a visible and an invisible cell
            mid = (good + bad) // 2
            if _line_cheap(w, cells[i], cells[mid], max_weight):
                good = mid
            else:
                bad = mid
        out.append(cells[good])
        i = good
    return out


def _line_cheap(w: np.ndarray, a: tuple[int, int], b: tuple[int, int], max_weight: float) -> bool:
    n = int(max(abs(b[0] - a[0]), abs(b[1] - a[1]))) * 2 + 1
    rows = np.round(np.linspace(a[0], b[0], n)).astype(int)
    cols = np.round(np.linspace(a[1], b[1], n)).astype(int)
    return bool((w[rows, cols] <= max_weight).all())


def reachable_from(w: np.ndarray, cell: tuple[int, int]) -> np.ndarray | None:
    """The passable cells connected to ``cell`` (8-connected), or None when it is not passable itself."""
    from scipy import ndimage

    if not (0 <= cell[0] < w.shape[0] and 0 <= cell[1] < w.shape[1]):
        return None
    passable = np.isfinite(w)
    labels, _ = ndimage.label(passable, structure=np.ones((3, 3), bool))
    start = labels[cell]
    if start == 0:
        snapped = nearest_passable(w, cell, 5)  # the robot's own cell may sit in the inflation
        if snapped is None:
            return None
        start = labels[snapped]
    return labels == start


def nearest_passable(w: np.ndarray, cell: tuple[int, int], max_cells: int) -> tuple[int, int] | None:
    """The passable cell nearest ``cell`` within ``max_cells``, or None."""
    if np.isfinite(w[cell]):
        return cell
    r0, c0 = max(cell[0] - max_cells, 0), max(cell[1] - max_cells, 0)
    window = np.isfinite(w[r0:cell[0] + max_cells + 1, c0:cell[1] + max_cells + 1])
    found = np.argwhere(window)
    if len(found) == 0:
        return None
    d = np.hypot(found[:, 0] + r0 - cell[0], found[:, 1] + c0 - cell[1])
    k = int(np.argmin(d))
    if d[k] > max_cells:
        return None
    return int(found[k, 0] + r0), int(found[k, 1] + c0)

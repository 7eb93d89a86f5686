"""Global planning on the perception costmap: A* (pyastar2d, C++) and line-of-sight smoothing.

Costs follow Nav2's convention (uint8: 0 free ... 252 decaying inflation, 253 inscribed, 254 lethal,
255 unknown). Inscribed and lethal cells are impassable; unknown cells are passable at a premium
when the goal is a frontier (the way into the unknown), impassable otherwise. Keep-out polygons are
impassable within the robot's radius (``KeepOut``: the disc never overlaps a zone), at a premium
through a margin beyond it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pyastar2d

from agentvln.shared.contracts.vocabulary import Cost

INSCRIBED, LETHAL, UNKNOWN = int(Cost.INSCRIBED), int(Cost.LETHAL), int(Cost.UNKNOWN)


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


Polygons = Sequence[Sequence[tuple[float, float]]]


def weights(grid: Grid, allow_unknown: bool, keepout: KeepOut | Polygons = (),
            unknown_cost: float = 4.0, inflation_cost: float = 6.0) -> np.ndarray:
    """A* weights (>= 1, inf impassable) from the costmap.

    ``keepout`` is a ``KeepOut`` (impassable within the robot radius of a zone, an inflation-like
    premium through its margin) or bare polygons (impassable inside, not grown).
    """
    cost = grid.cost.astype(np.float32)
    w = 1.0 + inflation_cost * np.clip(cost, 0, 252) / 252.0
    w[grid.cost >= INSCRIBED] = np.inf
    if allow_unknown:
        w[grid.cost == UNKNOWN] = unknown_cost
    zones = keepout if isinstance(keepout, KeepOut) else KeepOut(keepout)
    if zones:
        w = np.maximum(w, zones.weights(grid, inflation_cost))
    return w.astype(np.float32)


def _raster(grid: Grid, polygons: Polygons, pad: int) -> np.ndarray:
    """Cells (of the grid padded by ``pad`` on every side) whose centre is inside a polygon or on its outline."""
    res = grid.resolution
    mask = np.zeros((grid.cost.shape[0] + 2 * pad, grid.cost.shape[1] + 2 * pad), np.uint8)
    shift = 4  # sub-cell vertex precision
    for poly in polygons:
        pts = np.array([[((x - grid.origin[0]) / res - 0.5 + pad) * (1 << shift),
                         ((y - grid.origin[1]) / res - 0.5 + pad) * (1 << shift)] for x, y in poly], np.float64)
        pts = np.round(pts).astype(np.int32).reshape(-1, 1, 2)  # pixel (col, row) centres are cell centres
        cv2.fillPoly(mask, [pts], 1, cv2.LINE_8, shift)
        cv2.polylines(mask, [pts], True, 1, 1, cv2.LINE_8, shift)  # thin zones still mark their outline
    return mask.astype(bool)


def keepout_field(grid: Grid, polygons: Polygons, reach: float) -> np.ndarray:
    """Per cell, a lower bound on the metres from its centre to the nearest zone (0 inside one),
    exact to about a cell; ``reach`` metres beyond the grid's edge are searched for zones."""
    res = grid.resolution
    pad = int(math.ceil(reach / res)) + 2
    inside = _raster(grid, polygons, pad)
    if not inside.any():
        return np.full(grid.cost.shape, np.inf, np.float32)
    from scipy import ndimage

    # the raster marks a cell within half a diagonal of every zone point: subtract it for a lower bound
    field = np.maximum(ndimage.distance_transform_edt(~inside) * res - res / math.sqrt(2), 0.0)
    field[inside] = 0.0
    return field[pad:pad + grid.cost.shape[0], pad:pad + grid.cost.shape[1]].astype(np.float32)


def keepout_mask(grid: Grid, polygons: Polygons, grow: float = 0.0) -> np.ndarray:
    """Cells whose centre is inside a polygon or on its outline; with ``grow`` > 0 also every cell whose
    centre may lie within ``grow`` metres of one: every cell centre outside the mask is at least
    ``grow`` from every zone (zones partly or wholly off the grid count too)."""
    if grow <= 0:
        return _raster(grid, polygons, 0)
    return keepout_field(grid, polygons, grow) <= grow


def in_keepout(point: tuple[float, float], polygons: Polygons) -> bool:
    """Whether the point lies inside (or on the edge of) a polygon."""
    return KeepOut(polygons).distance(point) <= 0.0


class KeepOut:
    """Keep-out zones (polygons in world metres) and the disc of ``radius`` that must never overlap one.

    Like an obstacle in Nav2's costmap: impassable for plans where the disc would overlap a zone
    (within ``radius``: the grown zone, ``mask``), at a decaying premium through ``margin`` beyond
    it (so plans keep clear when there is room); motion is checked against the exact polygons
    (``distance``, ``segment_distance``, ``enters``).
    """

    def __init__(self, polygons: Polygons, radius: float = 0.0, margin: float = 0.0) -> None:
        self.polygons = [np.asarray(p, np.float64).reshape(-1, 2) for p in polygons]
        self.radius, self.margin = float(radius), float(margin)
        self._fields: dict[tuple[Any, ...], np.ndarray] = {}

    def __bool__(self) -> bool:
        return bool(self.polygons)

    def field(self, grid: Grid) -> np.ndarray:
        """``keepout_field`` on this grid, cached per grid placement (the zones are static)."""
        key = (grid.cost.shape, grid.resolution, tuple(grid.origin))
        field = self._fields.get(key)
        if field is None:
            if len(self._fields) >= 8:
                self._fields.clear()
            polygons = [[(float(x), float(y)) for x, y in p] for p in self.polygons]
            field = self._fields[key] = keepout_field(grid, polygons, self.radius + self.margin)
        return field

    def mask(self, grid: Grid) -> np.ndarray:
        """The zones grown by the robot radius: cells where the disc's centre may not be."""
        return self.field(grid) <= self.radius

    def weights(self, grid: Grid, inflation_cost: float = 6.0) -> np.ndarray:
        """A* weights of the zones alone: inf on ``mask``, 1 + inflation_cost down to 1 through the margin."""
        field = self.field(grid)
        if self.margin > 0:
            ramp = np.clip(1.0 - (field - self.radius) / self.margin, 0.0, 1.0)
        else:
            ramp = np.zeros(field.shape, np.float32)
        w = (1.0 + inflation_cost * ramp).astype(np.float32)
        w[field <= self.radius] = np.inf
        return w

    def distance(self, point: tuple[float, float]) -> float:
        """Signed metres from the point to the nearest zone: negative inside one; inf with no zones."""
        best = math.inf
        p = np.asarray(point, np.float64)
        for poly in self.polygons:
            edge = float(_point_segments(p, poly, np.roll(poly, -1, axis=0)).min())
            contour = poly.astype(np.float32).reshape(-1, 1, 2)
            inside = cv2.pointPolygonTest(contour, (float(point[0]), float(point[1])), False) > 0
            best = min(best, -edge if inside else edge)
        return best

    def segment_distance(self, a: tuple[float, float], b: tuple[float, float]) -> float:
        """Least signed distance from the segment a-b to a zone (<= 0 where it touches or crosses one)."""
        best = min(self.distance(a), self.distance(b))
        if best <= 0:
            return best
        p, q = np.asarray(a, np.float64), np.asarray(b, np.float64)
        for poly in self.polygons:
            v, w = poly, np.roll(poly, -1, axis=0)
            if _segments_cross(p, q, v, w).any():
                return 0.0
            best = min(best, float(_point_segments(v, p[None], q[None]).min()))
        return best

    def enters(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Whether moving the disc's centre from a to b would make it overlap a zone (or overlap one
        more deeply: a disc already overlapping may still move away)."""
        if not self:
            return False
        along = self.segment_distance(a, b)
        return along < self.radius and along < self.distance(a) - 1e-6


def _point_segments(p: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Distances from point(s) ``p`` to the segments v[i]-w[i] (broadcasting)."""
    d = w - v
    length2 = np.maximum((d * d).sum(axis=-1), 1e-18)
    t = np.clip(((p - v) * d).sum(axis=-1) / length2, 0.0, 1.0)
    return np.hypot(*(v + t[..., None] * d - p).T)


def _segments_cross(p: np.ndarray, q: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Whether the segment p-q properly crosses each segment v[i]-w[i]."""
    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])

    d1, d2 = orient(v, w, p), orient(v, w, q)
    d3, d4 = orient(p, q, v), orient(p, q, w)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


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

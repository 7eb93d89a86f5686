"""Collision, the navigability grid and geodesic distances, computed from the scene description.

The agent is a disc. Collision is exact (disc against axis-aligned rectangles and circles, the
footprints of every part that reaches into the robot's height band); the grid (5 cm by default)
marks a cell navigable when the disc fits there and the cell belongs to the apartment's largest
connected free region. Geodesics are 8-connected Dijkstra on that grid without corner cutting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from agentvln.services.sim.scene import Scene
from agentvln.shared.geometry import path_length

__all__ = ["Footprints", "NavGrid", "path_length"]


@dataclass(frozen=True)
class Footprints:
    """2D obstacles: rectangles (x0, y0, x1, y1) and circles (x, y, r)."""

    rects: np.ndarray
    circles: np.ndarray

    @classmethod
    def of(cls, scene: Scene) -> Footprints:
        rects, circles = [], []
        for obj in scene.objects:
            for part in obj.parts:
                if not part.blocks_floor:
                    continue
                x, y, _ = part.center
                if part.kind == "box":
                    hx, hy = part.size[0], part.size[1]
                    rects.append((x - hx, y - hy, x + hx, y + hy))
                else:
                    circles.append((x, y, part.radius_xy))
        return cls(np.array(rects, float).reshape(-1, 4), np.array(circles, float).reshape(-1, 3))

    def clearance(self, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Distance from each (x, y) point to the nearest obstacle (0 inside one)."""
        pts = np.atleast_2d(np.asarray(points, float))
        out = np.empty(len(pts))
        for start in range(0, len(pts), chunk):
            p = pts[start:start + chunk]
            px, py = p[:, 0:1], p[:, 1:2]
            best = np.full(len(p), np.inf)
            if len(self.rects):
                r = self.rects
                dx = np.maximum(np.maximum(r[:, 0] - px, px - r[:, 2]), 0.0)
                dy = np.maximum(np.maximum(r[:, 1] - py, py - r[:, 3]), 0.0)
                best = np.minimum(best, np.hypot(dx, dy).min(axis=1))
            if len(self.circles):
                c = self.circles
                d = np.maximum(np.hypot(px - c[:, 0], py - c[:, 1]) - c[:, 2], 0.0)
                best = np.minimum(best, d.min(axis=1))
            out[start:start + chunk] = best
        return out

    def segment_clearance(self, a: tuple[float, float], b: tuple[float, float]) -> float:
        """Exact distance from the segment a-b to the nearest obstacle (0 if it touches one)."""
        pa, pb = np.asarray(a, float), np.asarray(b, float)
        best = float(self.clearance(np.stack([pa, pb])).min())
        if len(self.rects):
            r = self.rects
            if _segment_hits_rects(pa, pb, r).any():
                return 0.0
            corners = np.concatenate([r[:, [0, 1]], r[:, [0, 3]], r[:, [2, 1]], r[:, [2, 3]]])
            best = min(best, float(_point_segment_distance(corners, pa, pb).min()))
        if len(self.circles):
            c = self.circles
            d = _point_segment_distance(c[:, :2], pa, pb) - c[:, 2]
            best = min(best, float(np.maximum(d, 0.0).min()))
        return best


def _point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    length2 = float(d @ d)
    t = np.zeros(len(points)) if length2 == 0 else np.clip((points - a) @ d / length2, 0.0, 1.0)
    return np.hypot(*(points - (a + t[:, None] * d)).T)


def _segment_hits_rects(a: np.ndarray, b: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Liang-Barsky: which rectangles the segment a-b passes through."""
    t0, t1 = np.zeros(len(rects)), np.ones(len(rects))
    hit = np.ones(len(rects), bool)
    for axis, (lo, hi) in enumerate(((0, 2), (1, 3))):
        d = b[axis] - a[axis]
        if abs(d) < 1e-12:
            hit &= (a[axis] >= rects[:, lo]) & (a[axis] <= rects[:, hi])
            continue
        e, x = (rects[:, lo] - a[axis]) / d, (rects[:, hi] - a[axis]) / d
        t0, t1 = np.maximum(t0, np.minimum(e, x)), np.minimum(t1, np.maximum(e, x))
    return hit & (t0 <= t1)


@dataclass
class NavGrid:
    """Where a disc of ``radius`` can stand, and geodesic distances over it."""

    scene: Scene
    radius: float = 0.18
    resolution: float = 0.05
    footprints: Footprints = field(init=False)
    navigable: np.ndarray = field(init=False)  # (rows, cols) bool; row = y, col = x

    def __post_init__(self) -> None:
        self.footprints = Footprints.of(self.scene)
        rows = int(math.ceil(self.scene.depth / self.resolution))
        cols = int(math.ceil(self.scene.width / self.resolution))
        ys = (np.arange(rows) + 0.5) * self.resolution
        xs = (np.arange(cols) + 0.5) * self.resolution
        grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        free = (self.footprints.clearance(grid) > self.radius).reshape(rows, cols)
        labels, count = ndimage.label(free)
        if count == 0:
            raise ValueError(f"scene {self.scene.scene_id} has no free space for a {self.radius} m agent")
        sizes = ndimage.sum(free, labels, index=np.arange(1, count + 1))
        self.navigable = labels == (int(np.argmax(sizes)) + 1)

    @property
    def shape(self) -> tuple[int, int]:
        return self.navigable.shape  # type: ignore[return-value]

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        rows, cols = self.shape
        return (min(max(int(y / self.resolution), 0), rows - 1), min(max(int(x / self.resolution), 0), cols - 1))

    def center_of(self, row: int, col: int) -> tuple[float, float]:
        return ((col + 0.5) * self.resolution, (row + 0.5) * self.resolution)

    def fits(self, x: float, y: float) -> bool:
        """Exact: the disc at (x, y) touches nothing and stands inside the apartment."""
        inside = 0.0 <= x <= self.scene.width and 0.0 <= y <= self.scene.depth
        return inside and float(self.footprints.clearance(np.array([[x, y]]))[0]) >= self.radius - 1e-9

    def is_navigable(self, x: float, y: float) -> bool:
        return bool(self.navigable[self.cell_of(x, y)]) and self.fits(x, y)

    def nearest_navigable(self, x: float, y: float, max_distance: float = 1.0) -> tuple[int, int] | None:
        """The navigable cell nearest to (x, y) within ``max_distance``, or None."""
        row, col = self.cell_of(x, y)
        if self.navigable[row, col]:
            return row, col
        reach = int(math.ceil(max_distance / self.resolution))
        r0, c0 = max(row - reach, 0), max(col - reach, 0)
        window = self.navigable[r0:row + reach + 1, c0:col + reach + 1]
        cells = np.argwhere(window)
        if len(cells) == 0:
            return None
        d = np.hypot(cells[:, 0] + r0 - row, cells[:, 1] + c0 - col)
        i = int(np.argmin(d))
        if d[i] * self.resolution > max_distance:
            return None
        return int(cells[i, 0] + r0), int(cells[i, 1] + c0)

    # -- geodesics ----------------------------------------------------------------------------

    @cached_property
    def _graph(self) -> tuple[csr_matrix, np.ndarray]:
        nav = self.navigable
        rows, cols = nav.shape
        index = np.full(nav.shape, -1, dtype=np.int64)
        index[nav] = np.arange(int(nav.sum()))
        r, c = np.nonzero(nav)

        def free(rr: np.ndarray, cc: np.ndarray) -> np.ndarray:
            ok = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
            ok[ok] = nav[rr[ok], cc[ok]]
            return ok

        src, dst, cost = [], [], []
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            ok = free(r + dr, c + dc)
            if dr and dc:  # a diagonal step needs both orthogonal neighbours free: no corner cutting
                ok &= free(r + dr, c) & free(r, c + dc)
            a, b = index[r[ok], c[ok]], index[r[ok] + dr, c[ok] + dc]
            w = math.hypot(dr, dc) * self.resolution
            src += [a, b]
            dst += [b, a]
            cost += [np.full(len(a), w)] * 2
        n = int(nav.sum())
        graph = csr_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n))
        return graph, index

    def distance_field(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        """Geodesic distance from (x, y) to every cell ((rows, cols), inf where unreachable) and predecessors."""
        graph, index = self._graph
        cell = self.nearest_navigable(x, y)
        if cell is None:
            raise ValueError(f"({x:.2f}, {y:.2f}) is not near navigable space")
        node = int(index[cell])
        dist, pred = dijkstra(graph, indices=node, return_predecessors=True)
        field_ = np.full(self.shape, np.inf)
        field_[self.navigable] = dist
        cx, cy = self.center_of(*cell)
        return field_ + math.hypot(x - cx, y - cy), pred

    def geodesic(self, start: tuple[float, float], goal: tuple[float, float]) -> float:
        field_, _ = self.distance_field(*goal)
        return self.geodesic_in(field_, start)

    def geodesic_in(self, field_: np.ndarray, point: tuple[float, float]) -> float:
        cell = self.nearest_navigable(*point)
        if cell is None:
            return math.inf
        cx, cy = self.center_of(*cell)
        return float(field_[cell]) + math.hypot(point[0] - cx, point[1] - cy)

    def shortest_path(self, start: tuple[float, float], goal: tuple[float, float]) -> list[tuple[float, float]]:
        """Shortest collision-free polyline from start to goal (empty when unreachable)."""
        graph, index = self._graph
        _, pred = self.distance_field(*goal)
        cell = self.nearest_navigable(*start)
        if cell is None:
            return []
        inverse = np.argwhere(self.navigable)
        node = int(index[cell])
        cells = []
        while node >= 0:
            cells.append(tuple(inverse[node]))
            node = int(pred[node])
        if len(cells) == 1 and self.nearest_navigable(*goal) != cells[0]:
            return []
        points = [start, *[self.center_of(r, c) for r, c in cells[1:-1]], goal]
        return self._pull_string(points)

    def _pull_string(self, points: list[tuple[float, float]]) -> list[tuple[float, float]]:
        """Drop grid corners while the straight segment between kept points stays clear."""
        out = [points[0]]
        i = 0
        while i < len(points) - 1:
            j = len(points) - 1
            while j > i + 1 and not self.segment_clear(points[i], points[j]):
                j -= 1
            out.append(points[j])
            i = j
        return out

    def segment_clear(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Exact: the disc can slide from a to b touching nothing."""
        return self.footprints.segment_clearance(a, b) >= self.radius - 1e-9

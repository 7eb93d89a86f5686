"""A global 2D occupancy map built from depth and pose alone (the paper's equation 3).

Each frame's depth is back-projected to world points; a point near the floor marks its cell free,
a point in the robot's height band marks it occupied, and the cells in view nearer than what each
bearing hit are free (the rays crossed them: a polar scan over the field of view, vectorised). Cells keep
log-odds, so sensor noise and moving views do not make the map flicker. The grid grows in chunks
as the robot explores, up to a configured extent (bounded memory); points beyond it are dropped.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from agentvln.shared.contracts.vocabulary import Occupancy
from agentvln.shared.geometry import depth_to_world_points
from agentvln.shared.messages import DEFAULT_GEOMETRY, RGBDFrame

UNKNOWN, FREE, OCCUPIED = int(Occupancy.UNKNOWN), int(Occupancy.FREE), int(Occupancy.OCCUPIED)
HIT_CHANNELS = 5  # OccupancyMap.hits: sum dx, sum dy, sum dx^2, sum dy^2, count


@dataclass(frozen=True)
class MapConfig:
    resolution: float = 0.05
    camera_height: float = DEFAULT_GEOMETRY.camera_height  # floor = camera z - camera_height; the body's
    floor_band: float = 0.08  # |z - floor| below this: floor
    obstacle_band: tuple[float, float] = (0.10, 1.80)  # heights (above the floor) that block the robot
    max_range: float = 6.0  # metres; depth beyond is not trusted
    stride: int = 4  # pixel subsampling of the depth image
    l_free: float = -0.4
    l_occupied: float = 0.85
    l_clamp: float = 4.0
    free_threshold: float = -0.35
    occupied_threshold: float = 0.6
    chunk: float = 8.0  # metres the grid grows by
    max_extent: float = 80.0  # metres on a side at most


class OccupancyMap:
    """Log-odds grid in world coordinates; row = y, col = x; origin = world (x, y) of cell (0, 0)'s corner."""

    def __init__(self, config: MapConfig | None = None) -> None:
        self.config = config or MapConfig()
        self.logodds = np.zeros((0, 0), np.float32)
        # Per cell, where in it the obstacle points fell: sums of their x and y offsets from the cell's
        # centre and of their squares, and their count. The mean places the obstacle's surface to better
        # than a cell, the spread tells which way it runs (``surface``). 20 bytes a cell.
        self.hits = np.zeros((0, 0, HIT_CHANNELS), np.float32)
        self.origin = (0.0, 0.0)
        self.frames = 0
        self.updated_at = 0.0  # wall clock of the last integrated frame
        self.floor_z: float | None = None

    # -- geometry -------------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        return self.logodds.shape  # type: ignore[return-value]

    def cell(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        r = self.config.resolution
        return (np.floor((np.asarray(y) - self.origin[1]) / r).astype(np.int64),
                np.floor((np.asarray(x) - self.origin[0]) / r).astype(np.int64))

    def center(self, row: np.ndarray | int, col: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        r = self.config.resolution
        return self.origin[0] + (np.asarray(col) + 0.5) * r, self.origin[1] + (np.asarray(row) + 0.5) * r

    def _ensure(self, xs: np.ndarray, ys: np.ndarray) -> None:
        """Grow the grid (in chunks) so that the points fit, within ``max_extent``."""
        c = self.config
        lo_x, hi_x, lo_y, hi_y = float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
        if self.logodds.size == 0:
            cx, cy = (lo_x + hi_x) / 2, (lo_y + hi_y) / 2
            half = c.chunk
            self.origin = (math.floor((cx - half) / c.resolution) * c.resolution,
                           math.floor((cy - half) / c.resolution) * c.resolution)
            n = int(round(2 * half / c.resolution))
            self.logodds = np.zeros((n, n), np.float32)
            self.hits = np.zeros((n, n, HIT_CHANNELS), np.float32)
        rows, cols = self.shape
        x0, y0 = self.origin
        x1, y1 = x0 + cols * c.resolution, y0 + rows * c.resolution
        grow = [0, 0, 0, 0]  # left, right, bottom, top in cells
        step = int(round(c.chunk / c.resolution))
        if lo_x < x0:
            grow[0] = step * math.ceil((x0 - lo_x) / c.chunk)
        if hi_x >= x1:
            grow[1] = step * math.ceil((hi_x - x1 + c.resolution) / c.chunk)
        if lo_y < y0:
            grow[2] = step * math.ceil((y0 - lo_y) / c.chunk)
        if hi_y >= y1:
            grow[3] = step * math.ceil((hi_y - y1 + c.resolution) / c.chunk)
        limit = int(round(c.max_extent / c.resolution))
        grow[0] = min(grow[0], max(0, limit - cols - grow[1]))
        grow[1] = min(grow[1], max(0, limit - cols - grow[0]))
        grow[2] = min(grow[2], max(0, limit - rows - grow[3]))
        grow[3] = min(grow[3], max(0, limit - rows - grow[2]))
        if any(grow):
            self.logodds = np.pad(self.logodds, ((grow[2], grow[3]), (grow[0], grow[1])))
            if self.hits.shape[:2] != (rows, cols):  # a map whose grid was set directly (the truth map)
                self.hits = np.zeros((rows, cols, HIT_CHANNELS), np.float32)
            self.hits = np.pad(self.hits, ((grow[2], grow[3]), (grow[0], grow[1]), (0, 0)))
            self.origin = (x0 - grow[0] * c.resolution, y0 - grow[2] * c.resolution)

    # -- integration ----------------------------------------------------------------------------

    def integrate(self, frame: RGBDFrame) -> None:
        """Fold one frame into the map. Invalid depth (0, NaN, inf, out of range) is ignored."""
        c = self.config
        cam = np.array(frame.pose.position, dtype=float)
        floor = cam[2] - c.camera_height
        self.floor_z = floor
        points, _ = depth_to_world_points(frame.depth, frame.intrinsics, frame.pose, stride=c.stride,
                                          min_depth=0.05, max_depth=c.max_range)
        if len(points) == 0:
            return
        height = points[:, 2] - floor
        is_floor = np.abs(height) < c.floor_band
        is_obstacle = (height >= c.obstacle_band[0]) & (height <= c.obstacle_band[1])
        keep = is_floor | is_obstacle
        points, is_obstacle = points[keep], is_obstacle[keep]
        if len(points) == 0:
            return
        self._ensure(np.append(points[:, 0], cam[0]), np.append(points[:, 1], cam[1]))
        h, w = self.shape
        free_cells = self._free_wedge(cam[:2], frame, points[:, :2], is_obstacle)
        occ_r, occ_c = self.cell(points[is_obstacle, 0], points[is_obstacle, 1])
        floor_r, floor_c = self.cell(points[~is_obstacle, 0], points[~is_obstacle, 1])
        occupied = self._record_hits(points[is_obstacle, :2], occ_r, occ_c)
        free = np.setdiff1d(np.union1d(free_cells, self._flat(floor_r, floor_c)), occupied, assume_unique=False)
        lo = self.logodds.reshape(-1)
        lo[free] = np.clip(lo[free] + c.l_free, -c.l_clamp, c.l_clamp)
        lo[occupied] = np.clip(lo[occupied] + c.l_occupied, -c.l_clamp, c.l_clamp)
        self.frames += 1
        self.updated_at = time.time()

    def _record_hits(self, xy: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Add the obstacle points' offsets within their cells to ``hits``; return those cells (flat, sorted).

        Bincounts over the points' bounding box give the occupied cells and their sums at once: no
        sort, no per-point loop, no full-grid temporary.
        """
        h, w = self.shape
        ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        if not ok.any():
            return np.zeros(0, np.int64)
        rows, cols, xy = rows[ok], cols[ok], xy[ok]
        r0, c0 = int(rows.min()), int(cols.min())
        bw = int(cols.max()) - c0 + 1
        size = (int(rows.max()) - r0 + 1) * bw
        local = (rows - r0) * bw + (cols - c0)
        count = np.bincount(local, minlength=size)
        nz = np.flatnonzero(count)
        cells = (nz // bw + r0) * w + (nz % bw + c0)
        if self.hits.shape[:2] != (h, w):
            return cells
        r = self.config.resolution
        dx = xy[:, 0] - (self.origin[0] + (cols + 0.5) * r)
        dy = xy[:, 1] - (self.origin[1] + (rows + 0.5) * r)
        add = np.stack([np.bincount(local, dx, size)[nz], np.bincount(local, dy, size)[nz],
                        np.bincount(local, dx * dx, size)[nz], np.bincount(local, dy * dy, size)[nz], count[nz]],
                       axis=1).astype(np.float32)
        flat = self.hits.reshape(-1, HIT_CHANNELS)
        total = flat[cells] + add
        total[total[:, 4] > 4096] *= 0.5  # keep float32 sums precise: halve old counts (mean and spread stay)
        flat[cells] = total
        return cells

    def surface(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per cell: world x and y of the mean obstacle point, whether the points spread more along x
        than along y (a surface running along x), and how many there are (0: none; the centre then)."""
        cx, cy = self.center(rows, cols)
        if self.hits.shape[:2] != self.shape:
            return cx, cy, np.zeros(np.shape(rows), bool), np.zeros(np.shape(rows))
        sx, sy, sxx, syy, n = np.moveaxis(self.hits[rows, cols].astype(np.float64), -1, 0)
        safe = np.maximum(n, 1)
        mx, my = sx / safe, sy / safe
        along_x = sxx / safe - mx * mx > syy / safe - my * my
        return cx + mx, cy + my, along_x, n

    def _flat(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        h, w = self.shape
        ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        return np.unique(rows[ok] * w + cols[ok])

    def _free_wedge(self, origin: np.ndarray, frame: RGBDFrame, points: np.ndarray,
                    is_obstacle: np.ndarray) -> np.ndarray:
        """Cells in view and nearer than what each bearing hit: the free space the rays crossed.

        A polar profile over the horizontal field of view: per bearing bin, free up to the nearest
        obstacle point, or up to the farthest floor point when there is none.
        """
        c = self.config
        forward = frame.pose.rotation[:, 2]
        heading = math.atan2(forward[1], forward[0])
        half_fov = math.atan((frame.intrinsics.width / 2) / frame.intrinsics.fx)
        bins = max(32, int(frame.intrinsics.width / c.stride))
        rel = points - origin
        bearing = np.arctan2(rel[:, 1], rel[:, 0]) - heading
        bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
        dist = np.hypot(rel[:, 0], rel[:, 1])
        b = np.clip(((bearing + half_fov) / (2 * half_fov) * bins).astype(np.int64), 0, bins - 1)
        reach = np.zeros(bins)
        np.maximum.at(reach, b[~is_obstacle], dist[~is_obstacle])
        nearest = np.full(bins, np.inf)
        np.minimum.at(nearest, b[is_obstacle], dist[is_obstacle])
        reach = np.where(np.isfinite(nearest), nearest - c.resolution, reach)
        reach = _fill_gaps(reach, seen=np.bincount(b, minlength=bins) > 0)
        top = float(reach.max(initial=0.0))
        if top <= 0:
            return np.zeros(0, np.int64)
        # candidate cells: the bounding box of the wedge
        h, w = self.shape
        r0, c0 = self.cell(origin[0] - top, origin[1] - top)
        r1, c1 = self.cell(origin[0] + top, origin[1] + top)
        r0, c0, r1, c1 = max(int(r0), 0), max(int(c0), 0), min(int(r1), h - 1), min(int(c1), w - 1)
        rows, cols = np.mgrid[r0:r1 + 1, c0:c1 + 1]
        xs, ys = self.center(rows, cols)
        dx, dy = xs - origin[0], ys - origin[1]
        cb = (np.arctan2(dy, dx) - heading + np.pi) % (2 * np.pi) - np.pi
        inside = np.abs(cb) <= half_fov
        cbin = np.clip(((cb + half_fov) / (2 * half_fov) * bins).astype(np.int64), 0, bins - 1)
        free = inside & (np.hypot(dx, dy) <= reach[cbin])
        return (rows[free] * w + cols[free]).astype(np.int64)

    # -- reading --------------------------------------------------------------------------------

    def classes(self) -> np.ndarray:
        """UNKNOWN / FREE / OCCUPIED per cell."""
        out = np.full(self.shape, UNKNOWN, np.uint8)
        out[self.logodds <= self.config.free_threshold] = FREE
        out[self.logodds >= self.config.occupied_threshold] = OCCUPIED
        return out

    def explored(self) -> np.ndarray:
        return self.classes() != UNKNOWN

    def clearance(self, classes: np.ndarray | None = None) -> np.ndarray:
        """Metres from each cell to the nearest occupied cell."""
        classes = self.classes() if classes is None else classes
        if classes.size == 0:
            return np.zeros(classes.shape)
        return ndimage.distance_transform_edt(classes != OCCUPIED) * self.config.resolution

    def navigable(self, radius: float) -> np.ndarray:
        """Known-free cells where a disc of ``radius`` fits among the known obstacles."""
        classes = self.classes()
        return (classes == FREE) & (self.clearance(classes) > radius)

    def reset(self) -> None:
        self.logodds = np.zeros((0, 0), np.float32)
        self.hits = np.zeros((0, 0, HIT_CHANNELS), np.float32)
        self.origin = (0.0, 0.0)
        self.frames = 0


def _fill_gaps(reach: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Bearing bins no point fell in take the nearer of their nearest seen neighbours (conservative)."""
    if seen.all() or not seen.any():
        return reach
    idx = np.arange(len(reach))
    left = np.maximum.accumulate(np.where(seen, idx, -1))
    right = np.minimum.accumulate(np.where(seen, idx, len(reach))[::-1])[::-1]
    lv = np.where(left >= 0, reach[np.clip(left, 0, None)], np.inf)
    rv = np.where(right < len(reach), reach[np.clip(right, None, len(reach) - 1)], np.inf)
    return np.where(seen, reach, np.minimum(lv, rv))

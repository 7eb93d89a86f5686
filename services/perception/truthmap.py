"""The privileged candidate source (simulator only), mimicking the official code: the true
navigability grid as the full map, a fog of war revealed along rays within the camera's field of
view (8 m), and the same frontier pipeline on top. Labelled ``truth`` everywhere it appears, so
evaluation can compare depth-built and privileged maps; never the default.
"""

from __future__ import annotations

import math

import numpy as np

from agentvln.services.perception.occupancy import FREE, OCCUPIED, UNKNOWN, MapConfig, OccupancyMap
from agentvln.shared.contracts.sim import Truth


class TruthMap:
    """The simulator's navigability grid (``sim/truth`` with ``navigable``), revealed as the camera sees it."""

    def __init__(self, truth: Truth, visible_radius: float = 8.0) -> None:
        if truth.navigable is None:
            raise ValueError("the simulator's truth reply carries no navigability grid")
        self.scene_id = truth.scene_id
        self.navigable = np.asarray(truth.navigable, bool)
        self.resolution = truth.grid_resolution
        self.visible_radius = visible_radius
        self.explored = np.zeros(self.navigable.shape, bool)
        self.map = OccupancyMap(MapConfig(resolution=self.resolution))
        self.map.origin = (0.0, 0.0)
        self.map.logodds = np.zeros(self.navigable.shape, np.float32)

    def reveal(self, x: float, y: float, heading: float, half_fov: float) -> None:
        """Fog of war: cells seen along rays that stop at non-navigable cells."""
        res = self.resolution
        steps = np.arange(1, int(self.visible_radius / res)) * res
        h, w = self.explored.shape
        for bearing in np.linspace(-half_fov, half_fov, 111):
            ang = heading + bearing
            cols = ((x + steps * math.cos(ang)) / res).astype(np.int64)
            rows = ((y + steps * math.sin(ang)) / res).astype(np.int64)
            inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            stop = len(steps) if inside.all() else int(np.argmin(inside))
            rows, cols = rows[:stop], cols[:stop]
            nav = self.navigable[rows, cols]
            end = int(np.argmin(nav)) if not nav.all() else len(rows)
            self.explored[rows[:end], cols[:end]] = True
        r, c = min(max(int(y / res), 0), h - 1), min(max(int(x / res), 0), w - 1)
        self.explored[r, c] = True

    def classes(self) -> np.ndarray:
        out = np.full(self.explored.shape, OCCUPIED, np.uint8)
        out[self.navigable] = UNKNOWN
        out[self.navigable & self.explored] = FREE
        return out

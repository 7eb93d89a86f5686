"""Scenes and scans for perception tests, measured against the simulator's ground truth."""

from __future__ import annotations

import math

import numpy as np

from agentvln.services.perception.occupancy import OccupancyMap
from agentvln.services.sim.furniture import CATEGORIES, COLOURS
from agentvln.services.sim.generator import _structure
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.scene import Room, Scene, SceneObject, rotate_part
from agentvln.services.sim.world import SimWorld


def box_room(width: float = 5.0, depth: float = 4.0, furniture: list[tuple[str, float, float, int]] = ()) -> Scene:
    """An empty room (walls at known places), optionally with (category, x, y, quarter) objects."""
    room = Room(index=0, type="living_room", x0=0.0, y0=0.0, x1=width, y1=depth)
    walls = [("y", 0.0, 0.0, width), ("y", depth, 0.0, width), ("x", 0.0, 0.0, depth), ("x", width, 0.0, depth)]
    objects = _structure([room], [], walls, width, depth)
    rng = np.random.default_rng(0)
    for category, x, y, quarter in furniture:
        spec = CATEGORIES[category]
        w, d = spec.width[0], spec.depth[0]
        parts = [rotate_part(p, quarter, (x, y)) for p in spec.build(w, d, COLOURS[spec.colours[0]], rng)]
        objects.append(SceneObject(instance=len(objects) + 1, category=category, colour=spec.colours[0], room=0,
                                   parts=parts, position=(x, y), yaw=quarter * math.pi / 2))
    return Scene(scene_id="box", generator="test", seed=0, width=width, depth=depth, rooms=[room], doors=[],
                 objects=objects)


def scan(world: SimWorld, omap: OccupancyMap, turns: int = 24) -> None:
    """Turn a full circle on the spot, integrating every view."""
    for _ in range(turns):
        omap.integrate(world.observe())
        world.act("turn", 2 * math.pi / turns)


def explored_iou(omap: OccupancyMap, grid: NavGrid, radius: float = 0.18) -> float:
    """IoU of map-navigable and truly navigable cells over the explored part of the apartment."""
    nav = omap.navigable(radius)
    rows, cols = np.nonzero(omap.explored())
    xs, ys = omap.center(rows, cols)
    inside = (xs > 0) & (ys > 0) & (xs < grid.scene.width) & (ys < grid.scene.depth)
    truth = np.array([grid.navigable[grid.cell_of(x, y)] for x, y in zip(xs[inside], ys[inside], strict=True)])
    mine = nav[rows[inside], cols[inside]]
    return float((truth & mine).sum() / max(1, (truth | mine).sum()))

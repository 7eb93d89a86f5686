"""Scenes and scans for perception tests, measured against the simulator's ground truth."""

from __future__ import annotations

import math

import numpy as np

from agentvln.services.perception.detect import Detection, Detector, measure_mask
from agentvln.services.perception.occupancy import OccupancyMap
from agentvln.services.sim.furniture import CATEGORIES, COLOURS
from agentvln.services.sim.generator import _structure
from agentvln.services.sim.navigation import Footprints, NavGrid
from agentvln.services.sim.scene import Room, Scene, SceneObject, rotate_part
from agentvln.services.sim.world import SimWorld
from agentvln.shared.messages import RGBDFrame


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


def true_free_distance(obstacles: NavGrid | Footprints, x: float, y: float, angle: float, far: float = 8.0) -> float:
    """The simulator's truth: how far a ray from (x, y) runs before it touches an obstacle footprint
    (bisection on the simulator's exact segment clearance, to 0.1 mm); ``far`` if it touches none."""
    fp = obstacles.footprints if isinstance(obstacles, NavGrid) else obstacles
    dx, dy = math.cos(angle), math.sin(angle)
    if fp.segment_clearance((x, y), (x + far * dx, y + far * dy)) > 0:
        return far
    lo, hi = 0.0, far
    while hi - lo > 1e-4:
        mid = (lo + hi) / 2
        if fp.segment_clearance((x, y), (x + mid * dx, y + mid * dy)) > 0:
            lo = mid
        else:
            hi = mid
    return lo


def depth_points(frame: RGBDFrame, u: int, v: int, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points of the rendered depth around pixel (u, v): pixel columns, rows and H x W x 3 points.

    Written out from the pinhole model (pixel centres at integers) rather than with the library's
    projection, so that a test using it checks the library against the renderer, not against itself.
    """
    k = frame.intrinsics
    h, w = frame.depth.shape
    vs, us = np.mgrid[max(v - radius, 0):min(v + radius + 1, h), max(u - radius, 0):min(u + radius + 1, w)]
    d = frame.depth[vs, us].astype(float)
    cam = np.stack([(us - k.cx) / k.fx * d, (vs - k.cy) / k.fy * d, d], axis=-1)
    return us, vs, cam @ np.asarray(frame.pose.rotation).T + np.asarray(frame.pose.position)


def seen_pixel(frame: RGBDFrame, world: tuple[float, float, float], near: tuple[float, float],
               radius: int = 12) -> tuple[float, float, float]:
    """Where the camera actually sees a world point: the pixel near ``near`` whose rendered depth
    back-projects closest to it. Returns (u, v, gap in metres)."""
    us, vs, pts = depth_points(frame, int(round(near[0])), int(round(near[1])), radius)
    gap = np.linalg.norm(pts - np.asarray(world), axis=-1)
    gap[~np.isfinite(gap)] = np.inf
    i = np.unravel_index(int(np.argmin(gap)), gap.shape)
    return float(us[i]), float(vs[i]), float(gap[i])


class CentreDetector(Detector):
    """A stand-in for a real detector plugged in as ``module:Class``: no instance ids, just RGB-D.
    It calls the centre 40 x 40 pixels a sofa."""

    name = "test-centre"

    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None,
               labels: list[str] | None = None) -> list[Detection]:
        assert frame.instance is None and categories is None  # it was not handed the simulator's ids
        mask = np.zeros(frame.depth.shape, bool)
        h, w = mask.shape
        mask[h // 2 - 20:h // 2 + 20, w // 2 - 20:w // 2 + 20] = True
        return [measure_mask(frame, mask, "sofa", None, self.name)]


class BrokenDetector(Detector):
    name = "test-broken"

    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None,
               labels: list[str] | None = None) -> list[Detection]:
        raise RuntimeError("CUDA out of memory")


def object_footprints(obj: SceneObject) -> Footprints:
    """The floor footprint of one object's parts that reach into the robot's height band."""
    rects = [(p.center[0] - p.size[0], p.center[1] - p.size[1], p.center[0] + p.size[0], p.center[1] + p.size[1])
             for p in obj.parts if p.blocks_floor and p.kind == "box"]
    circles = [(p.center[0], p.center[1], p.radius_xy) for p in obj.parts if p.blocks_floor and p.kind != "box"]
    return Footprints(np.array(rects, float).reshape(-1, 4), np.array(circles, float).reshape(-1, 3))

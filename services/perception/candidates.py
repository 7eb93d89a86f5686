"""Candidate waypoints from a map: frontier midpoints and open-direction path points (as the
official AgentVLN code proposes them, built from depth and pose instead of a navmesh).

- Frontiers: known-free cells next to unknown cells, grouped into 8-connected segments; each
  segment offers the known-free cell nearest its centroid that keeps the safety distance from both
  obstacles and unknown space (nothing unseen can be under the waypoint).
- Path points: along a fan of bearings in view, the farthest safe free cell before the map stops
  being free - so a corridor or doorway with nothing unknown behind it still yields a candidate.
- Visibility first, as the official code does: a proposal is kept only if it projects into the
  image (equation 4) and the depth there is not nearer than it by more than the occlusion tolerance.
  Only then are they ordered and spaced, so a hidden proposal never suppresses a visible one.
- Order: frontiers by length (longest first), then by distance; path points after them, nearest
  first. Greedy spacing, at most K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import ndimage

from agentvln.services.perception.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from agentvln.shared.geometry import floor_distance_and_bearing, project_to_image
from agentvln.shared.messages import CandidateWaypoint, RGBDFrame


@dataclass(frozen=True)
class CandidateConfig:
    max_candidates: int = 5
    safety_distance: float = 0.25  # metres from the nearest obstacle
    min_spacing: float = 0.5
    min_frontier_cells: int = 3
    min_unknown_area: float = 2.0  # m2; smaller enclosed unknown pockets make no frontier (official)
    min_distance: float = 0.8  # nearer candidates are not worth a decision
    max_distance: float = 8.0
    path_bearing_step_deg: float = 7.5
    occlusion_tolerance: float = 0.2
    depth_patch_radius: int = 3
    window: float = 8.0  # metres each way around the agent searched for candidates


@dataclass
class Proposal:
    x: float
    y: float
    source: Literal["frontier", "path", "truth"]
    length: float  # frontier length in metres (0 for path points)


def frontier_proposals(classes: np.ndarray, unknown: np.ndarray, safe: np.ndarray, omap: OccupancyMap,
                       config: CandidateConfig, source: Literal["frontier", "truth"] = "frontier") -> list[Proposal]:
    """One waypoint per frontier segment: the safe known-free cell nearest the segment's centroid."""
    res = omap.config.resolution
    near_unknown = ndimage.maximum_filter(unknown.view(np.uint8), size=3).astype(bool)
    frontier = (classes == FREE) & near_unknown
    labels, count = ndimage.label(frontier, structure=np.ones((3, 3), bool))
    if count == 0:
        return []
    reach = int(round(0.8 / res))
    h, w = classes.shape
    out = []
    for index, cells in enumerate(ndimage.find_objects(labels), start=1):
        if cells is None:
            continue
        rr, cc = np.nonzero(labels[cells] == index)
        if len(rr) < config.min_frontier_cells:
            continue
        cy, cx = rr.mean() + cells[0].start, cc.mean() + cells[1].start
        r0, r1 = max(int(cy) - reach, 0), min(int(cy) + reach + 1, h)
        c0, c1 = max(int(cx) - reach, 0), min(int(cx) + reach + 1, w)
        sr, sc = np.nonzero(safe[r0:r1, c0:c1])
        if len(sr) == 0:
            continue
        sr, sc = sr + r0, sc + c0
        pick = int(np.argmin((sr - cy) ** 2 + (sc - cx) ** 2))
        x, y = omap.center(sr[pick], sc[pick])
        out.append(Proposal(float(x), float(y), source, length=len(rr) * res))
    return out


def _without_small_pockets(unknown: np.ndarray, min_cells: float) -> np.ndarray:
    """Unknown regions smaller than ``min_cells`` and not touching the window's edge count as seen."""
    labels, count = ndimage.label(unknown)
    if count == 0:
        return unknown
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    keep = sizes >= min_cells
    keep[edge] = True
    keep[0] = False
    return keep[labels]


def path_proposals(classes: np.ndarray, safe: np.ndarray, omap: OccupancyMap, agent: tuple[float, float],
                   heading: float, half_fov: float, config: CandidateConfig) -> list[Proposal]:
    """The farthest safe free point along each bearing in view, stopping where free space ends."""
    res = omap.config.resolution
    h, w = classes.shape
    out = []
    steps = np.arange(1, int(config.max_distance / res)) * res
    for bearing in np.arange(-half_fov, half_fov + 1e-9, math.radians(config.path_bearing_step_deg)):
        ang = heading + bearing
        xs, ys = agent[0] + steps * math.cos(ang), agent[1] + steps * math.sin(ang)
        rows, cols = omap.cell(xs, ys)
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        stop = len(steps) if inside.all() else int(np.argmin(inside))
        rows, cols = rows[:stop], cols[:stop]
        walkable = safe[rows, cols]
        blocked = np.nonzero(classes[rows, cols] != FREE)[0]
        end = int(blocked[0]) if len(blocked) else len(rows)
        good = np.nonzero(walkable[:end])[0]
        if len(good) == 0:
            continue
        last = int(good[-1])
        if steps[last] >= config.min_distance:
            x, y = omap.center(rows[last], cols[last])
            out.append(Proposal(float(x), float(y), "path", 0.0))
    return out


def order_and_space(proposals: list[Proposal], agent: tuple[float, float], config: CandidateConfig) -> list[Proposal]:
    def key(p: Proposal) -> tuple[int, float, float]:
        d = math.dist((p.x, p.y), agent)
        return (0, -p.length, d) if p.source != "path" else (1, 0.0, d)

    chosen: list[Proposal] = []
    for p in sorted(proposals, key=key):
        d = math.dist((p.x, p.y), agent)
        if not config.min_distance <= d <= config.max_distance:
            continue
        if all(math.dist((p.x, p.y), (q.x, q.y)) >= config.min_spacing for q in chosen):
            chosen.append(p)
    return chosen


def _visible(proposals: list[Proposal], frame: RGBDFrame, floor_z: float,
             config: CandidateConfig) -> list[tuple[Proposal, tuple[float, float]]]:
    """The proposals in view and not hidden behind something nearer, in their order, with their pixels."""
    if not proposals:
        return []
    world = np.array([(p.x, p.y, floor_z) for p in proposals])
    proj = project_to_image(frame.intrinsics, frame.pose, world)
    out = []
    rad = config.depth_patch_radius
    for i, p in enumerate(proposals):
        if not proj.in_image[i]:
            continue
        u, v = proj.pixels[i]
        iu, iv = int(round(u)), int(round(v))
        patch = frame.depth[max(iv - rad, 0):iv + rad + 1, max(iu - rad, 0):iu + rad + 1]
        valid = patch[np.isfinite(patch) & (patch > 0)]
        if len(valid) == 0 or float(np.median(valid)) + config.occlusion_tolerance < proj.depth[i]:
            continue
        out.append((p, (float(u), float(v))))
    return out


def _as_candidates(seen: list[tuple[Proposal, tuple[float, float]]], frame: RGBDFrame, floor_z: float,
                   config: CandidateConfig) -> list[CandidateWaypoint]:
    out: list[CandidateWaypoint] = []
    for p, pixel in seen[:config.max_candidates]:
        world = (p.x, p.y, floor_z)
        distance, bearing = floor_distance_and_bearing(frame.pose, np.array(world))
        out.append(CandidateWaypoint(id=len(out), pixel=pixel, world=world, distance=distance, bearing=bearing,
                                     source=p.source))
    return out


def visible_candidates(proposals: list[Proposal], frame: RGBDFrame, floor_z: float,
                       config: CandidateConfig) -> list[CandidateWaypoint]:
    """Project floor points into the image; keep those in view and not hidden behind something nearer."""
    return _as_candidates(_visible(proposals, frame, floor_z, config), frame, floor_z, config)


def select_candidates(proposals: list[Proposal], frame: RGBDFrame, floor_z: float, agent: tuple[float, float],
                      config: CandidateConfig) -> list[CandidateWaypoint]:
    """Visibility and occlusion first, then order and spacing (the official order): a proposal hidden
    behind a wall cannot push a visible one within ``min_spacing`` of it out of the list."""
    seen = _visible(proposals, frame, floor_z, config)
    pixels = {id(p): pixel for p, pixel in seen}
    ordered = order_and_space([p for p, _ in seen], agent, config)
    return _as_candidates([(p, pixels[id(p)]) for p in ordered], frame, floor_z, config)


def candidates_from_map(omap: OccupancyMap, frame: RGBDFrame, config: CandidateConfig,
                        classes: np.ndarray | None = None, source: Literal["frontier", "truth"] = "frontier",
                        floor_z: float | None = None) -> list[CandidateWaypoint]:
    """Frontier and path candidates of the map around the camera, visible in ``frame``."""
    classes = omap.classes() if classes is None else classes
    if classes.size == 0:
        return []
    cam = frame.pose.position
    agent = (cam[0], cam[1])
    forward = frame.pose.rotation[:, 2]
    heading = math.atan2(forward[1], forward[0])
    half_fov = math.atan((frame.intrinsics.width / 2) / frame.intrinsics.fx)
    window, (r0, c0) = _window(omap, classes, agent, config.window)
    res = omap.config.resolution
    occupied = window == OCCUPIED
    # Walls seen at grazing angles leave gaps of unknown cells: unknown cells right beside an
    # obstacle make no frontier, so free space does not "see" the outside through a wall.
    beside_wall = ndimage.maximum_filter(occupied.view(np.uint8), size=5).astype(bool)
    unknown = _without_small_pockets((window == UNKNOWN) & ~beside_wall, config.min_unknown_area / res**2)
    # Waypoints keep the safety distance from obstacles and from the unknown (nothing unseen under them).
    blocked_distance = ndimage.distance_transform_edt(~(occupied | unknown)) * res
    safe = (window == FREE) & (blocked_distance >= config.safety_distance)
    sub = _SubMap(omap, r0, c0)
    proposals = frontier_proposals(window, unknown, safe, sub, config, source)  # type: ignore[arg-type]
    proposals += path_proposals(window, safe, sub, agent, heading, half_fov, config)  # type: ignore[arg-type]
    floor = floor_z if floor_z is not None else (omap.floor_z if omap.floor_z is not None else cam[2] - omap.config.camera_height)
    return select_candidates(proposals, frame, floor, agent, config)


def _window(omap: OccupancyMap, classes: np.ndarray, agent: tuple[float, float],
            size: float) -> tuple[np.ndarray, tuple[int, int]]:
    h, w = classes.shape
    r, c = omap.cell(agent[0], agent[1])
    half = int(size / omap.config.resolution)
    r0, c0 = max(int(r) - half, 0), max(int(c) - half, 0)
    return classes[r0:min(int(r) + half, h), c0:min(int(c) + half, w)], (r0, c0)


class _SubMap:
    """Cell <-> world conversion for a window of a map."""

    def __init__(self, omap: OccupancyMap, r0: int, c0: int) -> None:
        self.config = omap.config
        self._omap = omap
        self.r0, self.c0 = r0, c0

    def cell(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        r, c = self._omap.cell(x, y)
        return r - self.r0, c - self.c0

    def center(self, row: np.ndarray | int, col: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
        return self._omap.center(np.asarray(row) + self.r0, np.asarray(col) + self.c0)

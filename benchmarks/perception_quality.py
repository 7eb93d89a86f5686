"""Perception quality against the simulator's ground truth: the measured figures behind docs/performance.md.

    .venv/bin/python benchmarks/perception_quality.py

- map: IoU of map-navigable and truly navigable cells over the explored area, after a 360 degree
  scan, a short walk and another scan, per scene;
- candidates: whether each returned candidate is on truly navigable floor, and its re-projection
  error: the distance in pixels from the candidate's pixel to the pixel where the renderer's depth
  actually shows its world point (found by back-projecting the rendered depth around it, written
  out from the pinhole model: an independent check, not the projection that made the pixel);
- pixel_to_world at 3 m: a camera 3 m from a wall; error to the exact ray-wall intersection, over a
  grid of wall pixels;
- measure: free space ahead / left / right after a 360 degree scan (a 6 x 4 m box, 20 poses; and
  apartments, 8 directions each) against the simulator's exact ray to the first obstacle footprint,
  and the distance to an object by label against its true front face.
"""

from __future__ import annotations

import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.perception.candidates import CandidateConfig, candidates_from_map  # noqa: E402
from agentvln.services.perception.detect import SimInstanceDetector  # noqa: E402
from agentvln.services.perception.measure import answer_free_space, answer_object  # noqa: E402
from agentvln.services.perception.occupancy import OccupancyMap  # noqa: E402
from agentvln.services.perception.pixel import pixel_to_world  # noqa: E402
from agentvln.services.sim.navigation import NavGrid  # noqa: E402
from agentvln.services.sim.world import SimWorld  # noqa: E402
from tests.perception.helpers import (  # noqa: E402
    box_room, explored_iou, object_footprints, scan, seen_pixel, true_free_distance)

IOU_SCENES = ["apt1-000002", "apt1-000005", "apt1-000007", "apt1-000011", "apt1-500001", "apt1-500003"]
CANDIDATE_SCENES = ["apt1-000002", "apt1-000005", "apt1-500001"]
WALL_FACE = 6.0 - 0.05  # the east wall's face in a 6 m box (walls 0.1 m thick, centred on the edges)


def heading_of(frame) -> float:  # noqa: ANN001
    return math.atan2(frame.pose.rotation[1, 2], frame.pose.rotation[0, 2])


def map_iou(world: SimWorld) -> list[tuple[str, float, float]]:
    out = []
    for scene_id in IOU_SCENES:
        world.load(scene_id)
        omap = OccupancyMap()
        scan(world, omap)
        for _ in range(8):
            world.act("forward", 0.5)
        scan(world, omap, turns=12)
        out.append((scene_id, explored_iou(omap, world.grid), float(omap.explored().sum()) * 0.05**2))
    return out


def candidate_checks(world: SimWorld) -> tuple[int, int, list[float], list[float]]:
    """(candidates, on truly navigable floor, re-projection errors in px, depth-at-pixel errors in %)."""
    total, navigable, px_err, depth_err = 0, 0, [], []
    config = CandidateConfig()
    for scene_id in CANDIDATE_SCENES:
        world.load(scene_id)
        omap = OccupancyMap()
        for _ in range(12):
            frame = world.observe()
            omap.integrate(frame)
            cam = frame.pose.position
            for c in candidates_from_map(omap, frame, config):
                total += 1
                navigable += bool(world.grid.navigable[world.grid.cell_of(c.world[0], c.world[1])])
                u, v, _ = seen_pixel(frame, c.world, c.pixel)
                px_err.append(math.hypot(u - c.pixel[0], v - c.pixel[1]))
                _, _, gap = seen_pixel(frame, c.world, c.pixel, radius=0)  # what the camera sees at that pixel
                depth_err.append(100 * gap / math.hypot(c.world[0] - cam[0], c.world[1] - cam[1]))
            world.act("turn", math.radians(30))
    return total, navigable, px_err, depth_err


def pixel_errors(world: SimWorld) -> list[float]:
    """pixel_to_world against the exact ray-wall intersection, 3 m from the wall, over a grid of wall pixels."""
    scene = box_room(6.0, 4.0)
    world.use(scene, NavGrid(scene), WALL_FACE - 3.0, 2.0, 0.0)
    frame = world.observe()
    k, pose = frame.intrinsics, frame.pose
    errors = []
    for u in range(200, 441, 20):
        for v in range(120, 361, 20):
            p = pixel_to_world(frame, u, v)
            ray = np.asarray(pose.rotation) @ np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
            t = (WALL_FACE - pose.position[0]) / ray[0]
            true = np.asarray(pose.position) + t * ray
            if 0.05 < true[2] < 2.4 and abs(true[1] - 2.0) < 1.9:  # on the wall, not the floor or a corner
                errors.append(float(np.linalg.norm(np.asarray(p.world) - true)))
    return errors


def free_space_errors(world: SimWorld) -> tuple[list[float], list[float], list[str]]:
    """Relative errors (%) in the box and in apartments, and what ended each apartment ray."""
    box_err = []
    scene = box_room(6.0, 4.0)
    grid = NavGrid(scene)
    rng = np.random.default_rng(1)
    for _ in range(20):
        world.use(scene, grid, rng.uniform(1.0, 5.0), rng.uniform(1.0, 3.0), rng.uniform(-math.pi, math.pi))
        omap = OccupancyMap()
        scan(world, omap)
        frame = world.observe()
        cam, heading = frame.pose.position, heading_of(frame)
        for direction, offset in (("ahead", 0.0), ("left", math.pi / 2), ("right", -math.pi / 2)):
            a = answer_free_space(omap, cam[0], cam[1], heading, direction)
            true = true_free_distance(grid, cam[0], cam[1], heading + offset)
            box_err.append(100 * (a.distance - true) / true if a.answered else math.nan)
    apt_err, bounds = [], []
    for scene_id in ("apt1-000002", "apt1-000007", "apt1-000011", "apt1-500003"):
        world.load(scene_id)
        omap = OccupancyMap()
        scan(world, omap)
        frame = world.observe()
        cam, heading = frame.pose.position, heading_of(frame)
        for k in range(8):
            angle = heading + k * math.pi / 4
            a = answer_free_space(omap, cam[0], cam[1], angle, "ahead")
            true = true_free_distance(world.grid, cam[0], cam[1], angle)
            bounds.append(str(a.bounded_by))
            apt_err.append(100 * (a.distance - true) / true if a.answered else math.nan)
    return box_err, apt_err, bounds


def object_errors(world: SimWorld) -> dict[str, list[float]]:
    """measure by label against three truths (relative errors, %).

    along: the object's footprint along the answer's own bearing (what "the fridge is d m that way"
    claims); front: the centre of the fridge's front face (the unit test's truth); nearest: the
    nearest point of its footprint. A fridge in a box seen from 4 places, each looking straight ahead
    and turned toward it; then every object detected along a walk in 3 apartments ("along" only).
    """
    out: dict[str, list[float]] = {"along": [], "front": [], "nearest": [], "apartments": []}
    for x, y in ((WALL_FACE - 3.0, 1.6), (WALL_FACE - 3.5, 2.0), (WALL_FACE - 2.5, 1.2), (WALL_FACE - 4.0, 2.4)):
        for yaw in (0.0, math.atan2(3.2 - y, WALL_FACE - 1.0 - x)):
            scene = box_room(6.0, 4.0, furniture=[("fridge", WALL_FACE - 1.0, 3.2, 3)])
            world.use(scene, NavGrid(scene), x, y, yaw)
            frame = world.observe(instances=True)
            found = SimInstanceDetector().detect(frame, scene.instance_categories(), labels=["fridge"])
            answer = answer_object(found, "fridge")
            obj = next(o for o in scene.furniture if o.category == "fridge")
            fp = object_footprints(obj)
            front_x = float(fp.rects[:, 0].min())
            bearing = math.atan2(answer.world[1] - y, answer.world[0] - x)
            truths = {"along": true_free_distance(fp, x, y, bearing),
                      "front": math.hypot(front_x - x, obj.position[1] - y),
                      "nearest": float(fp.clearance(np.array([[x, y]]))[0])}
            for key, true in truths.items():
                out[key].append(100 * (answer.distance - true) / true)
    detector = SimInstanceDetector()
    for scene_id in ("apt1-000002", "apt1-000005", "apt1-500001"):
        world.load(scene_id)
        objects = {o.instance: o for o in world.scene.objects}
        for _ in range(12):
            frame = world.observe(instances=True)
            cam = frame.pose.position
            for d in detector.detect(frame, world.scene.instance_categories()):
                fp = object_footprints(objects[d.instance])
                if len(fp.rects) + len(fp.circles) == 0:
                    continue  # a rug: nothing in the robot's height band to measure to
                true = true_free_distance(fp, cam[0], cam[1], math.atan2(d.world[1] - cam[1], d.world[0] - cam[0]))
                out["apartments"].append(100 * (d.distance - true) / true if true < 8.0 else math.nan)
            world.act("turn", math.radians(30))
    return out


def describe(values: list[float], unit: str, digits: int = 2) -> str:
    a = np.abs(np.asarray(values, float))
    return (f"median {np.nanmedian(a):.{digits}f} {unit}, max {np.nanmax(a):.{digits}f} {unit} "
            f"(n = {len(a)}{', unanswered ' + str(int(np.isnan(a).sum())) if np.isnan(a).any() else ''})")


def main() -> None:
    t0 = time.time()
    world = SimWorld()
    try:
        ious = map_iou(world)
        total, navigable, px_err, depth_err = candidate_checks(world)
        p2w = pixel_errors(world)
        box_err, apt_err, bounds = free_space_errors(world)
        obj_err = object_errors(world)
    finally:
        world.close()
    print(f"perception quality against simulator ground truth ({time.strftime('%Y-%m-%d')}, {platform.machine()}, "
          f"Python {platform.python_version()}; {time.time() - t0:.0f} s)")
    print("map IoU (navigable vs truly navigable, explored area):")
    for scene_id, iou, area in ious:
        print(f"  {scene_id}: {iou:.3f} over {area:.1f} m2")
    print(f"  min {min(i for _, i, _ in ious):.3f}, mean {np.mean([i for _, i, _ in ious]):.3f} (target >= 0.9)")
    print(f"candidates: {total} in {len(CANDIDATE_SCENES) * 12} decisions, {navigable} on truly navigable floor")
    print(f"  re-projection error to where the renderer shows the point: {describe(px_err, 'px')} (target <= 2 px)")
    print(f"  depth at the pixel vs the candidate: {describe(depth_err, '% of distance')}")
    print(f"pixel_to_world at 3 m: {describe([1000 * e for e in p2w], 'mm')} (target <= 30 mm)")
    print(f"measure free space, 6 x 4 m box, ahead/left/right: {describe(box_err, '%')} (target <= 5 %)")
    print(f"measure free space, 4 apartments x 8 directions: {describe(apt_err, '%')}; "
          f"ended by {', '.join(f'{b} {bounds.count(b)}' for b in sorted(set(bounds)))}")
    worst = sorted(np.abs(np.asarray(apt_err, float)))
    print(f"  within 5 %: {sum(e <= 5 for e in worst)} of {len(worst)}")
    print("measure object by label, a fridge from 4 places x 2 headings, against")
    print(f"  its footprint along the answer's bearing: {describe(obj_err['along'], '%')} (target <= 5 %)")
    print(f"  the centre of its front face: {describe(obj_err['front'], '%')}")
    print(f"  the nearest point of its footprint: {describe(obj_err['nearest'], '%')}")
    a = np.abs(np.asarray(obj_err["apartments"], float))
    print(f"measure object by label, every object seen in 3 apartments x 12 views, along its bearing: "
          f"{describe(obj_err['apartments'], '%')}; within 5 %: {int((a <= 5).sum())} of {len(a)}")


if __name__ == "__main__":
    main()

"""Perception cost per frame, next to a straightforward per-pixel Python loop in the same run.

    .venv/bin/python benchmarks/perception.py

Pinned to one core. `perceive` = map update + candidates + projection (no image encoding), on
640x480 simulator frames along a walk through `apt1-000005`. The baseline integrates the same frames
with the same algorithm written as plain Python loops over pixels and cells. `measure` by label is
what the skill runs after the frame arrives: the detector (the simulator stand-in, asked for that
label) and the answer, timed on every frame with an object in view, asking for its largest object;
its baseline is the previous detector (one full-image mask per object, every object measured).
Targets (issue #4): perceive <= 15 ms, measure and pixel_to_world <= 5 ms.
"""

from __future__ import annotations

import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.perception.candidates import CandidateConfig, candidates_from_map  # noqa: E402
from agentvln.services.perception.detect import STRUCTURE, SimInstanceDetector, measure_mask  # noqa: E402
from agentvln.services.perception.measure import answer_free_space, answer_object, answer_pixel  # noqa: E402
from agentvln.services.perception.occupancy import OccupancyMap  # noqa: E402
from agentvln.services.perception.pixel import pixel_to_world  # noqa: E402
from agentvln.services.sim.world import SimWorld  # noqa: E402
from agentvln.shared.messages import RGBDFrame  # noqa: E402


def frames_along_a_walk(n: int) -> tuple[list[RGBDFrame], dict[int, str]]:
    world = SimWorld()
    world.load("apt1-000005")
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(n):
        frames.append(world.observe(instances=True))
        if rng.random() < 0.5:
            world.act("forward", 0.25)
        else:
            world.act("turn", math.radians(30 if rng.random() < 0.5 else -30))
    categories = world.scene.instance_categories()
    world.close()
    return frames, categories


def detect_full_masks(frame: RGBDFrame, categories: dict[int, str], min_pixels: int = 60) -> list:
    """The previous detector: a mask over the whole image for every object, all of them measured."""
    ids, counts = np.unique(frame.instance, return_counts=True)
    out = []
    for inst, count in zip(ids.tolist(), counts.tolist(), strict=True):
        label = categories.get(inst)
        if inst == 0 or label is None or label in STRUCTURE or count < min_pixels:
            continue
        out.append(measure_mask(frame, frame.instance == inst, label, inst, "baseline"))
    return out


def integrate_loop(omap: OccupancyMap, frame: RGBDFrame) -> None:
    """The same update as OccupancyMap.integrate, one pixel and one cell at a time."""
    c, k = omap.config, frame.intrinsics
    r = frame.pose.rotation.tolist()
    t = list(frame.pose.position)
    floor = t[2] - c.camera_height
    heading = math.atan2(r[1][2], r[0][2])
    half_fov = math.atan((k.width / 2) / k.fx)
    bins = max(32, int(k.width / c.stride))
    reach, nearest = [0.0] * bins, [math.inf] * bins
    free, occupied = set(), set()
    points = []
    for v in range(0, k.height, c.stride):
        for u in range(0, k.width, c.stride):
            d = float(frame.depth[v, u])
            if not (0.05 <= d <= c.max_range) or d != d:
                continue
            xc, yc = (u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d
            p = [r[i][0] * xc + r[i][1] * yc + r[i][2] * d + t[i] for i in range(3)]
            h = p[2] - floor
            obstacle = c.obstacle_band[0] <= h <= c.obstacle_band[1]
            if abs(h) >= c.floor_band and not obstacle:
                continue
            points.append(p)
            dx, dy = p[0] - t[0], p[1] - t[1]
            b = (math.atan2(dy, dx) - heading + math.pi) % (2 * math.pi) - math.pi
            i = min(max(int((b + half_fov) / (2 * half_fov) * bins), 0), bins - 1)
            dist = math.hypot(dx, dy)
            if obstacle:
                nearest[i] = min(nearest[i], dist)
                occupied.add(omap.cell(p[0], p[1]))
            else:
                reach[i] = max(reach[i], dist)
                free.add(omap.cell(p[0], p[1]))
    if not points:
        return
    omap._ensure(np.array([p[0] for p in points] + [t[0]]), np.array([p[1] for p in points] + [t[1]]))
    reach = [nearest[i] - c.resolution if nearest[i] < math.inf else reach[i] for i in range(bins)]
    top = max(reach)
    res = c.resolution
    y = t[1] - top
    while y <= t[1] + top:
        x = t[0] - top
        while x <= t[0] + top:
            dx, dy = x - t[0], y - t[1]
            b = (math.atan2(dy, dx) - heading + math.pi) % (2 * math.pi) - math.pi
            if abs(b) <= half_fov:
                i = min(max(int((b + half_fov) / (2 * half_fov) * bins), 0), bins - 1)
                if math.hypot(dx, dy) <= reach[i]:
                    free.add(omap.cell(x, y))
            x += res
        y += res
    h, w = omap.shape
    for cell in free - occupied:
        rr, cc = int(cell[0]), int(cell[1])
        if 0 <= rr < h and 0 <= cc < w:
            omap.logodds[rr, cc] = max(-c.l_clamp, omap.logodds[rr, cc] + c.l_free)
    for cell in occupied:
        rr, cc = int(cell[0]), int(cell[1])
        if 0 <= rr < h and 0 <= cc < w:
            omap.logodds[rr, cc] = min(c.l_clamp, omap.logodds[rr, cc] + c.l_occupied)


def median_ms(samples: list[float]) -> float:
    return float(np.median(samples) * 1e3)


def main() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    frames, categories = frames_along_a_walk(60)
    omap, config = OccupancyMap(), CandidateConfig()
    perceive, integrate, counts = [], [], []
    for i, frame in enumerate(frames):
        t0 = time.perf_counter()
        omap.integrate(frame)
        t1 = time.perf_counter()
        found = candidates_from_map(omap, frame, config)
        t2 = time.perf_counter()
        if i >= 5:
            integrate.append(t1 - t0)
            perceive.append(t2 - t0)
            counts.append(len(found))
    loop_map = OccupancyMap()
    loop = []
    for frame in frames[5:8]:
        t0 = time.perf_counter()
        integrate_loop(loop_map, frame)
        loop.append(time.perf_counter() - t0)
    frame = frames[-1]
    p2w, pix, free = [], [], []
    for k in range(200):
        u, v = 20 + (k * 7) % 600, 250 + (k * 3) % 220
        t0 = time.perf_counter()
        pixel_to_world(frame, u, v)
        t1 = time.perf_counter()
        answer_pixel(frame, (u, v))
        t2 = time.perf_counter()
        answer_free_space(omap, frame.pose.position[0], frame.pose.position[1], 0.3, "ahead")
        t3 = time.perf_counter()
        p2w.append(t1 - t0)
        pix.append(t2 - t1)
        free.append(t3 - t2)
    detector = SimInstanceDetector()
    by_label, by_label_old, detect_all, absent, in_view = [], [], [], [], 0
    for frame in frames:
        found = detector.detect(frame, categories)
        if not found:
            continue
        in_view += 1
        label = max(found, key=lambda d: d.pixels).label  # the costliest object to measure
        for _ in range(5):
            t0 = time.perf_counter()
            answer_object(detector.detect(frame, categories, labels=[label]), label)
            t1 = time.perf_counter()
            answer_object(detect_full_masks(frame, categories), label)
            t2 = time.perf_counter()
            detector.detect(frame, categories)
            t3 = time.perf_counter()
            answer_object(detector.detect(frame, categories, labels=["dragon"]), "dragon")
            t4 = time.perf_counter()
            by_label.append(t1 - t0)
            by_label_old.append(t2 - t1)
            detect_all.append(t3 - t2)
            absent.append(t4 - t3)
    machine = f"{platform.machine()}, pinned to 1 of {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"perception per 640x480 frame ({machine}; {len(perceive)} frames, map {omap.shape[0]}x{omap.shape[1]} cells)")
    if hasattr(os, "getloadavg"):  # other processes on a shared machine slow every row alike
        print("load average over the last 1 / 5 / 15 minutes: " + " / ".join(f"{v:.1f}" for v in os.getloadavg()))
    print(f"perceive (map update + candidates + projection) {median_ms(perceive):7.2f} ms (target <= 15), "
          f"mean {np.mean(counts):.1f} candidates")
    print(f"  of which the map update                     {median_ms(integrate):7.2f} ms")
    print(f"  per-pixel Python loop map update (baseline) {median_ms(loop):7.1f} ms -> "
          f"x{median_ms(loop) / median_ms(integrate):.0f} slower")
    print(f"pixel_to_world                               {median_ms(p2w):7.3f} ms (target <= 5)")
    print(f"measure: pixel distance                      {median_ms(pix):7.3f} ms (target <= 5)")
    print(f"measure: free space ahead                    {median_ms(free):7.3f} ms (target <= 5)")
    print(f"measure: object by label (detect + answer)    {median_ms(by_label):7.2f} ms (target <= 5), "
          f"p90 {float(np.percentile(by_label, 90)) * 1e3:.2f} ms, max {max(by_label) * 1e3:.2f} ms "
          f"({in_view} frames with objects, largest object asked)")
    print(f"  previous detector (full-image mask per object) {median_ms(by_label_old):5.2f} ms -> "
          f"x{median_ms(by_label_old) / median_ms(by_label):.1f} slower")
    print(f"measure: a label not in view                 {median_ms(absent):7.3f} ms")
    print(f"detect: every object in view                 {median_ms(detect_all):7.2f} ms")


if __name__ == "__main__":
    main()

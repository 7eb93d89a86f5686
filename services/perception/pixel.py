"""Pixel -> world (equations 6-7) with robust depth, and the official ray-to-floor fallback."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from agentvln.shared.geometry import backproject_to_camera, camera_to_world, floor_distance_and_bearing, pixel_rays
from agentvln.shared.messages import DEFAULT_GEOMETRY, RGBDFrame


class PixelOutOfImage(ValueError):
    pass


@dataclass(frozen=True)
class PixelPoint:
    u: float
    v: float
    camera: tuple[float, float, float]
    world: tuple[float, float, float]
    depth: float
    method: Literal["depth", "floor_ray"]
    distance: float  # on the floor plane, from the camera
    bearing: float  # radians, left positive


def robust_depth(depth: np.ndarray, u: float, v: float, radius: int = 3) -> float | None:
    """Median of the valid depths in a (2r+1)^2 patch, or None when the patch has none."""
    iu, iv = int(round(u)), int(round(v))
    patch = depth[max(iv - radius, 0):iv + radius + 1, max(iu - radius, 0):iu + radius + 1]
    valid = patch[np.isfinite(patch) & (patch > 0)]
    return float(np.median(valid)) if len(valid) else None


def pixel_to_world(frame: RGBDFrame, u: float, v: float, *, radius: int = 3, floor_z: float | None = None,
                   camera_height: float = DEFAULT_GEOMETRY.camera_height) -> PixelPoint:
    """Back-project (u, v) with the patch depth; with no depth there, intersect the ray with the floor."""
    k = frame.intrinsics
    if not (math.isfinite(u) and math.isfinite(v)) or not (-0.5 <= u < k.width - 0.5 and -0.5 <= v < k.height - 0.5):
        raise PixelOutOfImage(f"pixel ({u}, {v}) is outside the {k.width}x{k.height} image")
    d = robust_depth(frame.depth, u, v, radius)
    if d is not None:
        pc = backproject_to_camera(k, np.array(u), np.array(v), np.array(d))
        method: Literal["depth", "floor_ray"] = "depth"
    else:
        floor = floor_z if floor_z is not None else frame.pose.position[2] - camera_height
        ray_c = pixel_rays(k, np.array(u), np.array(v))
        ray_w = frame.pose.rotation @ ray_c
        if ray_w[2] >= -1e-6:
            raise PixelOutOfImage(f"pixel ({u}, {v}) has no depth and looks above the horizon")
        t = (floor - frame.pose.position[2]) / ray_w[2]
        t = min(t, 20.0)
        pc = ray_c * t  # depth along the optical axis is the ray's z times t
        d = float(pc[2])
        method = "floor_ray"
    pw = camera_to_world(frame.pose, pc)
    distance, bearing = floor_distance_and_bearing(frame.pose, pw)
    return PixelPoint(u=u, v=v, camera=tuple(float(c) for c in pc), world=tuple(float(c) for c in pw),  # type: ignore[arg-type]
                      depth=float(d), method=method, distance=distance, bearing=bearing)

"""Camera geometry: the paper's equations 3-7, vectorised for whole depth images.

Camera frame: x right, y down, z forward (pinhole). ``pose`` is camera -> world, so
``P_w = R (d K^-1 p) + t`` (equations 3, 6, 7) and ``s p = K R^T (P_w - t)`` (equation 4).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agentvln.shared.messages import CameraIntrinsics, Pose

# The optical frame seen from a floor robot's base (x forward, y left, z up):
# camera x = -base y, camera y = -base z, camera z = base x.
_BASE_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_pose(base: Pose, height: float, tilt: float = 0.0) -> Pose:
    """Camera (optical) pose for a camera ``height`` metres above a floor-robot base.

    ``tilt`` is the pitch in radians, positive looking down.
    """
    c, s = math.cos(tilt), math.sin(tilt)
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about base y; +tilt looks down
    mount = Pose.from_rotation(pitch @ _BASE_FROM_OPTICAL, (0.0, 0.0, height))
    return base.compose(mount)


def pixel_rays(intrinsics: CameraIntrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """K^-1 [u, v, 1]: camera-frame rays with unit z, shape (..., 3)."""
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def backproject_to_camera(intrinsics: CameraIntrinsics, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Equation 6: P_c = d K^-1 [u, v, 1] (depth along the optical axis)."""
    return pixel_rays(intrinsics, u, v) * np.asarray(depth, dtype=float)[..., None]


def camera_to_world(pose: Pose, points_camera: np.ndarray) -> np.ndarray:
    """Equation 7: P_w = R P_c + t."""
    return pose.transform_points(points_camera)


def backproject_to_world(
    intrinsics: CameraIntrinsics, pose: Pose, u: np.ndarray, v: np.ndarray, depth: np.ndarray
) -> np.ndarray:
    """Equation 3: P_w = R (d K^-1 p) + t for pixels with depth."""
    return camera_to_world(pose, backproject_to_camera(intrinsics, u, v, depth))


def depth_to_world_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, pose: Pose, *, stride: int = 1,
    min_depth: float = 1e-3, max_depth: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a whole depth image. Returns (N x 3 world points, N x 2 integer pixels (u, v)).

    Pixels with no reading (0, NaN, inf) or outside [min_depth, max_depth] are dropped;
    ``stride`` subsamples rows and columns.
    """
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth is {depth.shape}; intrinsics say {(intrinsics.height, intrinsics.width)}")
    d = depth[::stride, ::stride]
    vs, us = np.mgrid[0:intrinsics.height:stride, 0:intrinsics.width:stride]
    valid = np.isfinite(d) & (d >= min_depth) & (d <= max_depth)
    u, v, dv = us[valid], vs[valid], d[valid].astype(float)
    points = backproject_to_world(intrinsics, pose, u, v, dv)
    return points, np.stack([u, v], axis=-1)


@dataclass(frozen=True)
class Projection:
    """Equation 4 for N world points: pixels, the depth scale s, and visibility flags."""

    pixels: np.ndarray  # (N, 2) float (u, v); meaningless where not in_front
    depth: np.ndarray  # (N,) s, the z of each point in the camera frame
    in_front: np.ndarray  # (N,) bool, z > near
    in_image: np.ndarray  # (N,) bool, in front and inside the image bounds

    @property
    def visible(self) -> np.ndarray:
        return self.in_image


def project_to_image(
    intrinsics: CameraIntrinsics, pose: Pose, points_world: np.ndarray, *, near: float = 1e-3
) -> Projection:
    """Equation 4: s [u, v, 1]^T = K R^T (P_w - t)."""
    pw = np.atleast_2d(np.asarray(points_world, dtype=float))
    pc = (pw - pose.translation) @ pose.rotation  # == R^T (P_w - t) for row vectors
    z = pc[:, 2]
    in_front = z > near
    safe_z = np.where(in_front, z, 1.0)
    u = intrinsics.fx * pc[:, 0] / safe_z + intrinsics.cx
    v = intrinsics.fy * pc[:, 1] / safe_z + intrinsics.cy
    # Pixel (i, j) covers [i - 0.5, i + 0.5); the image spans [-0.5, W - 0.5).
    in_image = in_front & (u >= -0.5) & (u < intrinsics.width - 0.5) & (v >= -0.5) & (v < intrinsics.height - 0.5)
    return Projection(pixels=np.stack([u, v], axis=-1), depth=z, in_front=in_front, in_image=in_image)


def floor_distance_and_bearing(camera: Pose, point_world: np.ndarray) -> tuple[float, float]:
    """Distance on the floor plane from the camera to a point, and its bearing (left positive)."""
    forward = camera.rotation[:, 2]
    heading = math.atan2(forward[1], forward[0])
    dx, dy = float(point_world[0] - camera.position[0]), float(point_world[1] - camera.position[1])
    bearing = math.atan2(dy, dx) - heading
    return math.hypot(dx, dy), math.atan2(math.sin(bearing), math.cos(bearing))


def path_length(points: Sequence[tuple[float, float]]) -> float:
    """Length of a 2D polyline, metres."""
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(points, points[1:], strict=False)))


def subdivide(points: Sequence[tuple[float, float]], spacing: float,
              tolerance: float = 0.0) -> list[tuple[float, float]]:
    """Every vertex kept, points added so no two consecutive ones are over ``spacing`` apart.

    ``tolerance`` absorbs floating-point noise in segments that are whole multiples of ``spacing``.
    """
    out = list(points[:1])
    for a, b in zip(points, points[1:], strict=False):
        n = max(1, int(math.ceil(math.dist(a, b) / spacing - tolerance)))
        out += [(a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n) for k in range(1, n + 1)]
    return out


"""The robot's pose over time: odometry, corrected by map localization, looked up at a frame's stamp.

A camera frame and the pose it was taken from arrive on different topics at different rates, so
the body keeps a short history of odometry and interpolates it at each frame's capture stamp
(linear in translation, slerp in rotation). A frame with no odometry around its stamp gets no
pose and is not published: a frame paired with the wrong pose corrupts the map for good.

RTAB-Map's localization pose (map frame, at loop closures) is applied as TF's map -> odom does:
the correction map_T_odom = map_T_base(t) * inverse(odom_T_base(t)) at the localization's stamp,
then every odometry pose is premultiplied by it.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StampedPose:
    stamp_ns: int
    transform: np.ndarray  # 4x4 child (base) -> parent (odom or map)
    v: float = 0.0  # forward velocity, m/s, from odometry twist
    omega: float = 0.0  # yaw rate, rad/s


def _quaternion(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (Shepperd's method: stable for every rotation)."""
    m = r
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q_arr = np.array(q)
    return q_arr / np.linalg.norm(q_arr)


def _matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def interpolate(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """The pose a fraction ``f`` of the way from ``a`` to ``b`` (both 4x4)."""
    qa, qb = _quaternion(a[:3, :3]), _quaternion(b[:3, :3])
    dot = float(qa @ qb)
    if dot < 0:  # the short way round
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + f * (qb - qa)
    else:
        theta = math.acos(min(1.0, dot))
        q = (math.sin((1 - f) * theta) * qa + math.sin(f * theta) * qb) / math.sin(theta)
    out = np.eye(4)
    out[:3, :3] = _matrix(q / np.linalg.norm(q))
    out[:3, 3] = a[:3, 3] + f * (b[:3, 3] - a[:3, 3])
    return out


def yaw_of(transform: np.ndarray) -> float:
    """Heading of the child's x axis in the parent's x/y plane."""
    return math.atan2(transform[1, 0], transform[0, 0])


class PoseHistory:
    """Odometry of the last ``keep_s`` seconds, map-corrected, queried by stamp. Thread-safe (zenoh callbacks)."""

    def __init__(self, keep_s: float = 5.0, tolerance_s: float = 0.15) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self.tolerance_ns = int(tolerance_s * 1e9)
        self._stamps: deque[int] = deque()
        self._poses: deque[StampedPose] = deque()
        self._correction = np.eye(4)  # map_T_odom
        self._lock = threading.Lock()

    def add_odometry(self, pose: StampedPose) -> None:
        with self._lock:
            if self._stamps and pose.stamp_ns <= self._stamps[-1]:
                if pose.stamp_ns < self._stamps[-1] - self.keep_ns:  # the source restarted its clock
                    self._stamps.clear()
                    self._poses.clear()
                else:
                    return  # out of order or duplicate: keep the history monotonic
            self._stamps.append(pose.stamp_ns)
            self._poses.append(pose)
            while self._stamps and self._stamps[0] < pose.stamp_ns - self.keep_ns:
                self._stamps.popleft()
                self._poses.popleft()

    def add_localization(self, stamp_ns: int, map_t_base: np.ndarray) -> bool:
        """Re-anchor odometry on a map pose; False when odometry does not cover its stamp."""
        odom = self._odom_at(stamp_ns)
        if odom is None:
            return False
        with self._lock:
            self._correction = map_t_base @ np.linalg.inv(odom)
        return True

    def _odom_at(self, stamp_ns: int) -> np.ndarray | None:
        with self._lock:
            if not self._stamps:
                return None
            i = bisect.bisect_left(self._stamps, stamp_ns)
            if i < len(self._stamps) and self._stamps[i] == stamp_ns:
                return self._poses[i].transform
            if i == 0:
                first = self._poses[0]
                return first.transform if first.stamp_ns - stamp_ns <= self.tolerance_ns else None
            if i == len(self._stamps):
                last = self._poses[-1]
                return last.transform if stamp_ns - last.stamp_ns <= self.tolerance_ns else None
            before, after = self._poses[i - 1], self._poses[i]
            if after.stamp_ns - before.stamp_ns > 2 * self.tolerance_ns:
                return None  # a gap in odometry: no honest pose in it
            f = (stamp_ns - before.stamp_ns) / (after.stamp_ns - before.stamp_ns)
            return interpolate(before.transform, after.transform, f)

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """Base -> world (map) at ``stamp_ns``, or None when odometry does not cover it."""
        odom = self._odom_at(stamp_ns)
        if odom is None:
            return None
        with self._lock:
            return self._correction @ odom

    def latest(self) -> StampedPose | None:
        """The newest odometry sample, map-corrected."""
        with self._lock:
            if not self._poses:
                return None
            last = self._poses[-1]
            return StampedPose(last.stamp_ns, self._correction @ last.transform, last.v, last.omega)

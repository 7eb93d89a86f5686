"""Following a planned path: primitives for discrete bodies, regulated pure pursuit for velocity bodies."""

from __future__ import annotations

import math
from dataclasses import dataclass


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class VertexFollower:
    """Follows a path vertex by vertex with primitives, never cutting a corner.

    It faces the next vertex (within half a turn step), then steps forward, shortening the last step
    so that it lands on the vertex; each planned segment is clear of obstacles, so following them
    exactly is collision-free.
    """

    def __init__(self, path: list[tuple[float, float]], forward_step: float, turn_step: float,
                 reach: float = 0.05) -> None:
        self.path = path
        self.forward_step = forward_step
        self.turn_step = turn_step
        self.reach = reach
        self.index = 0

    def target(self, x: float, y: float) -> tuple[float, float]:
        while self.index < len(self.path) - 1 and math.dist(self.path[self.index], (x, y)) <= self.reach:
            self.index += 1
        return self.path[self.index]

    def next(self, x: float, y: float, yaw: float) -> tuple[str, float]:
        """('turn', radians) or ('forward', metres)."""
        target = self.target(x, y)
        error = _wrap(math.atan2(target[1] - y, target[0] - x) - yaw)
        if abs(error) > self.turn_step / 2:
            return "turn", math.copysign(self.turn_step, error)
        return "forward", min(self.forward_step, max(math.dist(target, (x, y)), 0.02))


@dataclass
class PurePursuit:
    """Regulated pure pursuit toward the path's vertices, within velocity and acceleration limits.

    The pursued point is the next vertex (switching within ``reach``), so corners are cut by at most
    about ``reach``; speed is regulated down by the curvature and before sharp corners, and the
    body turns in place when the vertex is far off its heading.
    """

    path: list[tuple[float, float]]
    max_v: float = 0.4
    max_omega: float = 1.0
    max_accel: float = 0.5
    max_alpha: float = 2.0  # rad/s^2
    reach: float = 0.1
    rotate_in_place: float = math.radians(45)
    slow_radius: float = 0.5
    v: float = 0.0
    omega: float = 0.0
    index: int = 0

    def _target(self, x: float, y: float) -> tuple[float, float]:
        while self.index < len(self.path) - 1 and math.dist(self.path[self.index], (x, y)) <= self.reach:
            self.index += 1
        return self.path[self.index]

    def _corner(self) -> float:
        """The turn (radians) the path makes at the vertex being pursued (0 at the goal)."""
        if self.index == 0 or self.index >= len(self.path) - 1:
            return math.pi if self.index >= len(self.path) - 1 else 0.0
        a, b, c = self.path[self.index - 1], self.path[self.index], self.path[self.index + 1]
        return abs(_wrap(math.atan2(c[1] - b[1], c[0] - b[0]) - math.atan2(b[1] - a[1], b[0] - a[0])))

    def command(self, x: float, y: float, yaw: float, dt: float) -> tuple[float, float]:
        target = self._target(x, y)
        alpha = _wrap(math.atan2(target[1] - y, target[0] - x) - yaw)
        to_vertex = math.dist(target, (x, y))
        if abs(alpha) > self.rotate_in_place:
            v_goal, w_goal = 0.0, math.copysign(self.max_omega, alpha)
        else:
            lookahead = max(to_vertex, 0.2)
            curvature = 2 * math.sin(alpha) / lookahead
            v_goal = self.max_v / (1 + abs(curvature))  # regulated: slower in curves
            if self._corner() > math.radians(30):
                v_goal *= min(1.0, to_vertex / self.slow_radius)  # and before sharp corners and the goal
            w_goal = max(-self.max_omega, min(self.max_omega, max(v_goal, 0.1) * curvature))
        self.v += max(-self.max_accel * dt, min(self.max_accel * dt, v_goal - self.v))
        self.omega += max(-self.max_alpha * dt, min(self.max_alpha * dt, w_goal - self.omega))
        return self.v, self.omega

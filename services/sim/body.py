"""The simulated body: a disc that moves by primitives or velocity commands and never passes through anything.

Primitives (the official action space): forward 0.25 m, turn 15 degrees. A forward move advances
in small sub-steps and stops at the last collision-free one, so a blocked move is reported and the
disc keeps its clearance. Optional actuation noise is the official "symmetric_uniform_relative_v1"
scheme: each primitive's amount is scaled by s = 1 + f (2U - 1), U drawn deterministically from
SHA-256 over (seed, scene, task, step, action).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

from agentvln.services.sim.navigation import NavGrid

NOISE_SCHEME = "symmetric_uniform_relative_v1"


def noise_scale(factor: float, seed: int, scene: str, task: str, step: int, action: str) -> float:
    """The official relative actuation-noise scale (1.0 when ``factor`` is 0)."""
    if not 0.0 <= factor < 1.0:
        raise ValueError(f"noise factor must be in [0, 1), got {factor}")
    if factor == 0.0:
        return 1.0
    digest = hashlib.sha256(f"{seed}\0{scene}\0{task}\0{step}\0{action}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / (2**64 - 1)
    return 1.0 + factor * (2.0 * u - 1.0)


@dataclass
class MoveResult:
    moved: float  # metres actually travelled
    turned: float  # radians actually turned
    collided: bool


@dataclass
class Body:
    """Pose (x, y, yaw) of a disc on a scene's floor, with exact collision."""

    grid: NavGrid
    x: float
    y: float
    yaw: float
    substep: float = 0.02
    sliding: bool = False  # a blocked move continues along the obstacle (habitat-sim's allow_sliding)
    trajectory: list[tuple[float, float]] = field(default_factory=list)
    collisions: int = 0

    def __post_init__(self) -> None:
        if not self.grid.fits(self.x, self.y):
            raise ValueError(f"({self.x:.2f}, {self.y:.2f}) is not a free spot for the agent")
        self.yaw = _wrap(self.yaw)
        self.trajectory = [(self.x, self.y)]

    @property
    def radius(self) -> float:
        return self.grid.radius

    def forward(self, distance: float) -> MoveResult:
        """Move along the heading (negative: backwards); stop before touching anything."""
        if not math.isfinite(distance):
            raise ValueError("distance must be finite")
        moved, collided = self._advance(distance)
        self._record(collided)
        return MoveResult(moved=moved, turned=0.0, collided=collided)

    def turn(self, angle: float) -> MoveResult:
        """Turn in place (positive: left); a disc turning in place never collides."""
        if not math.isfinite(angle):
            raise ValueError("angle must be finite")
        self.yaw = _wrap(self.yaw + angle)
        return MoveResult(moved=0.0, turned=angle, collided=False)

    def drive(self, v: float, omega: float, dt: float) -> MoveResult:
        """Integrate a velocity command for ``dt`` seconds, as an arc of small turn-then-move pieces."""
        if not all(math.isfinite(a) for a in (v, omega, dt)) or dt < 0:
            raise ValueError("velocity and dt must be finite, dt >= 0")
        pieces = max(1, int(math.ceil(abs(v * dt) / self.substep)))
        moved, collided = 0.0, False
        for _ in range(pieces):
            self.yaw = _wrap(self.yaw + omega * dt / pieces)
            step, collided = self._advance(v * dt / pieces)
            moved += step
            if collided:
                break
        self._record(collided)
        return MoveResult(moved=moved, turned=omega * dt, collided=collided)

    def _advance(self, distance: float) -> tuple[float, bool]:
        """Sub-steps along the heading up to the last free one: (metres moved, blocked)."""
        steps = max(1, int(math.ceil(abs(distance) / self.substep)))
        dx, dy = math.cos(self.yaw) * distance / steps, math.sin(self.yaw) * distance / steps
        moved, blocked = 0.0, False
        for i in range(steps):
            nx, ny = self.x + dx, self.y + dy
            if not self.grid.fits(nx, ny):
                if not self.sliding:
                    return i * abs(distance) / steps, True
                blocked = True
                # slide: keep the component of the sub-step that stays free (along a wall or an edge)
                options = sorted(((self.x + dx, self.y), (self.x, self.y + dy)), key=lambda p: -max(
                    abs(p[0] - self.x), abs(p[1] - self.y)))
                slid = next((p for p in options if (p[0], p[1]) != (self.x, self.y) and self.grid.fits(*p)), None)
                if slid is None:
                    return moved, True
                nx, ny = slid
            moved += math.hypot(nx - self.x, ny - self.y)
            self.x, self.y = nx, ny
        return moved, blocked

    def _record(self, collided: bool) -> None:
        self.collisions += int(collided)
        if self.trajectory[-1] != (self.x, self.y):
            self.trajectory.append((self.x, self.y))

    def path_length(self) -> float:
        pts = self.trajectory
        return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:], strict=False)))


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))

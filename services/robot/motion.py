"""Velocity commands to a real base, with the safety a real robot needs on the body itself.

Everything that moves the robot goes through one ``VelocityGate``: it clamps speed and turn rate,
limits acceleration toward the requested command, zeroes velocity when commands stop arriving
(deadman), refuses and zeroes while the e-stop is latched, and sends zero several times on every
stop (one lost UDP datagram must not leave a quadruped walking). These checks live here, not in
the planner, because the planner may be on another machine and the network may fail.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

Send = Callable[[float, float], None]


@dataclass(frozen=True)
class Limits:
    max_v: float
    max_omega: float
    max_accel: float
    max_alpha: float
    deadman_s: float
    control_hz: float
    stop_repeats: int = 5


def _clamp(value: float, bound: float) -> float:
    return max(-bound, min(bound, value))


def _toward(current: float, target: float, step: float) -> float:
    return current + _clamp(target - current, step)


class VelocityGate:
    """The one path from a velocity request to the wire (``send``), ticked at ``control_hz``."""

    def __init__(self, limits: Limits, send: Send, clock: Callable[[], float] = time.monotonic) -> None:
        self.limits = limits
        self._send = send
        self._clock = clock
        self.target = (0.0, 0.0)
        self.output = (0.0, 0.0)
        self._commanded_at = -math.inf
        self.estop = False
        self._zeros_left = 0

    def command(self, v: float, omega: float) -> tuple[float, float, bool]:
        """Request (v, omega); returns the clamped request and whether it was clamped. Refused under e-stop."""
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise ValueError("velocity must be finite")
        if self.estop:
            raise PermissionError("the e-stop is engaged")
        cv, co = _clamp(v, self.limits.max_v), _clamp(omega, self.limits.max_omega)
        self.target = (cv, co)
        self._commanded_at = self._clock()
        return cv, co, (cv, co) != (v, omega)

    def stop(self) -> None:
        """Zero now (no ramp) and repeat the zero ``stop_repeats`` times."""
        moving = self.output != (0.0, 0.0) or self.target != (0.0, 0.0)
        self.target = self.output = (0.0, 0.0)
        self._commanded_at = -math.inf
        self._zeros_left = self.limits.stop_repeats
        if moving:
            log.info("stop")
        self._send(0.0, 0.0)
        self._zeros_left -= 1

    def set_estop(self, engaged: bool) -> None:
        self.estop = engaged
        if engaged:
            self.stop()

    def tick(self) -> tuple[float, float]:
        """One control period: deadman, acceleration limits, then send. Returns what was sent (or held)."""
        if self.estop or (self.target != (0.0, 0.0) and self._clock() - self._commanded_at > self.limits.deadman_s):
            if self.target != (0.0, 0.0) or self.output != (0.0, 0.0):
                log.warning("deadman: no velocity command for %.2f s, stopping", self.limits.deadman_s)
                self.stop()
                return self.output
        dt = 1.0 / self.limits.control_hz
        v = _toward(self.output[0], self.target[0], self.limits.max_accel * dt)
        omega = _toward(self.output[1], self.target[1], self.limits.max_alpha * dt)
        self.output = (v, omega)
        if self.output != (0.0, 0.0):
            self._send(v, omega)
            self._zeros_left = self.limits.stop_repeats
        elif self._zeros_left > 0:
            self._send(0.0, 0.0)
            self._zeros_left -= 1
        return self.output

    async def run(self) -> None:
        """Tick until cancelled; always ends with a stop."""
        period = 1.0 / self.limits.control_hz
        try:
            while True:
                self.tick()
                await asyncio.sleep(period)
        finally:
            self.stop()
            for _ in range(self.limits.stop_repeats - 1):
                self._send(0.0, 0.0)


@dataclass(frozen=True)
class PrimitiveResult:
    moved: float  # metres along the start heading
    turned: float  # radians, left positive
    collided: bool  # the primitive did not complete: something held the robot back


def wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


async def run_primitive(gate: VelocityGate, pose: Callable[[], tuple[float, float, float] | None],
                        forward: float = 0.0, turn: float = 0.0, speed: float = 0.25, turn_rate: float = 0.6,
                        tolerance: tuple[float, float] = (0.02, math.radians(2.0)),
                        stop: Callable[[], bool] | None = None) -> PrimitiveResult:
    """Drive ``forward`` metres or turn ``turn`` radians closed-loop on odometry (one of them non-zero).

    Slows down proportionally near the end so it does not overshoot; gives up after three times the
    nominal duration plus a second and reports the shortfall as ``collided`` (on a robot without a
    bumper, "did not get there" is the honest signal). ``pose`` returns (x, y, yaw) or None. ``stop``
    (the call cancelled, or its caller gone) ends it early, reported like a shortfall.
    """
    start = pose()
    if start is None:
        raise LookupError("no odometry: the robot's pose is unknown")
    if (forward == 0.0) == (turn == 0.0):
        raise ValueError("a primitive either moves forward or turns")
    x0, y0, yaw0 = start
    nominal = abs(forward) / speed + abs(turn) / turn_rate
    deadline = time.monotonic() + 3 * nominal + 1.0
    period = 1.0 / gate.limits.control_hz
    moved = turned = 0.0
    done = False
    try:
        while time.monotonic() < deadline and not (stop is not None and stop()):
            now = pose()
            if now is not None:
                x, y, yaw = now
                moved = (x - x0) * math.cos(yaw0) + (y - y0) * math.sin(yaw0)
                turned = wrap(yaw - yaw0)
            remaining_d, remaining_a = forward - moved, wrap(turn - turned)
            if (abs(remaining_d) <= tolerance[0]) if forward else (abs(remaining_a) <= tolerance[1]):
                done = True
                break
            v = math.copysign(min(speed, max(0.05, 1.5 * abs(remaining_d))), remaining_d) if forward else 0.0
            omega = math.copysign(min(turn_rate, max(0.15, 2.0 * abs(remaining_a))), remaining_a) if turn else 0.0
            gate.command(v, omega)
            await asyncio.sleep(period)
    finally:
        gate.stop()
    return PrimitiveResult(moved=moved, turned=turned, collided=not done)

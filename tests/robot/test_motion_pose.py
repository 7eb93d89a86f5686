"""The robot body's safety gate, its pose history and its camera extrinsic, without processes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agentvln.services.robot.camera import FramePairer, clean_depth
from agentvln.services.robot.motion import Limits, VelocityGate
from agentvln.services.robot.pose import PoseHistory, StampedPose, interpolate, yaw_of
from agentvln.services.robot.settings import RobotSettings
from agentvln.shared.messages import CameraIntrinsics

LIMITS = Limits(max_v=0.5, max_omega=1.0, max_accel=1.0, max_alpha=2.0, deadman_s=0.5, control_hz=20, stop_repeats=3)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def gate() -> tuple[VelocityGate, list[tuple[float, float]], Clock]:
    sent: list[tuple[float, float]] = []
    clock = Clock()
    return VelocityGate(LIMITS, lambda v, w: sent.append((v, w)), clock), sent, clock


def test_commands_are_clamped_and_ramped() -> None:
    g, sent, clock = gate()
    assert g.command(3.0, -5.0) == (0.5, -1.0, True)
    for _ in range(20):
        clock.t += 0.05
        g.tick()
        g.command(3.0, -5.0)
    vs = [v for v, _ in sent]
    assert max(vs) == pytest.approx(0.5) and all(abs(v) <= 0.5 for v, _ in sent)
    assert np.all(np.diff([0.0, *vs]) <= 1.0 / 20 + 1e-12)  # max_accel / control_hz per tick
    assert np.all(np.abs(np.diff([0.0, *[w for _, w in sent]])) <= 2.0 / 20 + 1e-12)


def test_the_deadman_zeroes_and_repeats_the_zero() -> None:
    g, sent, clock = gate()
    g.command(0.4, 0.0)
    for _ in range(5):
        clock.t += 0.05
        g.tick()
    assert sent[-1][0] > 0
    clock.t += 0.6  # no command for longer than deadman_s
    sent.clear()
    for _ in range(6):
        g.tick()
        clock.t += 0.05
    assert sent and all(s == (0.0, 0.0) for s in sent) and len(sent) == LIMITS.stop_repeats
    assert g.output == (0.0, 0.0)


def test_the_estop_stops_at_once_and_refuses() -> None:
    g, sent, clock = gate()
    g.command(0.5, 0.0)
    for _ in range(10):
        clock.t += 0.05
        g.tick()
    g.set_estop(True)
    assert sent[-1] == (0.0, 0.0) and g.output == (0.0, 0.0)  # no ramp down under e-stop
    with pytest.raises(PermissionError):
        g.command(0.1, 0.0)
    g.tick()
    assert sent[-1] == (0.0, 0.0)
    g.set_estop(False)
    g.command(0.1, 0.0)


def test_non_finite_commands_are_refused() -> None:
    g, sent, _ = gate()
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError):
            g.command(bad, 0.0)
    assert g.target == (0.0, 0.0) and not sent


def _planar(x: float, y: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    t[0, 3], t[1, 3] = x, y
    return t


def test_poses_are_interpolated_at_a_frame_stamp_and_gaps_refused() -> None:
    h = PoseHistory(tolerance_s=0.1)
    h.add_odometry(StampedPose(1_000_000_000, _planar(0, 0, 0)))
    h.add_odometry(StampedPose(1_100_000_000, _planar(1, 0, 0.2)))
    mid = h.at(1_050_000_000)
    assert mid is not None and mid[0, 3] == pytest.approx(0.5) and yaw_of(mid) == pytest.approx(0.1)
    assert h.at(1_150_000_000) is not None  # just after the newest: within tolerance
    assert h.at(1_300_000_000) is None  # too far ahead of odometry
    h.add_odometry(StampedPose(2_000_000_000, _planar(2, 0, 0)))  # a 0.9 s gap
    assert h.at(1_500_000_000) is None


def test_localization_reanchors_odometry() -> None:
    h = PoseHistory(tolerance_s=0.1)
    h.add_odometry(StampedPose(1_000_000_000, _planar(1, 0, 0)))
    assert h.add_localization(1_000_000_000, _planar(5, 5, math.pi / 2))
    h.add_odometry(StampedPose(1_100_000_000, _planar(2, 0, 0)))  # 1 m forward in odom
    now = h.latest()
    assert now is not None
    assert now.transform[0, 3] == pytest.approx(5) and now.transform[1, 3] == pytest.approx(6)  # 1 m "north" on the map
    assert not h.add_localization(9_000_000_000, _planar(0, 0, 0))  # outside the history


@settings(max_examples=50, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi), st.floats(0, 1))
def test_interpolation_ends_at_its_ends(a: float, b: float, f: float) -> None:
    ta, tb = _planar(0, 0, a), _planar(1, 2, b)
    assert np.allclose(interpolate(ta, tb, 0.0), ta, atol=1e-9)
    assert np.allclose(interpolate(ta, tb, 1.0), tb, atol=1e-9)
    r = interpolate(ta, tb, f)[:3, :3]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)


def test_the_extrinsic_puts_the_optical_axis_forward() -> None:
    s = RobotSettings(camera_xyz=(0.3, 0.0, 0.4), camera_rpy_deg=(0.0, 20.0, 0.0))
    t = s.base_to_camera()
    z_axis, y_axis = t[:3, 2], t[:3, 1]  # optical z (forward) and y (down) in the base frame
    assert z_axis == pytest.approx([math.cos(math.radians(20)), 0, -math.sin(math.radians(20))], abs=1e-9)
    assert y_axis[2] < 0 and t[:3, 0] == pytest.approx([0, -1, 0], abs=1e-9)  # image x to the robot's right
    assert t[:3, 3] == pytest.approx([0.3, 0.0, 0.4])


def test_colour_and_depth_pair_by_stamp() -> None:
    frames = []
    k = CameraIntrinsics.from_hfov(8, 6, 90)
    pairer = FramePairer(frames.append, tolerance_s=0.01, max_depth=5.0)
    rgb, depth = np.zeros((6, 8, 3), np.uint8), np.full((6, 8), 2.0, np.float32)
    pairer.add_color(100, rgb)
    pairer.add_depth(100, depth)
    assert not frames  # no camera_info yet
    pairer.intrinsics = k
    pairer.add_depth(1_000_000_000, depth)  # the waiting pair (100, 100) goes out now
    pairer.add_color(1_004_000_000, rgb)
    assert [f.stamp_ns for f in frames] == [100, 1_004_000_000]
    pairer.add_color(2_000_000_000, rgb)  # no depth near it
    assert len(frames) == 2
    pairer.add_depth(2_000_000_000, np.full((3, 4), 1.0, np.float32))  # wrong size: dropped, not crashed
    assert len(frames) == 2


def test_bad_depth_becomes_no_reading() -> None:
    d = clean_depth(np.array([[1.0, np.nan, -1.0, np.inf, 20.0]], np.float32), max_depth=10.0)
    assert d.tolist() == [[1.0, 0.0, 0.0, 0.0, 0.0]]

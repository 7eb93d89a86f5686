"""Contracts: poses, intrinsics, frames and task events validate, round-trip and refuse nonsense."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from agentvln.shared.codec import Encoding, decode, encode
from agentvln.shared.contracts.brain import TaskEvent
from agentvln.shared.messages import CameraIntrinsics, CandidateWaypoint, Pose, RGBDFrame, TaskState

quaternions = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(c * c for c in q) > 1e-3)


@settings(max_examples=100, deadline=None)
@given(q=quaternions, t=st.tuples(*[st.floats(-100, 100)] * 3))
def test_pose_matrix_round_trip(q, t) -> None:
    pose = Pose(position=t, orientation=q)
    again = Pose.from_matrix(pose.matrix)
    assert np.allclose(again.matrix, pose.matrix, atol=1e-9)
    assert np.allclose(pose.compose(pose.inverse()).matrix, np.eye(4), atol=1e-9)
    r = pose.rotation
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.linalg.det(r) == pytest.approx(1.0)


def test_pose_refuses_bad_values() -> None:
    with pytest.raises(ValidationError):
        Pose(orientation=(0, 0, 0, 0))
    with pytest.raises(ValidationError):
        Pose(position=(math.nan, 0, 0))
    with pytest.raises(ValueError):
        Pose.from_rotation(np.diag([1.0, 1.0, -1.0]))  # a reflection is not a rotation


def test_planar_pose_yaw() -> None:
    pose = Pose.from_planar(1, 2, math.pi / 2)
    assert pose.transform_points(np.array([1.0, 0.0, 0.0])) == pytest.approx([1.0, 3.0, 0.0])


def test_intrinsics_validation_and_scaling() -> None:
    with pytest.raises(ValueError):
        CameraIntrinsics.from_hfov(640, 480, 180.0)
    with pytest.raises(ValidationError):
        CameraIntrinsics(width=0, height=480, fx=1, fy=1, cx=0, cy=0)
    k = CameraIntrinsics.from_hfov(640, 480, 90.0)
    half = k.scaled(320, 240)
    assert half.fx == pytest.approx(k.fx / 2) and (half.cx, half.cy) == (159.5, 119.5)
    assert half.hfov_deg == pytest.approx(90.0)


def _frame(h: int = 48, w: int = 64) -> RGBDFrame:
    rng = np.random.default_rng(1)
    return RGBDFrame(
        seq=3, stamp=1.5, intrinsics=CameraIntrinsics.from_hfov(w, h), pose=Pose.from_planar(1, 2, 0.5, 1.25),
        rgb=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth=rng.random((h, w), dtype=np.float32),
        instance=rng.integers(0, 9, (h, w), dtype=np.int32),
    )


@pytest.mark.parametrize("encoding", list(Encoding))
def test_frame_round_trips_in_both_encodings(encoding: Encoding) -> None:
    frame = _frame()
    back = RGBDFrame.model_validate(decode(encode(frame, encoding), encoding))
    assert np.array_equal(back.rgb, frame.rgb) and np.array_equal(back.depth, frame.depth)
    assert np.array_equal(back.instance, frame.instance) and back.pose == frame.pose


def test_frame_msgpack_is_raw_bytes_not_base64() -> None:
    frame = _frame(480, 640)
    raw = 480 * 640 * 3 + 480 * 640 * 4 + 480 * 640 * 4
    assert raw < len(encode(frame, Encoding.MSGPACK)) < raw + 1024
    assert len(encode(frame, Encoding.JSON)) > raw * 4 / 3


def test_frame_refuses_mismatched_shapes() -> None:
    frame = _frame()
    with pytest.raises(ValidationError, match="depth must be float32"):
        RGBDFrame(**{**frame.__dict__, "depth": frame.depth.astype(np.float64)})
    with pytest.raises(ValidationError, match="rgb must be uint8"):
        RGBDFrame(**{**frame.__dict__, "rgb": frame.rgb[:, :10]})


def test_candidate_and_task_event() -> None:
    c = CandidateWaypoint(id=0, pixel=(320.0, 400.0), world=(1.0, 2.0, 0.0), distance=2.2, bearing=-0.1)
    assert CandidateWaypoint.model_validate_json(c.model_dump_json()) == c
    with pytest.raises(ValidationError):
        CandidateWaypoint(id=-1, pixel=(0, 0), world=(0, 0, 0), distance=1, bearing=0)
    event = TaskEvent(task_id="t1", seq=0, kind="state", state=TaskState.RUNNING)
    assert TaskEvent.model_validate_json(event.model_dump_json()).state is TaskState.RUNNING
    assert TaskState.CANCELLED.terminal and not TaskState.RUNNING.terminal


@pytest.mark.parametrize(("payload", "engaged"), [(b'{"engaged": true}', True), (b'{"engaged": false}', False),
                                                   (b"true", True), (b"false", False)])
def test_estop_messages(payload: bytes, engaged: bool) -> None:
    from agentvln.shared.messages import estop_payload, parse_estop

    assert parse_estop(payload) is engaged
    assert parse_estop(estop_payload(engaged).encode()) is engaged


@pytest.mark.parametrize("payload", [b"", b"{", b'{"engaged": "yes"}', b"1", b'{"stop": true}', b"[true]"])
def test_malformed_estop_messages_are_refused(payload: bytes) -> None:
    from agentvln.shared.messages import parse_estop

    with pytest.raises(ValueError):
        parse_estop(payload)

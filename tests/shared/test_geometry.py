"""Camera geometry: equations 3-7 against known values, and projection / back-projection inverses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agentvln.shared.geometry import (
    backproject_to_camera,
    backproject_to_world,
    camera_pose,
    depth_to_world_points,
    floor_distance_and_bearing,
    project_to_image,
)
from agentvln.shared.messages import CameraIntrinsics, Pose

K = CameraIntrinsics.from_hfov(640, 480, 110.0)


def test_default_intrinsics_match_the_design() -> None:
    assert K.fx == pytest.approx(320 / math.tan(math.radians(55)))
    assert K.fy == K.fx and (K.cx, K.cy) == (319.5, 239.5)
    assert K.hfov_deg == pytest.approx(110.0)


def test_equation_6_known_values() -> None:
    # (u - cx) d / fx, (v - cy) d / fy, d
    point = backproject_to_camera(K, np.array(419.5), np.array(139.5), np.array(2.0))
    assert point == pytest.approx([100 * 2 / K.fx, -100 * 2 / K.fy, 2.0])


def test_camera_at_origin_looking_along_x() -> None:
    cam = camera_pose(Pose.from_planar(0.0, 0.0, 0.0), height=1.25)
    assert cam.position == (0.0, 0.0, 1.25)
    # optical axis -> world +x, image right -> world -y, image down -> world -z
    assert cam.rotation[:, 2] == pytest.approx([1, 0, 0])
    assert cam.rotation[:, 0] == pytest.approx([0, -1, 0])
    assert cam.rotation[:, 1] == pytest.approx([0, 0, -1])
    centre = backproject_to_world(K, cam, np.array(319.5), np.array(239.5), np.array(3.0))
    assert centre == pytest.approx([3.0, 0.0, 1.25])


def test_floor_point_straight_ahead_projects_below_the_centre() -> None:
    cam = camera_pose(Pose.from_planar(1.0, 2.0, math.pi / 2), height=1.25)
    proj = project_to_image(K, cam, np.array([[1.0, 4.0, 0.0]]))  # 2 m ahead on the floor
    assert proj.in_front[0] and proj.in_image[0]
    assert proj.pixels[0] == pytest.approx([319.5, 239.5 + K.fy * 1.25 / 2.0])
    assert proj.depth[0] == pytest.approx(2.0)


def test_points_behind_or_outside_are_flagged() -> None:
    cam = camera_pose(Pose.from_planar(0, 0, 0), height=1.25)
    proj = project_to_image(K, cam, np.array([[-2.0, 0.0, 0.0], [1.0, 5.0, 1.25], [2.0, 0.5, 1.25]]))
    assert proj.in_front.tolist() == [False, True, True]
    assert proj.in_image.tolist() == [False, False, True]


def test_tilt_looks_down() -> None:
    cam = camera_pose(Pose.from_planar(0, 0, 0), height=1.25, tilt=math.radians(30))
    forward = cam.rotation[:, 2]
    assert forward == pytest.approx([math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))])


def test_depth_image_back_projection_drops_invalid_pixels() -> None:
    small = CameraIntrinsics.from_hfov(8, 6, 90.0)
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, np.nan, np.inf
    cam = camera_pose(Pose.from_planar(0, 0, 0), 1.0)
    points, pixels = depth_to_world_points(depth, small, cam)
    assert len(points) == 48 - 3 and pixels.shape == (45, 2)
    assert np.allclose(points[:, 0], 2.0)  # every point 2 m ahead along world x
    sub, _ = depth_to_world_points(depth, small, cam, stride=2)
    assert len(sub) == 12 - 2  # (0, 0) and (2, 2) are on the stride-2 grid
    with pytest.raises(ValueError, match="intrinsics"):
        depth_to_world_points(np.zeros((5, 8), np.float32), small, cam)


def test_bearing_is_positive_to_the_left() -> None:
    cam = camera_pose(Pose.from_planar(0, 0, 0), 1.25)
    distance, bearing = floor_distance_and_bearing(cam, np.array([1.0, 1.0, 0.0]))
    assert distance == pytest.approx(math.sqrt(2)) and bearing == pytest.approx(math.pi / 4)


poses = st.builds(
    lambda x, y, yaw, h, tilt: camera_pose(Pose.from_planar(x, y, yaw), h, tilt),
    st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi),
    st.floats(0.2, 2.0), st.floats(-0.6, 0.6),
)


@settings(max_examples=200, deadline=None)
@given(pose=poses, u=st.floats(0, 639), v=st.floats(0, 479), d=st.floats(0.05, 30.0))
def test_projection_inverts_back_projection(pose: Pose, u: float, v: float, d: float) -> None:
    world = backproject_to_world(K, pose, np.array([u]), np.array([v]), np.array([d]))
    proj = project_to_image(K, pose, world)
    assert proj.in_image[0]
    assert proj.pixels[0] == pytest.approx([u, v], abs=1e-6)
    assert proj.depth[0] == pytest.approx(d, rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(pose=poses, point=st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-2, 3)))
def test_back_projection_inverts_projection(pose: Pose, point: tuple[float, float, float]) -> None:
    proj = project_to_image(K, pose, np.array([point]))
    if not proj.in_front[0] or proj.depth[0] < 1e-2:
        return
    (u, v), d = proj.pixels[0], proj.depth[0]
    back = backproject_to_world(K, pose, np.array([u]), np.array([v]), np.array([d]))
    assert back[0] == pytest.approx(point, abs=1e-6)

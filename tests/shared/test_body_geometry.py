"""Robot geometry comes from the body: the simulator and the robot say it in their state, and
perception, the planner and the brain use what was said (a setting, where given, overrides it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.perception.settings import PerceptionSettings
from agentvln.services.perception.state import PerceptionState
from agentvln.services.planner.search import KeepOut
from agentvln.services.planner.settings import PlannerSettings
from agentvln.services.planner.state import PlannerState
from agentvln.services.robot.settings import RobotSettings
from agentvln.services.sim.mjcf import CameraSpec
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.world import SimWorld
from agentvln.shared.messages import DEFAULT_GEOMETRY, BodyGeometry, BodyState
from tests.perception.helpers import box_room

GO2 = BodyGeometry(camera_height=0.42, radius=0.35, forward_step=0.3, turn_step_deg=20.0)


def test_the_simulator_says_its_geometry_in_every_state() -> None:
    world = SimWorld(camera=CameraSpec(height_m=0.9), radius=0.25, forward_step=0.4, turn_step=math.radians(30))
    scene = box_room(6.0, 4.0)
    world.use(scene, NavGrid(scene, radius=0.25), 1.5, 2.0, 0.0)
    try:
        assert world.state().geometry == BodyGeometry(camera_height=0.9, radius=0.25, forward_step=0.4, turn_step_deg=30)
        assert world.observe().pose.position[2] == pytest.approx(0.9)  # the height it says is where it renders from
    finally:
        world.close()


def test_the_robot_says_its_mount_height_and_footprint() -> None:
    settings = RobotSettings(_env_file=None, pose_frame_height=0.30, camera_xyz=(0.3, 0.0, 0.12), radius=0.35)  # type: ignore[call-arg]
    g = settings.geometry()
    assert g.camera_height == pytest.approx(0.42) and g.radius == 0.35 and g.forward_step == 0.25


def test_perception_maps_with_the_bodys_camera_height_unless_a_setting_says_otherwise() -> None:
    state = PerceptionState(PerceptionSettings(_env_file=None), None)  # type: ignore[call-arg]
    assert state.camera_height == DEFAULT_GEOMETRY.camera_height and state.robot_radius == DEFAULT_GEOMETRY.radius
    state.map.frames = 3  # a map built on the old assumption
    state.follow_body(("apt1-000002", None), GO2)
    assert state.camera_height == 0.42 and state.map_config.camera_height == 0.42 and state.robot_radius == 0.35
    assert state.map.frames == 0 and state.map.config.camera_height == 0.42  # rebuilt for the floor where it is
    pinned = PerceptionState(PerceptionSettings(_env_file=None, camera_height=0.5), None)  # type: ignore[call-arg]
    pinned.follow_body(("apt1-000002", None), GO2)
    assert pinned.camera_height == 0.5 and pinned.map_config.camera_height == 0.5 and pinned.robot_radius == 0.35


def test_the_planner_plans_with_the_bodys_radius_and_steps() -> None:
    state = PlannerState.__new__(PlannerState)  # the geometry needs no session
    state.settings = PlannerSettings(_env_file=None, keepout=[[(0, 0), (1, 0), (1, 1)]])  # type: ignore[call-arg]
    state.body_state = None
    state._keepout = KeepOut(state.settings.keepout, 0.18, 0.1)
    assert state.geometry == DEFAULT_GEOMETRY and state.keepout.radius == 0.18
    state.body_state = BodyState(seq=1, x=0.0, y=0.0, yaw=0.0, geometry=GO2)
    assert state.geometry == GO2 and state.keepout.radius == 0.35  # the zones grown by the body's disc
    state.settings = state.settings.model_copy(update={"turn_step_deg": 10.0})
    assert state.geometry.turn_step_deg == 10.0 and state.geometry.radius == 0.35


def test_the_state_carries_it_on_the_wire() -> None:
    wire = BodyState(seq=1, x=0.0, y=0.0, yaw=0.0, geometry=GO2).model_dump_json()
    assert BodyState.model_validate_json(wire).geometry == GO2
    assert BodyState.model_validate_json('{"seq": 1, "x": 0, "y": 0, "yaw": 0}').geometry is None  # a body that says nothing
    assert np.isfinite(GO2.camera_height)

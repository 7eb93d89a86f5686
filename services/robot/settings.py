"""Configuration of the real-robot body (env prefix ``AGENTVLN_ROBOT_``, or a ``robot:`` YAML section).

The defaults are the shipped profile: a Unitree Go2 with an Intel RealSense D455 on its head mount,
pose from RTAB-Map, velocity commands on the Go2's ``/cmd_vel``, all reached through
zenoh-bridge-ros2dds. docs/deploy-go2.md says how to measure the extrinsic on your robot.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from agentvln.shared.messages import BodyGeometry
from agentvln.shared.config import ServiceSettings, estop_authority_field

PoseMsgType = Literal["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped",
                      "geometry_msgs/msg/PoseStamped"]

# camera_link (x forward, y left, z up; ROS REP 103) -> optical frame (x right, y down, z forward; REP 103 "_optical")
LINK_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Fixed-axis roll, pitch, yaw (radians) as a rotation matrix: R = Rz(yaw) Ry(pitch) Rx(roll), as tf2 does."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


class RobotSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_ROBOT_", extra="ignore", populate_by_name=True)

    estop_authority: Literal["gateway", "none"] = estop_authority_field("robot")

    # -- camera ----------------------------------------------------------------------------------
    camera: Literal["realsense", "ros"] = Field(
        default="realsense", description="realsense: pyrealsense2 in this process; ros: image topics via the bridge")
    width: int = Field(default=640, ge=32, le=1920, description="colour (and aligned depth) resolution")
    height: int = Field(default=480, ge=32, le=1080)
    fps: int = Field(default=15, ge=1, le=90, description="RealSense stream rate")
    realsense_serial: str | None = Field(default=None, description="pick one device when several are plugged in")
    color_topic: str = Field(default="/camera/camera/color/image_raw",
                             description="ros camera: sensor_msgs/Image, or CompressedImage when it ends in /compressed")
    depth_topic: str = Field(default="/camera/camera/aligned_depth_to_color/image_raw",
                             description="ros camera: depth aligned to colour (16UC1 mm or 32FC1 m)")
    camera_info_topic: str = Field(default="/camera/camera/color/camera_info")
    depth_scale: float = Field(default=0.001, gt=0, le=1.0, description="metres per unit of 16UC1 depth")
    max_depth: float = Field(default=10.0, gt=0.2, le=100, description="readings beyond this count as none")
    pair_tolerance_s: float = Field(default=0.05, gt=0, le=1.0,
                                    description="colour and depth stamps this close are one frame")

    # -- pose ------------------------------------------------------------------------------------
    odom_topic: str = Field(default="/rtabmap/odom", description="nav_msgs/Odometry at control rate: pose and velocity")
    localization_topic: str = Field(
        default="/rtabmap/localization_pose",
        description="optional map-frame pose (RTAB-Map's PoseWithCovarianceStamped); corrects odometry drift; '' = off")
    localization_msgtype: PoseMsgType = "geometry_msgs/msg/PoseWithCovarianceStamped"
    pose_tolerance_s: float = Field(default=0.15, gt=0, le=2.0,
                                    description="a frame gets a pose only if odometry brackets it this closely")
    pose_frame_height: float = Field(default=0.30, ge=-2.0, le=2.0,
                                     description="height of the pose frame's origin above the floor, metres "
                                                 "(RTAB-Map's odom starts at base_link: ~0.30 m on a standing Go2)")
    camera_xyz: tuple[float, float, float] = Field(
        default=(0.30, 0.0, 0.12), description="camera_link origin in the pose's child frame (base), metres")
    camera_rpy_deg: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="camera_link roll, pitch (positive looks down), yaw in base, degrees")

    # -- motion ----------------------------------------------------------------------------------
    cmd_vel_topic: str = Field(default="/cmd_vel")
    cmd_vel_msgtype: Literal["geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped"] = "geometry_msgs/msg/Twist"
    ros_namespace: str = Field(default="", description="the bridge's ROS namespace (its `namespace` option)")
    max_v: float = Field(default=0.5, gt=0, le=3.0, description="forward speed clamp, m/s")
    max_omega: float = Field(default=1.0, gt=0, le=4.0, description="turn rate clamp, rad/s")
    max_accel: float = Field(default=0.8, gt=0, le=10.0, description="m/s^2 toward a commanded speed")
    max_alpha: float = Field(default=2.0, gt=0, le=20.0, description="rad/s^2 toward a commanded turn rate")
    deadman_s: float = Field(default=0.5, gt=0, le=5.0, description="zero velocity when no command arrives this long")
    control_hz: float = Field(default=20.0, ge=2, le=200, description="rate of cmd_vel while moving")
    stop_repeats: int = Field(default=5, ge=1, le=100, description="zero commands sent on every stop")
    forward_step: float = Field(default=0.25, gt=0, le=1.0, description="metres per forward primitive")
    turn_step_deg: float = Field(default=15.0, gt=0, le=90, description="degrees per turn primitive")
    primitive_v: float = Field(default=0.25, gt=0, le=1.0, description="speed of a forward primitive, m/s")
    primitive_omega: float = Field(default=0.6, gt=0, le=3.0, description="turn rate of a turn primitive, rad/s")
    radius: float = Field(default=0.18, gt=0, le=1.5,
                          description="the disc the robot fits in, metres: what perception inflates the costmap by and "
                                      "the planner keeps from keep-out zones (set it for your robot: a Go2 needs ~0.35)")

    # -- publishing ------------------------------------------------------------------------------
    publish_hz: float = Field(default=5.0, gt=0, le=60, description="frames on sensor/rgbd per second")
    frame_timeout_s: float = Field(default=1.0, gt=0, le=30, description="observe fails when the newest frame is older")
    frames_held: int = Field(default=30, ge=1, le=300, description="recent camera frames kept for observe "
                                                                    "{\"seq\": n} (perception fetches a decision's frame "
                                                                    "the topic did not carry)")

    @field_validator("camera_xyz", "camera_rpy_deg")
    @classmethod
    def _finite(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in value):
            raise ValueError("must be three finite numbers")
        return value

    def geometry(self) -> BodyGeometry:
        """What the body advertises in its state: the camera's height is the mount's, the rest settings."""
        return BodyGeometry(camera_height=max(0.01, self.pose_frame_height + self.camera_xyz[2]), radius=self.radius,
                            forward_step=self.forward_step, turn_step_deg=self.turn_step_deg)

    def base_to_camera(self) -> np.ndarray:
        """4x4 transform from the optical frame to the pose's child frame (what perception needs)."""
        t = np.eye(4)
        t[:3, :3] = rpy_matrix(*(math.radians(a) for a in self.camera_rpy_deg)) @ LINK_TO_OPTICAL
        t[:3, 3] = self.camera_xyz
        return t

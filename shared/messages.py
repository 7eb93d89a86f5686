"""Pydantic models for what crosses a service boundary.

Frames and units follow docs/architecture.md: metres, radians, seconds; world frame right-handed with z up;
camera frame x right, y down, z forward; a pose maps its child frame into the world.
"""

from __future__ import annotations

import json
import math
import time
from enum import Enum
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, JsonValue, field_validator, model_validator

from agentvln.shared.arrays import NDArray

Vec3 = tuple[float, float, float]


class CameraIntrinsics(BaseModel):
    """Pinhole intrinsics in pixels; pixel centres sit at integer coordinates."""

    model_config = ConfigDict(frozen=True)

    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    fx: float = Field(gt=0, allow_inf_nan=False)
    fy: float = Field(gt=0, allow_inf_nan=False)
    cx: float = Field(allow_inf_nan=False)
    cy: float = Field(allow_inf_nan=False)

    @classmethod
    def from_hfov(cls, width: int = 640, height: int = 480, hfov_deg: float = 110.0) -> CameraIntrinsics:
        """Square pixels, principal point at the image centre (the default camera: 640x480, 110 deg)."""
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"horizontal FOV must be in (0, 180) degrees, got {hfov_deg}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """K, the 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan((self.width / 2.0) / self.fx))

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera at another resolution (what a VLM's resized input sees)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
        )


class Pose(BaseModel):
    """A rigid transform T = [R | t] in SE(3) taking child-frame points to the parent (world) frame.

    Stored as a translation and a unit quaternion (w, x, y, z); normalised on validation.
    """

    model_config = ConfigDict(frozen=True)

    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @field_validator("position")
    @classmethod
    def _finite_position(cls, value: Vec3) -> Vec3:
        if not all(math.isfinite(c) for c in value):
            raise ValueError("position must be finite")
        return value

    @field_validator("orientation")
    @classmethod
    def _unit_quaternion(cls, value: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = math.sqrt(sum(c * c for c in value))
        if not math.isfinite(norm) or norm < 1e-9:
            raise ValueError("orientation must be a non-zero quaternion (w, x, y, z)")
        w, x, y, z = (c / norm for c in value)
        if w < 0:  # one canonical sign, so equal rotations compare equal
            w, x, y, z = -w, -x, -y, -z
        return (w, x, y, z)

    @classmethod
    def from_matrix(cls, transform: np.ndarray) -> Pose:
        transform = np.asarray(transform, dtype=float)
        if transform.shape != (4, 4):
            raise ValueError(f"a pose matrix is 4x4, got {transform.shape}")
        return cls.from_rotation(transform[:3, :3], transform[:3, 3])

    @classmethod
    def from_rotation(cls, rotation: np.ndarray, translation: Any = (0.0, 0.0, 0.0)) -> Pose:
        r = np.asarray(rotation, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("rotation must be a proper 3x3 orthonormal matrix")
        x, y, z = (float(c) for c in np.asarray(translation, dtype=float).reshape(3))
        return cls(position=(x, y, z), orientation=_quaternion_from_rotation(r))

    @classmethod
    def from_planar(cls, x: float, y: float, yaw: float, z: float = 0.0) -> Pose:
        """A floor-robot base pose: x forward, y left, z up, turned by ``yaw`` about world z."""
        return cls(position=(x, y, z), orientation=(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))

    @property
    def rotation(self) -> np.ndarray:
        w, x, y, z = self.orientation
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])

    @property
    def translation(self) -> np.ndarray:
        return np.array(self.position, dtype=float)

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    def inverse(self) -> Pose:
        r_t = self.rotation.T
        return Pose.from_rotation(r_t, -r_t @ self.translation)

    def compose(self, other: Pose) -> Pose:
        """``self @ other``: apply ``other`` first, then ``self``."""
        return Pose.from_matrix(self.matrix @ other.matrix)

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """Map (..., 3) points from the child frame to the parent frame."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.translation


def _quaternion_from_rotation(r: np.ndarray) -> tuple[float, float, float, float]:
    """Shepperd's method: numerically stable for every rotation."""
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        return (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    if r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        return ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
    if r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        return ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
    s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
    return ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)


class CameraView(BaseModel):
    """One colour image with the camera pose and intrinsics it was taken with: what a VLM is shown.

    A body answers ``observe {"depth": false}`` with it, a third of a frame's bytes: the brain gives
    the VLM colour only, and perception gets the depth from the body's frame topic.
    """

    model_config = ConfigDict(arbitrary_types_allowed=True)

    seq: int = Field(ge=0, description="frame counter of the body that produced it")
    stamp: float = Field(description="capture time, seconds since the epoch")
    intrinsics: CameraIntrinsics
    pose: Pose = Field(description="camera (optical frame) to world")
    rgb: NDArray = Field(description="H x W x 3 uint8")

    @model_validator(mode="after")
    def _rgb_shape(self) -> CameraView:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise ValueError(f"rgb must be uint8 {h}x{w}x3, got {self.rgb.dtype} {self.rgb.shape}")
        return self


class RGBDFrame(CameraView):
    """One aligned colour + metric depth observation with the camera pose it was taken from."""

    depth: NDArray = Field(description="H x W float32 metres along the optical axis; 0 or NaN = no reading")
    instance: NDArray | None = Field(default=None, description="H x W int32 instance ids (simulator only)")

    @model_validator(mode="after")
    def _shapes_agree(self) -> RGBDFrame:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.depth.dtype != np.float32 or self.depth.shape != (h, w):
            raise ValueError(f"depth must be float32 {h}x{w} metres, got {self.depth.dtype} {self.depth.shape}")
        if self.instance is not None and (self.instance.dtype != np.int32 or self.instance.shape != (h, w)):
            raise ValueError(f"instance must be int32 {h}x{w}, got {self.instance.dtype} {self.instance.shape}")
        return self

    def view(self) -> CameraView:
        """The colour image alone (arrays shared, not copied)."""
        return CameraView(seq=self.seq, stamp=self.stamp, intrinsics=self.intrinsics, pose=self.pose, rgb=self.rgb)


class CandidateWaypoint(BaseModel):
    """A feasible 3D waypoint projected into the current image: one visual prompt (equation 4)."""

    id: int = Field(ge=0, description="stable for the decision it was offered in")
    pixel: tuple[float, float] = Field(description="(u, v) in the full-resolution image")
    world: Vec3 = Field(description="world point on the floor, metres")
    distance: float = Field(ge=0, description="metres from the camera, on the floor plane")
    bearing: float = Field(description="radians, positive to the left of the optical axis")
    source: Literal["frontier", "path", "truth"] = "frontier"


class BodyGeometry(BaseModel):
    """What a body says about itself that the other services plan and perceive with.

    The body is the one place these are configured (the simulator's settings, the robot's mount and
    footprint); perception, the planner and the brain read them from its state instead of keeping
    copies. The defaults are the simulator's (the official R2R-CE agent), for a body that says nothing.
    """

    model_config = ConfigDict(frozen=True)

    camera_height: float = Field(default=1.25, gt=0.0, le=3.0, description="optical centre above the floor, metres")
    radius: float = Field(default=0.18, gt=0.0, le=1.5, description="the disc the body fits in, metres")
    forward_step: float = Field(default=0.25, gt=0.0, le=2.0, description="metres per forward primitive")
    turn_step_deg: float = Field(default=15.0, gt=0.0, le=180.0, description="degrees per turn primitive")


DEFAULT_GEOMETRY = BodyGeometry()
"""Assumed until a body has said otherwise."""


class BodyState(BaseModel):
    """What a body (simulated or real) publishes on ``<ns>/<robot>/body/state``."""

    seq: int = Field(ge=0)
    stamp: float = Field(default_factory=time.time)
    x: float
    y: float
    yaw: float = Field(description="heading in radians, counter-clockwise from world +x")
    v: float = Field(default=0.0, description="commanded forward velocity, m/s")
    omega: float = Field(default=0.0, description="commanded turn rate, rad/s")
    estop: bool = False
    collided: bool = Field(default=False, description="the last motion was blocked")
    scene_id: str | None = None
    episode_id: str | None = None
    geometry: BodyGeometry | None = Field(default=None, description="the body's camera height, radius and steps")


def estop_payload(engaged: bool, source: str | None = None) -> str:
    """The JSON published on ``<ns>/<robot>/safety/estop`` (latched: it holds until its authority releases it)."""
    return json.dumps({"engaged": engaged} if source is None else {"engaged": engaged, "source": source})


def parse_estop(payload: bytes) -> bool:
    """Whether an e-stop message engages; ``{"engaged": bool}`` or a bare JSON boolean. ValueError otherwise."""
    from agentvln.shared.contracts.safety import parse_estop_message

    return parse_estop_message(payload).engaged


class TaskState(str, Enum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in (TaskState.SUCCEEDED, TaskState.FAILED, TaskState.CANCELLED)


class TaskOptions(BaseModel):
    """Per-task overrides of the brain's budgets, dialect and backend."""

    max_steps: int | None = Field(default=None, ge=1, le=100_000)
    max_seconds: float | None = Field(default=None, gt=0, le=86_400)
    replay: list[str] | None = Field(default=None, max_length=1000, description="scripted outputs (replay backend)")
    dialect: Literal["agentvln", "tools"] | None = Field(default=None, description="override the service's dialect")
    backend: str | None = Field(
        default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$",
        description="override the service's backend (evaluation compares brains this way): a name the brain's "
                    "backend registry knows (rules, oracle, random, replay, openai, transformers, ...)")
    map_source: Literal["depth", "truth"] | None = Field(
        default=None, description="candidates from the depth-built map (default) or the simulator's privileged one")
    ablations: list[Literal["self_correction", "queries"]] | None = Field(
        default=None, max_length=2, description="rules backend: switch off fine-grained actions / perception queries")
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1, description="random backend: its seed")


class Task(BaseModel):
    """A navigation task as the brain holds it (and the gateway records it)."""

    task_id: str
    instruction: str
    state: TaskState = TaskState.QUEUED
    reason: str | None = Field(default=None, description="why it ended: stop, budget, cancelled, error: ...")
    created: float = Field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    steps: int = 0
    decisions: int = 0
    options: TaskOptions = Field(default_factory=TaskOptions)
    episode_id: str | None = None


class SkillCall(BaseModel):
    """A skill invocation as the policy emits it: the request envelope of the brain's loop."""

    skill: str = Field(min_length=1, max_length=128, description="'<service>/<skill>' or a unique skill name")
    arguments: dict[str, JsonValue] = Field(default_factory=dict, description="as the model wrote them: the skill's "
                                            "request model validates them when the call is translated")

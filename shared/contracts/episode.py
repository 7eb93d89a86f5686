"""One R2R-CE / VLN-CE episode record: the on-disk format's element, and what ``sim/reset`` takes by content.

Positions are in Habitat's y-up frame ``(x, z, -y)`` of ours and rotations are Habitat quaternions
``[x, y, z, w]``; the conversions live here, beside the model, so the file boundary and the wire
boundary convert the same way. The model is in the shared contracts (not the sim's package) because
an evaluator sends it to a simulator on another host (``ResetRequest.episode``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

SUCCESS_RADIUS = 3.0


def to_habitat(x: float, y: float, z: float = 0.0) -> list[float]:
    return [float(x), float(z), float(-y)]


def from_habitat(p: list[float]) -> tuple[float, float, float]:
    return float(p[0]), float(-p[2]), float(p[1])


def yaw_to_habitat_rotation(yaw: float) -> list[float]:
    """Habitat agents face -z; our yaw is the heading in the x-y plane, counter-clockwise from +x."""
    phi = yaw - math.pi / 2
    return [0.0, math.sin(phi / 2), 0.0, math.cos(phi / 2)]


def habitat_rotation_to_yaw(q: list[float]) -> float:
    x, y, z, w = q
    # the heading of the rotated -z axis, projected onto the floor
    fx = -(2 * (x * z + w * y))
    fz = -(1 - 2 * (x * x + y * y))
    return math.atan2(-fz, fx)


class Goal(BaseModel):
    position: list[float] = Field(min_length=3, max_length=3)
    radius: float = SUCCESS_RADIUS


class InstructionText(BaseModel):
    instruction_text: str = Field(min_length=1)
    instruction_tokens: list[int] = Field(default_factory=list)


class Episode(BaseModel):
    """One R2R-CE episode (extra fields of other datasets are kept, not required)."""

    model_config = {"extra": "allow"}

    episode_id: int | str
    trajectory_id: int | None = None
    scene_id: str
    start_position: list[float] = Field(min_length=3, max_length=3)
    start_rotation: list[float] = Field(min_length=4, max_length=4)
    goals: list[Goal] = Field(min_length=1)
    reference_path: list[list[float]] = Field(default_factory=list)
    instruction: InstructionText
    info: dict[str, Any] = Field(default_factory=dict)

    @property
    def scene_key(self) -> str:
        """The scene's id without directories or extension (``mp3d/x/x.glb`` -> ``x``)."""
        return Path(self.scene_id).name.removesuffix(".glb").removesuffix(".json")

    @property
    def start(self) -> tuple[float, float, float]:
        x, y, _ = from_habitat(self.start_position)
        return x, y, habitat_rotation_to_yaw(self.start_rotation)

    @property
    def goal(self) -> tuple[float, float]:
        x, y, _ = from_habitat(self.goals[0].position)
        return x, y

    @property
    def reference(self) -> list[tuple[float, float]]:
        return [from_habitat(p)[:2] for p in self.reference_path]

"""The simulator's own skills, beside the body contract: `reset`, `truth` and `topdown`.

``truth`` is privileged (geodesic distances, the goal, the true navigability grid): for evaluation,
dataset building and the oracle brain, never for a deployable brain.
"""

from __future__ import annotations

import math
from enum import Enum

from pydantic import BaseModel, Field, field_validator, model_validator

from agentvln.shared.arrays import Blob, NDArray
from agentvln.shared.contracts.episode import Episode
from agentvln.shared.messages import BodyState


class SimError(str, Enum):
    """Codes of the errors the simulator's own skills reply with."""

    NO_EPISODES_FILE = "no_episodes_file"
    UNKNOWN_EPISODE = "unknown_episode"
    BAD_RESET = "bad_reset"
    EPISODES_FILE_REFUSED = "episodes_file_refused"
    EPISODES_FILE_TOO_LARGE = "episodes_file_too_large"


EPISODE_MAX_BYTES = 1024 * 1024
"""The largest episode ``reset`` takes by content (as JSON): an R2R-CE record is a few KiB, an RxR one
with its long instruction some tens; the bound keeps a peer from parking megabytes in the sim."""


class Pose2D(BaseModel):
    x: float
    y: float
    yaw: float = Field(default=0.0, description="radians")

    @model_validator(mode="after")
    def _finite(self) -> Pose2D:
        if not all(math.isfinite(v) for v in (self.x, self.y, self.yaw)):
            raise ValueError("pose values must be finite")
        return self


class ResetRequest(BaseModel):
    """Load an episode - by id from ``episodes_file`` (or the service's configured file), or by content
    (``episode``: the record itself, for a sim on a host that has no copy of the evaluator's file) - or a
    scene and pose."""

    episode_id: str | int | None = None
    episodes_file: str | None = Field(default=None, max_length=4096,
                                      description="R2R-CE .json(.gz) file under the service's episode folders "
                                                  "(absolute, or relative to one of them), or its configured file")
    episode: Episode | None = Field(default=None, description="the episode itself (at most EPISODE_MAX_BYTES as "
                                    "JSON); episode_id, if given, must be its id; no episodes_file with it")
    scene_id: str | None = Field(default=None, description="e.g. apt1-000042")
    pose: Pose2D | None = Field(default=None, description="with scene_id; default: a free spot near the centre")

    @field_validator("episode")
    @classmethod
    def _bounded(cls, value: Episode | None) -> Episode | None:
        if value is not None and (size := len(value.model_dump_json())) > EPISODE_MAX_BYTES:
            raise ValueError(f"episode is {size} bytes as JSON; the limit is {EPISODE_MAX_BYTES}")
        return value

    @model_validator(mode="after")
    def _one_target(self) -> ResetRequest:
        if self.episode is not None:
            if self.scene_id is not None or self.episodes_file is not None:
                raise ValueError("episode goes alone: no scene_id, no episodes_file")
            if self.episode_id is not None and str(self.episode_id) != str(self.episode.episode_id):
                raise ValueError("episode_id differs from the episode's own id")
        elif (self.episode_id is None) == (self.scene_id is None):
            raise ValueError("give either episode_id, episode or scene_id")
        if self.pose is not None and self.scene_id is None:
            raise ValueError("pose goes with scene_id")
        return self


class ResetResult(BaseModel):
    scene_id: str
    episode_id: str | None
    instruction: str | None
    state: BodyState


class TruthRequest(BaseModel):
    trajectory: bool = Field(default=False, description="include the full trajectory")
    points: list[tuple[float, float]] | None = Field(default=None, max_length=1000,
                                                     description="world points to give the goal geodesic of")
    path: bool = Field(default=False, description="include the shortest path from here to the goal")
    navigable: bool = Field(default=False, description="include the scene's navigability grid (privileged map)")

    @field_validator("points")
    @classmethod
    def _finite_points(cls, value: list[tuple[float, float]] | None) -> list[tuple[float, float]] | None:
        if value is not None and not all(math.isfinite(c) for p in value for c in p):
            raise ValueError("points must be finite")
        return value


class Truth(BaseModel):
    """Privileged ground truth of the episode: for evaluation and dataset building only, never for the brain."""

    scene_id: str
    episode_id: str | None
    position: tuple[float, float]
    yaw: float
    goal: tuple[float, float] | None
    geodesic_to_goal: float | None
    euclidean_to_goal: float | None
    success_radius: float
    within_success: bool | None
    oracle_geodesic: float | None = Field(description="smallest geodesic distance to the goal so far")
    path_length: float
    steps: int
    collisions: int
    start: tuple[float, float, float]
    reference_path: list[tuple[float, float]]
    trajectory: list[tuple[float, float]] | None = None
    point_geodesics: list[float | None] | None = Field(default=None, description="geodesic to the goal of each asked point")
    shortest_path: list[tuple[float, float]] | None = Field(default=None, description="from here to the goal")
    navigable: NDArray | None = Field(default=None, description="bool (rows, cols), row = y, col = x, cell (0, 0) "
                                                                "at the world origin: where the body's disc fits")
    grid_resolution: float = Field(default=0.05, description="metres per cell of navigable")


class TopdownRequest(BaseModel):
    pixels_per_metre: float = Field(default=50.0, ge=5.0, le=200.0)
    trajectory: bool = Field(default=True, description="draw the path walked so far")
    reference: bool = Field(default=False, description="draw the episode's reference path and goal (privileged)")


class TopdownResult(BaseModel):
    png: Blob = Field(description="PNG image, north (+y) up; base64 in JSON")
    width: int
    height: int
    pixels_per_metre: float

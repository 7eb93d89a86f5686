"""Configuration of the simulator service (env prefix ``AGENTVLN_SIM_``, or a ``sim:`` YAML section)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from agentvln.services.sim.episodes import MAX_EPISODE_FILE_BYTES
from agentvln.shared.config import ServiceSettings, estop_authority_field


class SimSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_SIM_", extra="ignore", populate_by_name=True)

    estop_authority: Literal["gateway", "none"] = estop_authority_field("sim")
    scene: str = Field(default="apt1-000000", description="scene loaded at start (until a reset)")
    episodes_file: Path | None = Field(default=None, description="R2R-CE episode file that `reset` reads ids from")
    episodes_dirs: Annotated[list[Path], NoDecode] = Field(
        default_factory=list, description="folders whose episode files a `reset` request may name (comma "
                                          "separated); besides these only `episodes_file` is opened")
    episodes_max_bytes: int = Field(default=MAX_EPISODE_FILE_BYTES, ge=1024,
                                    description="largest episode file read, as stored and decompressed")
    episodes_cache_files: int = Field(default=4, ge=1, le=64, description="episode files kept parsed")
    width: int = Field(default=640, ge=32, le=1920)
    height: int = Field(default=480, ge=32, le=1080)
    hfov_deg: float = Field(default=110.0, gt=10, lt=170)
    camera_height: float = Field(default=1.25, gt=0.1, lt=2.4, description="metres above the floor")
    tilt_deg: float = Field(default=0.0, ge=-45, le=45, description="camera pitch, positive looks down")
    render_backend: Literal["auto", "egl", "osmesa"] = Field(default="auto", description="auto: EGL, else OSMesa")
    agent_radius: float = Field(default=0.18, gt=0.05, le=0.5)
    forward_step: float = Field(default=0.25, gt=0, le=1.0, description="metres per forward primitive")
    turn_step_deg: float = Field(default=15.0, gt=0, le=90, description="degrees per turn primitive")
    sliding: bool = Field(default=False, description="a blocked move slides along the obstacle (habitat-sim's "
                                                      "allow_sliding); off: it stops at contact")
    noise_factor: float = Field(default=0.0, ge=0.0, lt=1.0, description="actuation noise f (0: none)")
    noise_seed: int = 0
    max_v: float = Field(default=0.5, gt=0, le=2.0, description="velocity mode clamp, m/s")
    max_omega: float = Field(default=1.0, gt=0, le=4.0, description="velocity mode clamp, rad/s")
    deadman_s: float = Field(default=0.5, gt=0, le=5.0, description="velocity falls to zero without commands")
    control_hz: float = Field(default=20.0, ge=1, le=200)
    publish_frames: bool = Field(default=True, description="publish a frame on sensor/rgbd after each motion")
    publish_instances: bool = Field(default=False, description="include instance ids in published frames")
    drive_frame_hz: float = Field(default=5.0, ge=0, le=30,
                                  description="velocity mode: frames per second on sensor/rgbd while the body "
                                              "moves (0: none), plus one when it comes to rest")

    @field_validator("episodes_dirs", mode="before")
    @classmethod
    def _split_dirs(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

"""Configuration of the brain service (env prefix ``AGENTVLN_BRAIN_``, or a ``brain:`` YAML section)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import SettingsConfigDict

from agentvln.services.brain.backends.base import backends
from agentvln.shared.config import ServiceSettings
from agentvln.shared.registry import RegistryError


class BrainSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_BRAIN_", extra="ignore", populate_by_name=True)

    backend: str = Field(default="oracle", description="the policy: a registered backend (rules, oracle, random, "
                                                        "replay, openai, transformers, ...) or module:Name")
    dialect: Literal["agentvln", "tools"] = Field(default="agentvln", description="prompt and output grammar")
    qd_rounds: int = Field(default=2, ge=0, le=8, description="tools dialect: perception questions per decision")
    openai_base_url: str = Field(default="http://127.0.0.1:8000/v1", description="OpenAI-compatible server")
    openai_model: str = Field(default="agentvln", description="model name the server knows")
    openai_api_key: SecretStr | None = None
    openai_timeout_s: float = Field(default=60.0, gt=0)
    openai_retries: int = Field(default=3, ge=0, le=10)
    openai_image_format: Literal["jpeg", "png"] = Field(
        default="jpeg", description="openai: frames as JPEG data URLs (small) or PNG (lossless: the server sees the "
                                    "frame the transformers backend would)")
    model_path: Path | None = Field(default=None, description="transformers: a local Qwen2.5-VL / Qwen3-VL folder")
    device: str = Field(default="auto", description="transformers: auto, cpu, cuda, cuda:1, ...")
    torch_threads: int | None = Field(default=None, ge=1, le=256, description=(
        "transformers: torch's intra-op CPU threads (torch.set_num_threads); unset: torch's default, every core, "
        "which on a Jetson or a small PC also runs the other services"))
    current_max_pixels: int | None = Field(default=None, ge=0, description=(
        "transformers: pixels of the current frame; unset: the checkpoint's (agentvln-training.json), else full "
        "size; 0: full size"))
    history_max_pixels: int | None = Field(default=None, ge=0, description=(
        "transformers and openai: pixels per history frame; unset: the checkpoint's, else full size (the "
        "official); 0: full size"))
    max_length: int | None = Field(default=None, ge=0, description=(
        "transformers: prompt tokens, truncated beyond; unset: the checkpoint's, else 4096 (the official); 0: none"))
    vision_cache_frames: int = Field(default=128, ge=0, le=100_000,
                                     description="transformers: frames whose vision features are kept (LRU; 0: off)")
    observe_rgb: Literal["raw", "jpeg", "png"] = Field(
        default="raw", description="the colour `observe` fetches: raw (exact), jpeg at observe_jpeg_quality (about "
                                   "a tenth of the bytes: for a body across a link), png (lossless)")
    observe_jpeg_quality: int = Field(default=85, ge=1, le=100,
                                      description="with observe_rgb=jpeg; 85 is the dataset export's quality")
    observe_depth: Literal["float32", "uint16_mm_png", "uint16_mm_zstd"] = Field(
        default="float32", description="the depth `observe` fetches for a policy that reads depth (rules, oracle): "
                                       "float32 metres (exact) or millimetres (uint16, 1 mm, about a third of the bytes)")
    body: str = "sim"
    perception: str = "perception"
    planner: str = "planner"
    max_steps: int = Field(default=500, ge=1, le=100_000, description="primitive actions per task")
    max_seconds: float = Field(default=900.0, gt=0, description="wall clock per task")
    max_decisions: int = Field(default=200, ge=1, le=10_000)
    max_queued: int = Field(default=16, ge=0, le=1000, description="tasks waiting behind the running one; more are refused")
    history_frames: int = Field(default=8, ge=0, le=32)
    execution: Literal["paper", "official"] = Field(
        default="paper", description="agentvln dialect: paper - one motion per output, run to its own termination; "
                                     "official - as the official evaluation executes it (whole action sequences, "
                                     "re-asked every plan_interval primitives, any coordinate snapped, the "
                                     "consecutive-target stop rule)")
    conjunctions: Literal["run", "task"] = Field(
        default="run", description="agentvln dialect's conjunction draws: run - one sequence over the service's "
                                   "tasks (the official evaluation's); task - each task starts it afresh, so a "
                                   "task's prompts depend on its own decisions only (a recorded expert run and a "
                                   "deployment meet the same prompts, episode by episode)")
    plan_interval: int = Field(default=4, ge=1, le=100, description="official: primitives per model call")
    snap_px: float = Field(default=10.0, ge=0, le=100, description="a coordinate this near a candidate (px) is that "
                                                                   "candidate (paper: waypoints; official: any)")
    official_goal_radius: float = Field(default=0.5, gt=0.05, le=3.0, description="official: the navigate goal "
                                                                                  "radius (the follower's), metres")
    stop_rule_count: int = Field(default=3, ge=0, le=20, description="official: consecutive <target> outputs that "
                                                                     "stop the task on arrival (0: no rule)")
    stop_rule_distance: float = Field(default=1.0, gt=0, le=10.0, description="official: metres each of those may "
                                                                              "lie from the previous one")
    skill_timeout_s: float = Field(default=120.0, gt=0)
    services_wait_s: float = Field(default=120.0, ge=0, le=3600,
                                   description="a task waits this long for the body, perception and planner skills "
                                               "to be live before its first observe (a service still starting or "
                                               "restarting), then fails; 0: fail at once")
    keep_finished: int = Field(default=1000, ge=1, description="finished tasks kept for `get`")
    keep_event_tasks: int = Field(default=64, ge=1, le=10_000, description="tasks whose events `events` can replay")
    record_inputs: Path | None = Field(default=None, description=(
        "write each decision's model input here (<task>/decision_NNNN.json, frames as lossless PNG), the "
        "policy's answer (decision_NNNN.output.txt) and the task (task.json): debugging, and the expert "
        "recordings of `agentvln dataset record`"))
    event_frame_width: int = Field(default=320, ge=0, le=1920,
                                   description="decision events carry the frame as a JPEG this wide (0: none)")

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, value: str) -> str:
        """Checked (and a module:Name imported) at start-up, not when the first task asks for it."""
        value = value.strip()
        try:
            backends.resolve(value)
        except RegistryError as exc:
            raise ValueError(str(exc)) from None
        return value

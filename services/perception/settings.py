"""Configuration of the perception service (env prefix ``AGENTVLN_PERCEPTION_``, or a ``perception:`` YAML section)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from agentvln.services.perception.detect import detectors
from agentvln.services.perception.learned import check_checkpoint
from agentvln.services.perception.openvocab import check_model_folder
from agentvln.shared.config import ServiceSettings
from agentvln.shared.registry import RegistryError


class PerceptionSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_PERCEPTION_", extra="ignore", populate_by_name=True)

    body: str = Field(default="sim", description="service whose `observe` skill gives frames")
    frame_max_age_s: float = Field(default=0.5, gt=0, description="older topic frames are refreshed via observe")
    perceived_frames: int = Field(default=8, ge=1, le=256,
                                  description="perceived frames held for pixels that name their frame_seq")
    camera_height: float | None = Field(default=None, gt=0.1, lt=3.0,
                                        description="camera above the floor, metres; default: what the body's state says")
    resolution: float = Field(default=0.05, ge=0.01, le=0.2, description="map cell size, metres")
    max_range: float = Field(default=6.0, gt=0.5, le=20, description="depth trusted up to this, metres")
    max_extent: float = Field(default=80.0, ge=10, le=400, description="map side length at most, metres")
    stride: int = Field(default=4, ge=1, le=16, description="depth pixels used: every stride-th row and column")
    max_candidates: int = Field(default=5, ge=1, le=20)
    safety_distance: float = Field(default=0.25, ge=0.0, le=1.0, description="candidates keep this from obstacles")
    min_spacing: float = Field(default=0.5, ge=0.0, le=5.0)
    occlusion_tolerance: float = Field(default=0.2, ge=0.0, le=2.0)
    robot_radius: float | None = Field(default=None, gt=0.0, le=1.5,
                                       description="for the costmap; default: the radius the body's state says")
    costmap_margin: float = Field(default=0.1, ge=0.0, le=1.0, description="inflation beyond the radius")
    detector: str = Field(
        default="sim-instances",
        description="object detector behind detect and measure-by-label: sim-instances (the simulator's instance "
                    "ids, a stand-in), learned (a segmentation network trained by agentvln perception train, from "
                    "detector_model_path: RGB and depth only), owlv2 (open-vocabulary, from detector_model_path: for "
                    "a real robot), none "
                    "(detect replies no_detector, measure by label is not answered), or module:Class, a class "
                    "implementing detect.Detector")
    detector_model_path: Path | None = Field(
        default=None, description="owlv2: a local OWLv2 folder (config.json, weights, tokenizer, "
                                  "preprocessor_config.json); never a hub id. learned: the folder agentvln "
                                  "perception train wrote (config.json, model.pt)")
    detector_device: str = Field(default="auto", description="owlv2: auto, cpu, cuda, cuda:1, ...")
    detector_threshold: float = Field(default=0.2, ge=0.0, le=1.0,
                                      description="owlv2, learned: least score of a detection (learned: the mean "
                                                  "softmax over the component)")
    detector_nms_iou: float = Field(default=0.3, gt=0.0, le=1.0,
                                    description="owlv2: a box overlapping a better one of its label by more is "
                                                "dropped (1: none dropped)")
    detector_max_objects: int = Field(default=20, ge=1, le=200, description="owlv2, learned: detections per call, best first")
    detector_mask: Literal["depth", "box"] = Field(
        default="depth", description="owlv2: how a box becomes a mask: depth (the box's pixels near the depth of its "
                                     "centre) or box (every pixel of the box)")
    detector_depth_band: float = Field(default=0.5, gt=0.0, le=5.0,
                                       description="owlv2, depth masks: metres either side of the centre's depth")
    detector_prompt: str = Field(default="a photo of a {}", description="owlv2: the text query, {} the label")
    detector_labels: list[str] | None = Field(
        default=None, description="owlv2: the queries when detect asks for every object; default: the category "
                                  "vocabulary (shared/contracts/vocabulary.py)")

    @field_validator("detector")
    @classmethod
    def _detector_spec(cls, value: str) -> str:
        """A registered name or the form of module:Class (imported when the service starts)."""
        try:
            return detectors.check(value.strip())
        except RegistryError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("detector_model_path", mode="before")
    @classmethod
    def _blank_is_none(cls, value: object) -> object:
        """An empty variable (`X=` in a shell, `${X:-}` in compose) means no folder, not the working directory."""
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("detector_prompt")
    @classmethod
    def _one_slot(cls, value: str) -> str:
        if value.count("{}") != 1 or value.replace("{}", "").count("{") or value.replace("{}", "").count("}"):
            raise ValueError(f"detector_prompt must hold exactly one {{}} (where the label goes), got {value!r}")
        return value

    @model_validator(mode="after")
    def _model_folder(self) -> PerceptionSettings:
        """owlv2 and learned need their folder, checked now (no torch imported) so a wrong one stops the service
        at start-up."""
        if self.detector == "learned":
            if self.detector_model_path is None:
                raise ValueError("detector learned needs detector_model_path (AGENTVLN_PERCEPTION_DETECTOR_MODEL_PATH): "
                                 "the folder agentvln perception train wrote")
            check_checkpoint(self.detector_model_path)
        if self.detector == "owlv2":
            if self.detector_model_path is None:
                raise ValueError("detector owlv2 needs detector_model_path (AGENTVLN_PERCEPTION_DETECTOR_MODEL_PATH): "
                                 "a local OWLv2 folder")
            check_model_folder(self.detector_model_path)
        return self

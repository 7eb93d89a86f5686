"""A learned detector that does not read the simulator: a small segmentation network on RGB and depth.

``agentvln perception train`` (``training/detector.py``) renders frames of the simulator's *train*
scenes with per-pixel category labels (the renderer's instance ids, privileged only as a labelled data
set is), trains ``segnet.SegNet`` on the CPU and writes a checkpoint folder: ``config.json`` (this
module's ``CheckpointConfig``) and ``model.pt`` (the weights). The perception service loads it with
``detector = learned`` and ``detector_model_path`` the folder (registry names cannot hold ':', so the
folder is a separate setting, as for ``owlv2``). At inference the network sees only what a robot's
camera gives: RGB and metric depth, no instance ids.

A detection is a connected component of one category in the predicted label image; its score is the
mean softmax probability of that category over the component. The folder check (``check_checkpoint``)
imports no torch, so the settings refuse a bad folder at start-up, before anything heavy loads.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from agentvln.services.perception.detect import Detection, Detector, SettingsFactory, measure_mask
from agentvln.shared.messages import RGBDFrame

if TYPE_CHECKING:
    from agentvln.services.perception.settings import PerceptionSettings

log = logging.getLogger(__name__)

FORMAT = "agentvln-learned-detector"
VERSION = 1  # bumped when the network or the input encoding changes: an old folder is refused, not misread
CONFIG = "config.json"
WEIGHTS = "model.pt"
BACKGROUND = "background"


class CheckpointConfig(BaseModel):
    """What a checkpoint folder's ``config.json`` says: enough to rebuild the network and its input."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal["agentvln-learned-detector"] = FORMAT
    version: int
    categories: list[str] = Field(min_length=2, description="output channel -> label; index 0 is background")
    input_width: int = Field(ge=16, le=1280, description="frames are resized to this before the network")
    input_height: int = Field(ge=16, le=1280)
    mean: tuple[float, float, float] = Field(description="RGB (0..1) mean subtracted per channel")
    std: tuple[float, float, float]
    max_depth: float = Field(gt=0, description="depth (metres) is clipped to this and divided by it; 0: no reading")
    width: int = Field(ge=4, le=256, description="channels of the first block (then 2x, 4x)")
    trained: dict[str, Any] = Field(default_factory=dict, description="how it was made: scenes, frames, epochs, seed")

    @model_validator(mode="after")
    def _shape(self) -> CheckpointConfig:
        if self.categories[0] != BACKGROUND:
            raise ValueError(f"categories[0] must be {BACKGROUND!r}, got {self.categories[0]!r}")
        if self.input_width % 8 or self.input_height % 8:
            raise ValueError(f"input size {self.input_width}x{self.input_height} must be a multiple of 8 (three poolings)")
        if any(s <= 0 for s in self.std):
            raise ValueError("std must be positive")
        return self


def check_checkpoint(path: Path) -> CheckpointConfig:
    """The folder's config, checked without torch: a folder, a readable config of this format and
    version, a weights file. Each failure names what is wrong and how to make a good folder."""
    path = Path(path).expanduser()
    hint = "make one with: agentvln perception train --out <folder>"
    if not path.is_dir():
        raise ValueError(f"detector_model_path {str(path)!r} is not a folder ({hint})")
    try:
        raw = json.loads((path / CONFIG).read_text())
    except FileNotFoundError:
        raise ValueError(f"{path} has no {CONFIG}: not a learned detector checkpoint ({hint})") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}/{CONFIG} cannot be read: {exc}") from None
    found = raw.get("format") if isinstance(raw, dict) else None
    if found != FORMAT:
        raise ValueError(f"{path}/{CONFIG} is not a {FORMAT} config (format {found!r})")
    if raw.get("version") != VERSION:
        raise ValueError(f"{path} is a version {raw.get('version')!r} checkpoint; this AgentVLN reads version {VERSION} "
                         f"(retrain: {hint})")
    try:
        config = CheckpointConfig.model_validate(raw)
    except ValidationError as exc:
        raise ValueError(f"{path}/{CONFIG} is invalid: {exc}") from None
    if not (path / WEIGHTS).is_file():
        raise ValueError(f"{path} has no {WEIGHTS} (the weights; {hint})")
    return config


def save_config(folder: Path, config: CheckpointConfig) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CONFIG).write_text(config.model_dump_json(indent=2) + "\n")


class LearnedDetector(Detector):
    """``segnet.SegNet`` from a checkpoint folder: label image -> connected components -> detections.

    Loaded when the service starts and run once on a blank frame there, so weights that do not fit the
    config stop the service at start-up. Calls are serialised (one model).
    """

    name = "learned"
    needs_instances = False

    def __init__(self, folder: Path, *, threshold: float = 0.5, min_area: int = 4, max_objects: int = 20) -> None:
        import torch

        from agentvln.services.perception.segnet import load_model

        started = time.perf_counter()
        self.folder = Path(folder)
        self.config = check_checkpoint(self.folder)
        self.threshold, self.min_area, self.max_objects = threshold, min_area, max_objects
        try:
            self.model = load_model(self.folder / WEIGHTS, self.config)
        except Exception as exc:  # torch's unpickling, shape and key errors: a folder that does not load
            raise ValueError(f"{self.folder}/{WEIGHTS} does not load into the network its config describes: "
                             f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}") from None
        self._torch = torch
        self._lock = threading.Lock()
        self.probabilities(np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64), np.float32))
        log.info("learned detector from %s (%d categories, %dx%d input) in %.1f s", self.folder,
                 len(self.config.categories) - 1, self.config.input_width, self.config.input_height,
                 time.perf_counter() - started)

    @classmethod
    def from_settings(cls, settings: PerceptionSettings) -> LearnedDetector:
        if settings.detector_model_path is None:  # the settings refuse this; a hand-made settings object may not
            raise ValueError("the learned detector needs detector_model_path")
        return cls(settings.detector_model_path, threshold=settings.detector_threshold,
                   max_objects=settings.detector_max_objects)

    def probabilities(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Softmax per category at the network's input size (C x h x w float32)."""
        from agentvln.services.perception.segnet import encode

        x = self._torch.from_numpy(encode(rgb, depth, self.config)[None])
        with self._lock, self._torch.inference_mode():
            logits = self.model(x)[0]
        return self._torch.softmax(logits, dim=0).numpy()

    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None,
               labels: list[str] | None = None) -> list[Detection]:
        """Each connected part of a category's pixels whose mean probability reaches the threshold."""
        probs = self.probabilities(frame.rgb, frame.depth)
        found = components(probs, self.config.categories, self.threshold, self.min_area)
        h, w = frame.depth.shape
        out = []
        for label, small, score in found[: self.max_objects * 3]:
            mask = cv2.resize(small.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            if not len(rows):
                continue
            window = (slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1))
            part = mask[window]
            depth = frame.depth[window]
            part &= np.isfinite(depth) & (depth > 0)
            if part.any():
                out.append(measure_mask(frame, part, label, None, self.name, window=window, score=round(score, 4)))
        out.sort(key=lambda d: -(d.score or 0.0))
        return sorted(out[: self.max_objects], key=lambda d: d.distance)


def components(probs: np.ndarray, categories: list[str], threshold: float,
               min_area: int) -> list[tuple[str, np.ndarray, float]]:
    """(label, mask at the probabilities' size, mean probability) of each connected part of the argmax
    label image, best score first; background, parts under ``min_area`` pixels and under ``threshold``
    left out."""
    best = probs.argmax(axis=0)
    out = []
    for k in np.unique(best):
        if k == 0:
            continue
        count, parts, stats, _ = cv2.connectedComponentsWithStats((best == k).astype(np.uint8), connectivity=8)
        for i in range(1, count):
            if stats[i, cv2.CC_STAT_AREA] < min_area:
                continue
            mask = parts == i
            score = float(probs[k][mask].mean())
            if score >= threshold:
                out.append((categories[int(k)], mask, score))
    return sorted(out, key=lambda t: -t[2])


learned = SettingsFactory(LearnedDetector.from_settings)
"""The ``learned`` entry of the ``detectors`` registry: made from the perception settings."""

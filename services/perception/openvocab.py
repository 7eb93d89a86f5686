"""An open-vocabulary detector for real robots: OWLv2 through transformers, loaded from a local folder.

The simulator's detector reads the renderer's instance ids, which no camera has. On a robot
``detector = owlv2`` with ``detector_model_path`` a local OWLv2 checkpoint folder (the same offline rules
as the brain's model: a folder on disk, ``local_files_only``, ``HF_HUB_OFFLINE``; a hub id is refused).
It is queried with text: the labels asked for (``measure`` by label passes its one, ``detect`` its
``labels``) or, when all objects are asked for, the category vocabulary (``detector_labels`` to change).

A box becomes a mask by depth inside the box (``detector_mask = depth``, the default): the box's pixels
within ``detector_depth_band`` metres of the median depth of its central half, the connected part of
them the centre falls in. A whole-box mask (``box``) mixes in what is behind the object - the wall seen
past a chair's legs, the floor beside a lamp - which pulls the median depth (the distance ``measure``
answers) and the colour names towards the background.

Nothing heavy is imported at module level: the settings check (``check_model_folder``) runs without torch.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from agentvln.services.perception.detect import Detection, Detector, QueryRejected, SettingsFactory, measure_mask
from agentvln.shared.contracts.vocabulary import OBJECT_WORDS, known_labels
from agentvln.shared.messages import RGBDFrame

if TYPE_CHECKING:
    from agentvln.services.perception.settings import PerceptionSettings

log = logging.getLogger(__name__)

MODEL_TYPES = ("owlv2",)
MAX_QUERIES = 100  # text queries in one call (each is a text-encoder row; a request naming more is refused)
WEIGHTS = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json")
DOWNLOAD_HINT = ("on a machine with internet: huggingface-cli download google/owlv2-base-patch16-ensemble "
                 "--local-dir owlv2-base-patch16-ensemble, then copy the folder to the robot")


def check_model_folder(path: Path) -> Path:
    """A local OWLv2 folder (config, weights, tokenizer, image processor), checked without importing torch.

    Run by the settings, so a wrong path stops the service at start-up with what is missing, never at
    the first ``detect``. A hub id such as ``google/owlv2-base-patch16-ensemble`` is not a folder here
    and is refused: nothing is downloaded.
    """
    path = Path(path).expanduser()
    if not path.is_dir():
        raise ValueError(f"detector_model_path {str(path)!r} is not a folder (a hub id is never downloaded; "
                         f"{DOWNLOAD_HINT})")
    try:
        config = json.loads((path / "config.json").read_text())
    except FileNotFoundError:
        raise ValueError(f"{path} has no config.json: not a transformers model folder ({DOWNLOAD_HINT})") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}/config.json cannot be read: {exc}") from None
    model_type = config.get("model_type") if isinstance(config, dict) else None
    if model_type not in MODEL_TYPES:
        raise ValueError(f"{path} holds a {model_type!r} model, not OWLv2 (model_type {' or '.join(MODEL_TYPES)})")
    missing = []
    if not any((path / name).is_file() for name in WEIGHTS):
        missing.append("weights (" + " or ".join(WEIGHTS) + ")")
    if not ((path / "tokenizer.json").is_file() or ((path / "vocab.json").is_file() and (path / "merges.txt").is_file())):
        missing.append("the tokenizer (tokenizer.json, or vocab.json and merges.txt)")
    if not ((path / "preprocessor_config.json").is_file() or (path / "processor_config.json").is_file()):
        missing.append("the image processor (preprocessor_config.json)")
    if missing:
        raise ValueError(f"{path} is an incomplete OWLv2 folder: missing {', '.join(missing)} ({DOWNLOAD_HINT})")
    return path


def load_owlv2(folder: Path, device: str = "auto") -> tuple[Any, Any, str]:
    """Processor, model and device from a local folder only (no hub: offline set, ``local_files_only``).

    fp16 on a GPU (OWLv2's usual inference precision), fp32 on the CPU. The processor's image processor
    is the PIL one where torchvision does not work (these machines), the torchvision one where it does.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before transformers is first imported: no hub lookups at all
    try:
        import torch
        from transformers import Owlv2ForObjectDetection, Owlv2Processor
    except ImportError as exc:
        raise ValueError(f"the owlv2 detector needs torch and transformers (pip install '.[vlm]'; the Jetson image "
                         f"has them): {exc}") from None

    folder = check_model_folder(folder)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dtype = torch.float16 if device.startswith("cuda") else torch.float32
    processor = Owlv2Processor.from_pretrained(folder, local_files_only=True)
    model = Owlv2ForObjectDetection.from_pretrained(folder, local_files_only=True, dtype=dtype)
    return processor, model.to(device).eval(), device


def default_labels() -> list[str]:
    """The category vocabulary as text queries: each category's own word ("coffee table")."""
    return [words[0] for words in OBJECT_WORDS.values()]


def label_for(query: str) -> str:
    """What a detection of ``query`` is called: its category when the vocabulary knows the word
    (couch -> sofa, chairs -> chair), else the free text itself ("red mug")."""
    known = known_labels()
    if query in known:
        return known[query]
    if query.endswith("s") and query[:-1] in known:
        return known[query[:-1]]
    return query


def box_mask(frame: RGBDFrame, box: tuple[int, int, int, int], mode: str = "depth",
             band: float = 0.5) -> tuple[np.ndarray, tuple[slice, slice]] | None:
    """The object's pixels inside an inclusive (u0, v0, u1, v1) box: a mask over the box and the box as
    (row, column) slices; None when the box has no valid depth (nothing to place it with).

    ``box``: every pixel of the box with valid depth. ``depth``: those within ``band`` metres of the
    median depth of the box's central half (the object fills the middle of its own box), and of them the
    connected part with most pixels in that centre (not a patch of wall at the same depth).
    """
    u0, v0, u1, v1 = box
    window = (slice(v0, v1 + 1), slice(u0, u1 + 1))
    depth = frame.depth[window]
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return None
    if mode == "box":
        return valid, window
    h, w = depth.shape
    centre = (slice(h // 4, max(h // 4 + 1, 3 * h // 4)), slice(w // 4, max(w // 4 + 1, 3 * w // 4)))
    inner = depth[centre][valid[centre]]
    d0 = float(np.median(inner if inner.size else depth[valid]))
    near = valid & (np.abs(np.where(valid, depth, d0) - d0) <= band)
    count, parts = cv2.connectedComponents(near.astype(np.uint8), connectivity=8)
    if count > 2:  # background 0 and more than one part: keep the part the centre is mostly made of
        in_centre = np.bincount(parts[centre].ravel(), minlength=count)
        in_centre[0] = 0
        best = int(np.argmax(in_centre)) if in_centre.any() else int(np.argmax(np.bincount(parts.ravel())[1:]) + 1)
        near = parts == best
    return near, window


def nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy per-class non-maximum suppression, best score first (numpy: no torchvision).

    A box is dropped when it overlaps a better one of the same class by more than ``iou``; ``iou`` 1
    keeps every box.
    """
    order = np.argsort(-scores, kind="stable")
    area = (boxes[:, 2] - boxes[:, 0] + 1) * (boxes[:, 3] - boxes[:, 1] + 1)
    keep: list[int] = []
    for i in order:
        kept = np.array([k for k in keep if classes[k] == classes[i]], dtype=int)
        if kept.size:
            x0 = np.maximum(boxes[kept, 0], boxes[i, 0])
            y0 = np.maximum(boxes[kept, 1], boxes[i, 1])
            x1 = np.minimum(boxes[kept, 2], boxes[i, 2])
            y1 = np.minimum(boxes[kept, 3], boxes[i, 3])
            inter = np.clip(x1 - x0 + 1, 0, None) * np.clip(y1 - y0 + 1, 0, None)
            if (inter / (area[kept] + area[i] - inter) > iou).any():
                continue
        keep.append(int(i))
    return np.array(keep, dtype=int)


class OwlV2Detector(Detector):
    """OWLv2 (``Owlv2ForObjectDetection``) queried with text, its boxes turned into depth masks.

    Loaded once, when the service starts, and run once on a blank image there, so a folder that does
    not load or run stops the service at start-up. Calls are serialised (one model, one worker at a time).
    """

    name = "owlv2"
    needs_instances = False

    def __init__(self, folder: Path, *, device: str = "auto", threshold: float = 0.2, nms_iou: float = 0.3,
                 max_objects: int = 20, mask: str = "depth", depth_band: float = 0.5,
                 prompt: str = "a photo of a {}", labels: Sequence[str] | None = None) -> None:
        started = time.perf_counter()
        self.folder = Path(folder)
        self.processor, self.model, self.device = load_owlv2(self.folder, device)
        self.threshold, self.nms_iou, self.max_objects = threshold, nms_iou, max_objects
        self.mask, self.depth_band, self.prompt = mask, depth_band, prompt
        self.text_positions = int(self.model.config.text_config.max_position_embeddings)
        self.labels = list(labels) if labels else default_labels()
        self._lock = threading.Lock()
        self._queries(self.labels)  # the configured labels must fit the text encoder too
        self._infer(np.zeros((32, 32, 3), np.uint8), [self.prompt.format(self.labels[0])])
        log.info("owlv2 detector from %s on %s in %.1f s", self.folder, self.device, time.perf_counter() - started)

    @classmethod
    def from_settings(cls, settings: PerceptionSettings) -> OwlV2Detector:
        if settings.detector_model_path is None:  # the settings refuse this; a hand-made settings object may not
            raise ValueError("the owlv2 detector needs detector_model_path")
        return cls(settings.detector_model_path, device=settings.detector_device,
                   threshold=settings.detector_threshold, nms_iou=settings.detector_nms_iou,
                   max_objects=settings.detector_max_objects, mask=settings.detector_mask,
                   depth_band=settings.detector_depth_band, prompt=settings.detector_prompt,
                   labels=settings.detector_labels)

    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None,
               labels: list[str] | None = None) -> list[Detection]:
        """The objects the queries find, nearest first: scored, suppressed, masked by depth, measured."""
        queries = self._queries(labels if labels else self.labels)
        boxes, scores, which = self._infer(frame.rgb, [p for p, _ in queries])
        names = np.array([label for _, label in queries])
        keep = scores >= self.threshold
        boxes, scores, classes = boxes[keep], scores[keep], names[which[keep]]
        out = []
        for i in nms(boxes, scores, classes, self.nms_iou):
            found = box_mask(frame, tuple(int(c) for c in boxes[i]), self.mask, self.depth_band)  # type: ignore[arg-type]
            if found is None or not found[0].any():
                continue
            out.append(measure_mask(frame, found[0], str(classes[i]), None, self.name, window=found[1],
                                    score=round(float(scores[i]), 4)))
            if len(out) >= self.max_objects:
                break
        return sorted(out, key=lambda d: d.distance)

    def _queries(self, labels: Sequence[str]) -> list[tuple[str, str]]:
        """(prompt, detection label) for each label; a label the text encoder cannot take is refused."""
        if len(labels) > MAX_QUERIES:
            raise QueryRejected(f"{len(labels)} labels; at most {MAX_QUERIES} in one call")
        out = []
        for label in labels:
            text = " ".join(str(label).replace("_", " ").lower().split())
            if not text:
                raise QueryRejected(f"an empty label ({label!r}) cannot be a text query")
            prompt = self.prompt.format(text)
            tokens = len(self.processor.tokenizer(prompt)["input_ids"])
            if tokens > self.text_positions:
                raise QueryRejected(f"the label {label!r} is too long: the prompt {prompt!r} is {tokens} tokens, "
                                    f"the detector's text encoder takes at most {self.text_positions}")
            out.append((prompt, label_for(text)))
        return out

    def _infer(self, rgb: np.ndarray, prompts: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every predicted box (inclusive pixel corners, clipped to the image), its best score and query."""
        import torch
        from PIL import Image

        h, w = rgb.shape[:2]
        inputs = self.processor(text=[prompts], images=[Image.fromarray(np.ascontiguousarray(rgb, np.uint8))],
                                return_tensors="pt", padding="max_length", max_length=self.text_positions)
        inputs = {k: v.to(self.device) for k, v in inputs.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(self.model.dtype)
        with self._lock, torch.inference_mode():
            outputs = self.model(**inputs)
        probs = torch.sigmoid(outputs.logits[0].float()).cpu().numpy()  # boxes x queries
        cx, cy, bw, bh = (outputs.pred_boxes[0].float().cpu().numpy() * max(h, w)).T  # the image is padded square
        corners = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        inside = (corners[:, 2] >= 0) & (corners[:, 0] <= w - 1) & (corners[:, 3] >= 0) & (corners[:, 1] <= h - 1)
        corners = np.clip(np.rint(corners), 0, [w - 1, h - 1, w - 1, h - 1]).astype(int)
        scores = np.where(inside, probs.max(axis=1), -1.0)  # a box in the padding below or beside the image: none
        return corners, scores, probs.argmax(axis=1)


owlv2 = SettingsFactory(OwlV2Detector.from_settings)
"""The ``owlv2`` entry of the ``detectors`` registry: made from the perception settings."""

"""A decision's model input, built in one place: the dataset export, the trainer and the brain's
transformers backend all turn the same recorded quantities into the chat turn with these functions.

A checkpoint reads at deployment what it was trained on only if every step from the recorded
quantities to the token ids is the same: the prompt text (the dialect's builder, from the
instruction as given and the candidates' integer pixels), the order of the frames (history oldest
first, then the current one), each frame's pixel budget, the chat template and the truncation.
``ModelInput`` is those quantities with the frames by reference (a file, or a recorded frame);
``chat_messages`` builds the turn; ``tokenize`` applies the template with the truncation.

The budgets are ``InputBudgets``: the official checkpoint's by default (every frame at its own size,
4096-token truncation); ``agentvln train`` saves the ones it trained with beside the weights
(``agentvln-training.json``), and the brain reads them when it loads that folder.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field

log = logging.getLogger(__name__)

IMAGE = "<image>"
OFFICIAL_MAX_LENGTH = 4096
"""The official processor call: ``truncation=True, max_length=4096``, in training and at inference."""
TRAINING_FILE = "agentvln-training.json"
"""Written by ``agentvln train`` beside the weights: the training config, budgets included."""


class InputBudgets(BaseModel):
    """Pixels per frame and tokens per prompt. None: no limit of ours (the processor's own min/max still
    apply: the official one keeps a 640x480 frame at 644x476, 391 tokens for Qwen2.5-VL)."""

    current_max_pixels: int | None = Field(default=None, ge=28 * 28, description="the current frame")
    history_max_pixels: int | None = Field(default=None, ge=28 * 28, description="each history frame")
    max_length: int | None = Field(default=OFFICIAL_MAX_LENGTH, ge=64,
                                   description="tokens; longer inputs are truncated (None: never)")

    def pixels(self, n: int) -> list[int | None]:
        """The budget of each of ``n`` frames: history frames, then the current one (last)."""
        return [self.current_max_pixels if i == n - 1 else self.history_max_pixels for i in range(n)]

    @classmethod
    def of_checkpoint(cls, folder: Path) -> InputBudgets | None:
        """The budgets a checkpoint was trained with (its ``agentvln-training.json``), or None (not ours)."""
        path = Path(folder) / TRAINING_FILE
        if not path.is_file():
            return None
        try:
            saved = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read {path}: {exc}") from None
        if not isinstance(saved, dict):
            raise ValueError(f"{path} is not a JSON object")
        return cls.model_validate({k: saved[k] for k in cls.model_fields if k in saved})


class ModelInput(BaseModel):
    """What the model is shown at one decision, as recorded quantities; the frames by reference.

    ``prompt`` is the dialect's user text, rendered from ``instruction`` (verbatim) and ``candidates``
    (integer pixels, as the official prompt writes them), with ``<image>`` where each frame goes:
    ``history`` (oldest first), then ``current``. A reference is a path relative to the folder that
    holds the frames (the export's ``images/``, a brain recording's task folder).
    """

    dialect: Literal["agentvln", "tools"] = "agentvln"
    instruction: str
    candidates: list[tuple[int, int]] = Field(default_factory=list, description="(u, v), int-truncated")
    system: str | None = None
    prompt: str
    history: list[str] = Field(default_factory=list, description="frame references, oldest first")
    current: str = Field(description="the current frame's reference")
    tools: list[dict[str, Any]] | None = None

    @property
    def frames(self) -> list[str]:
        """Every frame's reference in the prompt's ``<image>`` order."""
        return [*self.history, self.current]


def candidate_pixels(pixels: Sequence[tuple[float, float]]) -> list[tuple[int, int]]:
    """Candidate pixels as the official code formats and stores them: truncated with ``int()``."""
    return [(int(u), int(v)) for u, v in pixels]


def fit_pixels(rgb: np.ndarray, max_pixels: int | None) -> Any:
    """A PIL image no larger than ``max_pixels`` (aspect kept; None: as it is)."""
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(rgb))
    w, h = image.size
    if max_pixels is not None and w * h > max_pixels:
        scale = math.sqrt(max_pixels / (w * h))
        image = image.resize((max(28, int(w * scale)), max(28, int(h * scale))), Image.Resampling.BILINEAR)
    return image


def read_frame(path: Path) -> np.ndarray:
    """A stored frame as RGB uint8 (PNG is lossless: the pixels the brain saw)."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def content(prompt: str, images: Sequence[Any]) -> list[dict[str, Any]]:
    """Text and image parts in the prompt's ``<image>`` order (the official user content)."""
    pieces = prompt.split(IMAGE)
    if len(pieces) - 1 != len(images):
        raise ValueError(f"the prompt has {len(pieces) - 1} {IMAGE} markers for {len(images)} images")
    parts: list[dict[str, Any]] = []
    for i, text in enumerate(pieces):
        if text:
            parts.append({"type": "text", "text": text})
        if i < len(images):
            parts.append({"type": "image", "image": images[i]})
    return parts


def chat_messages(prompt: str, images: Sequence[Any], system: str | None = None,
                  answer: str | None = None) -> list[dict[str, Any]]:
    """One user turn (after the system message, if any), and the assistant's answer when training."""
    messages: list[dict[str, Any]] = [{"role": "system", "content": system}] if system else []
    messages.append({"role": "user", "content": content(prompt, images)})
    if answer is not None:
        messages.append({"role": "assistant", "content": answer})
    return messages


def fitted(frames: Sequence[np.ndarray], budgets: InputBudgets) -> list[Any]:
    """The frames as the model is shown them: each within its budget (the current frame is the last)."""
    return [fit_pixels(rgb, budget) for rgb, budget in zip(frames, budgets.pixels(len(frames)), strict=True)]


def model_messages(inp: ModelInput, frames: Sequence[np.ndarray], budgets: InputBudgets,
                   answer: str | None = None) -> list[dict[str, Any]]:
    """The chat turn of a recorded input, its frames' pixels given in ``inp.frames`` order."""
    return chat_messages(inp.prompt, fitted(frames, budgets), inp.system, answer)


def tokenize(processor: Any, messages: list[dict[str, Any]], budgets: InputBudgets,
             tools: list[dict[str, Any]] | None = None, generation: bool = True) -> Any:
    """The processor's tensors for ``messages`` with the budgets' truncation (the official call's)."""
    extra: dict[str, Any] = {}
    if budgets.max_length is not None:
        extra = {"processor_kwargs": {"truncation": True, "max_length": budgets.max_length}}
    return processor.apply_chat_template(messages, tools=tools, add_generation_prompt=generation, tokenize=True,
                                         return_dict=True, return_tensors="pt", **extra)

"""Qwen2.5-VL / Qwen3-VL from a local folder through transformers, as the brain's policy.

The prompt's ``<image>`` markers become image parts in order (history, then the current frame), as the
official code builds its single user turn. History frames are downscaled to a smaller pixel budget
than the current frame, which is what bounds the visual tokens of a 9-image prompt. Greedy decoding,
128 new tokens (the official settings); bf16 on a GPU, fp32 on the CPU. Not yet: caching each frame's
vision features across decisions (the history is re-encoded every call).
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np

from agentvln.services.brain.backends.base import DecisionInput


def fit_pixels(rgb: np.ndarray, max_pixels: int) -> Any:
    """A PIL image no larger than ``max_pixels`` (aspect kept)."""
    from PIL import Image

    image = Image.fromarray(rgb)
    w, h = image.size
    if w * h > max_pixels:
        scale = math.sqrt(max_pixels / (w * h))
        image = image.resize((max(28, int(w * scale)), max(28, int(h * scale))), Image.BILINEAR)
    return image


class TransformersPolicy:
    name = "transformers"

    def __init__(self, folder: Path, device: str = "auto", max_new_tokens: int = 128,
                 current_max_pixels: int = 640 * 480, history_max_pixels: int = 128 * 28 * 28) -> None:
        from agentvln.services.brain.vlm.loader import load_model, load_processor

        self.processor = load_processor(Path(folder))
        self.model, self.device = load_model(Path(folder), device)
        self.max_new_tokens = max_new_tokens
        self.current_max_pixels = current_max_pixels
        self.history_max_pixels = history_max_pixels

    async def decide(self, inp: DecisionInput) -> str:
        return await asyncio.to_thread(self.generate, inp)

    def messages(self, inp: DecisionInput) -> list[dict[str, Any]]:
        pieces = inp.prompt.split("<image>")
        if len(pieces) - 1 != len(inp.images):
            raise ValueError(f"the prompt has {len(pieces) - 1} <image> markers for {len(inp.images)} images")
        content: list[dict[str, Any]] = []
        last = len(inp.images) - 1
        for i, text in enumerate(pieces):
            if text:
                content.append({"type": "text", "text": text})
            if i <= last:
                budget = self.current_max_pixels if i == last else self.history_max_pixels
                content.append({"type": "image", "image": fit_pixels(inp.images[i], budget)})
        messages: list[dict[str, Any]] = [{"role": "system", "content": inp.system}] if inp.system else []
        return [*messages, {"role": "user", "content": content}]

    def generate(self, inp: DecisionInput) -> str:
        import torch

        inputs = self.processor.apply_chat_template(
            self.messages(inp), tools=inp.tools, add_generation_prompt=True, tokenize=True, return_dict=True,
            return_tensors="pt").to(self.device)
        with torch.inference_mode():
            out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        new = out[0, inputs["input_ids"].shape[1]:]
        return str(self.processor.decode(new, skip_special_tokens=True)).strip()

"""Qwen2.5-VL / Qwen3-VL from a local folder through transformers, as the brain's policy.

The chat turn, the frames' pixel budgets and the truncation are ``shared/model_input.py``'s, the
code the dataset export and ``agentvln train`` use: a checkpoint is shown at deployment what it was
trained on. The budgets are the checkpoint's (``agentvln-training.json``, written by ``agentvln
train``), else the official ones (every frame at its own size, 4096-token truncation); a brain
setting overrides them, with a warning when that differs from training. Greedy decoding, 128 new
tokens (the official settings); bf16 on a GPU, fp32 on the CPU.

Consecutive decisions share most history frames, so each frame's vision-encoder output is cached by
its content and pixel budget (``vlm/vision_cache.py``, ``vision_cache_frames`` entries, LRU): a frame
seen before is neither resized, preprocessed nor encoded again, and the model gets the cached
features through ``mm_encoder_outputs``. ``vision_cache_frames=0`` runs the plain processor path.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agentvln.services.brain.backends.base import Backend, DecisionInput, PolicyReply, backends
from agentvln.shared.contracts.brain import PolicyCallInfo
from agentvln.shared.model_input import InputBudgets, chat_messages, fit_pixels, fitted, tokenize

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings

log = logging.getLogger(__name__)
TEXT_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids", "image_grid_thw")
__all__ = ["TransformersPolicy", "fit_pixels", "resolve_budgets"]  # fit_pixels: its home is shared/model_input


class TransformersPolicy:
    name = "transformers"
    needs_depth = False  # a VLM is shown colour only

    def __init__(self, folder: Path, device: str = "auto", max_new_tokens: int = 128,
                 budgets: InputBudgets | None = None, vision_cache_frames: int = 128) -> None:
        from agentvln.services.brain.vlm.loader import load_model, load_processor

        model, device = load_model(Path(folder), device)
        self._setup(model, load_processor(Path(folder)), device, max_new_tokens,
                    budgets if budgets is not None else InputBudgets.of_checkpoint(Path(folder)) or InputBudgets(),
                    vision_cache_frames)

    @classmethod
    def from_loaded(cls, model: Any, processor: Any, device: str, max_new_tokens: int = 128,
                    budgets: InputBudgets | None = None, vision_cache_frames: int = 128) -> TransformersPolicy:
        """A policy around a model and processor already in memory (benchmarks, tests)."""
        policy = cls.__new__(cls)
        policy._setup(model, processor, device, max_new_tokens, budgets or InputBudgets(), vision_cache_frames)
        return policy

    def _setup(self, model: Any, processor: Any, device: str, max_new_tokens: int, budgets: InputBudgets,
               vision_cache_frames: int) -> None:
        from agentvln.services.brain.vlm.vision_cache import CachedVisionEncoder

        self.model, self.processor, self.device = model, processor, device
        self.max_new_tokens = max_new_tokens
        self.input_budgets = budgets
        self.vision: CachedVisionEncoder | None = None
        if vision_cache_frames > 0:
            if CachedVisionEncoder.supports(model):
                self.vision = CachedVisionEncoder(model, vision_cache_frames)
            else:
                log.warning("vision-feature cache off: not verified for model type %r",
                            getattr(model.config, "model_type", None))
        self.skip_processor = True  # cached frames skip the image processor; checked against it on the first call
        self._checked = False
        self.last_call: dict[str, Any] = {}  # the latest call's images, cache hits and phase times

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        text = await asyncio.to_thread(self.generate, inp)
        return PolicyReply(text, PolicyCallInfo.model_validate(self.last_call))

    def budgets(self, inp: DecisionInput) -> list[int | None]:
        """Pixel budget per image: history frames, then the current frame (last)."""
        return self.input_budgets.pixels(len(inp.images))

    def messages(self, inp: DecisionInput, images: Sequence[Any] | None = None) -> list[dict[str, Any]]:
        """The chat turn (shared/model_input's, as training builds it); ``images`` overrides the fitted
        frames (placeholders when only the text is rendered)."""
        if images is None:
            images = fitted(inp.images, self.input_budgets)
        return chat_messages(inp.prompt, images, inp.system)

    def model_inputs(self, inp: DecisionInput) -> dict[str, Any]:
        """The keyword arguments of ``model.generate`` / ``model(...)`` for this decision (before decoding options)."""
        if self.vision is None or not inp.images:
            self.last_call = {"images": len(inp.images), "encoded": len(inp.images)}
            return dict(self._processed(self.messages(inp), inp))
        return self._cached_inputs(inp)

    def generate(self, inp: DecisionInput) -> str:
        import torch

        started = time.perf_counter()
        with torch.inference_mode():
            inputs = self.model_inputs(inp)
            prepared = time.perf_counter()
            out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        new = out[0, inputs["input_ids"].shape[1]:]
        self.last_call.update(prepare_s=prepared - started, generate_s=time.perf_counter() - prepared,
                              new_tokens=int(new.shape[0]))
        if self.vision is not None:
            stats = self.last_call["cache"] = self.vision.cache.stats()
            log.info("policy: %d images, %d encoded; prepare %.3f s, generate %.3f s; vision cache %d/%d frames, "
                     "%d hits, %d misses", self.last_call["images"], self.last_call["encoded"],
                     self.last_call["prepare_s"], self.last_call["generate_s"], stats["frames"],
                     stats["max_frames"], stats["hits"], stats["misses"])
        return str(self.processor.decode(new, skip_special_tokens=True)).strip()

    def _processed(self, messages: list[dict[str, Any]], inp: DecisionInput) -> Any:
        return tokenize(self.processor, messages, self.input_budgets, tools=inp.tools).to(self.device)

    def _cached_inputs(self, inp: DecisionInput) -> dict[str, Any]:
        """Cached frames' features reused; only the misses resized, preprocessed and encoded (in one batch)."""
        import torch

        from agentvln.services.brain.vlm.vision_cache import expand_prompt, frame_key

        assert self.vision is not None
        cache = self.vision.cache
        frames = list(zip(inp.images, self.budgets(inp), strict=True))
        keys = [frame_key(rgb, budget) for rgb, budget in frames]
        found = [cache.get(key) for key in keys]
        missing = [i for i, f in enumerate(found) if f is None]
        check = self.skip_processor and not self._checked
        full = None
        if check or not self.skip_processor:
            full = self._processed(self.messages(inp), inp)
        if missing:
            started = time.perf_counter()
            if self.skip_processor:
                px = self.processor(images=[fit_pixels(*frames[i]) for i in missing], return_tensors="pt")
                pixel_values, grids = px["pixel_values"], px["image_grid_thw"]
            else:  # the processor's rows of the missing images
                assert full is not None
                sizes = full["image_grid_thw"].prod(-1).tolist()
                rows = torch.split(full["pixel_values"], sizes)
                pixel_values = torch.cat([rows[i] for i in missing])
                grids = full["image_grid_thw"][missing]
            encoded = self.vision.encode(pixel_values.to(self.device), grids.to(self.device))
            for i, features in zip(missing, encoded, strict=True):
                found[i] = features
                cache.put(keys[i], features)
            self.last_call = {"encode_s": time.perf_counter() - started}
        else:
            self.last_call = {"encode_s": 0.0}
        features = [f for f in found if f is not None]
        if self.skip_processor:
            text = self.processor.apply_chat_template(self.messages(inp, [None] * len(frames)), tools=inp.tools,
                                                      add_generation_prompt=True, tokenize=False)
            grid_thw = torch.tensor([f.grid_thw for f in features], dtype=torch.long)
            expanded = expand_prompt(self.processor, text, grid_thw, self.input_budgets.max_length)
            inputs = {k: v.to(self.device) for k, v in expanded.items()}
            if check:
                assert full is not None
                self._checked = True
                if not all(torch.equal(inputs[k], full[k]) for k in TEXT_KEYS):
                    log.warning("the expanded prompt differs from the processor's: every call now runs the "
                                "processor (vision features are still cached)")
                    self.skip_processor = False
                    inputs = {k: full[k] for k in TEXT_KEYS}
        else:
            assert full is not None
            inputs = {k: full[k] for k in TEXT_KEYS}
        self.last_call.update(images=len(frames), encoded=len(missing))
        return {**inputs, "mm_encoder_outputs": self.vision.outputs(features)}


def resolve_budgets(settings: BrainSettings) -> InputBudgets:
    """The checkpoint's training budgets (else the official ones), each brain setting given overriding its
    value - with a warning where that differs from what the checkpoint was trained with."""
    assert settings.model_path is not None
    trained = InputBudgets.of_checkpoint(settings.model_path)
    budgets = (trained or InputBudgets()).model_copy()
    for name, value in (("current_max_pixels", settings.current_max_pixels),
                        ("history_max_pixels", settings.history_max_pixels), ("max_length", settings.max_length)):
        if value is None:
            continue
        chosen = value or None  # 0: no limit
        if trained is not None and getattr(trained, name) != chosen:
            log.warning("%s is %s here but %s in training (%s): the model is shown inputs it was not trained on",
                        name, chosen, getattr(trained, name), settings.model_path)
        setattr(budgets, name, chosen)
    return InputBudgets.model_validate(budgets.model_dump())


def load(settings: BrainSettings) -> TransformersPolicy:
    """The model the settings name, for every task (the brain calls this on a worker thread, once)."""
    if settings.model_path is None:
        raise ValueError("the transformers backend needs AGENTVLN_BRAIN_MODEL_PATH")
    started = time.perf_counter()
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    budgets = resolve_budgets(settings)
    policy = TransformersPolicy(settings.model_path, settings.device, budgets=budgets,
                                vision_cache_frames=settings.vision_cache_frames)
    log.info("model %s loaded on %s in %.1f s; budgets %s", settings.model_path, policy.device,
             time.perf_counter() - started, budgets.model_dump())
    return policy


# torch and transformers are imported by the load, not by this module: the brain starts without them
backends.add("transformers", Backend(load=load))

"""Per-frame vision-encoder outputs, cached across decisions (the transformers backend).

Each decision shows up to 8 history frames and the current one, and consecutive decisions share
most history frames; without a cache the ViT re-encodes all of them at every call. The cache maps a
frame's content and pixel budget to what the vision tower returned for that one image (the merger
output, plus Qwen3-VL's deepstack features), and the model then gets them through transformers'
``mm_encoder_outputs`` instead of ``pixel_values``, so only new frames are resized, preprocessed and
encoded.

Why per-image outputs may be cached and concatenated (checked in transformers 5.27's
``modeling_qwen2_5_vl`` / ``modeling_qwen3_vl`` and ``vision_utils``): each image's patches are
contiguous in ``pixel_values``; the patch embedding is per patch; full attention runs within each
image (``cu_seqlens`` from ``image_grid_thw``), Qwen2.5-VL's windows are built per image and never
cross one, the merger mixes the 2x2 patch groups of one image, Qwen3-VL's position-embedding
interpolation is per grid, and rotary positions restart per image. So an image's output does not
depend on the images encoded beside it; the tests compare logits and greedy text with and without
the cache. Only the model types verified so (``VERIFIED_MODEL_TYPES``) use it.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

VERIFIED_MODEL_TYPES = frozenset({"qwen2_5_vl", "qwen3_vl"})


def frame_key(rgb: np.ndarray, max_pixels: int | None) -> bytes:
    """The cache key of one frame shown at one pixel budget: SHA-256 of its shape, dtype, budget and bytes.

    The budget is in the key because the same frame is encoded at the full budget while current and at
    the history budget afterwards. SHA-256 because it is the fastest exact digest here (SHA-NI: about
    1 ms for a 640x480 RGB frame).
    """
    digest = hashlib.sha256(f"{rgb.shape}|{rgb.dtype.str}|{max_pixels}|".encode())
    digest.update(np.ascontiguousarray(rgb).data)
    return digest.digest()


@dataclass(frozen=True)
class ImageFeatures:
    """What the vision tower returned for one image: its grid, the merger output and any deepstack features."""

    grid_thw: tuple[int, int, int]
    embeds: Any  # torch.Tensor (tokens, text hidden size), on the model's device
    deepstack: tuple[Any, ...] = ()  # Qwen3-VL: one (tokens, hidden) tensor per deepstack layer

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.embeds, *self.deepstack))


class VisionFeatureCache:
    """An LRU of ``ImageFeatures`` by ``frame_key``, bounded to ``max_frames`` entries, with counters."""

    def __init__(self, max_frames: int) -> None:
        if max_frames < 1:
            raise ValueError("max_frames must be at least 1")
        self.max_frames = max_frames
        self._entries: OrderedDict[bytes, ImageFeatures] = OrderedDict()
        self.hits = self.misses = self.evictions = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: bytes) -> bool:
        return key in self._entries

    def get(self, key: bytes) -> ImageFeatures | None:
        """The entry (now the most recently used), or None; counts a hit or a miss."""
        found = self._entries.get(key)
        if found is None:
            self.misses += 1
            return None
        self._entries.move_to_end(key)
        self.hits += 1
        return found

    def put(self, key: bytes, features: ImageFeatures) -> None:
        self._entries[key] = features
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_frames:
            self._entries.popitem(last=False)
            self.evictions += 1

    def clear(self) -> None:
        self._entries.clear()

    def stats(self) -> dict[str, int]:
        return {"frames": len(self._entries), "max_frames": self.max_frames, "hits": self.hits, "misses": self.misses,
                "evictions": self.evictions, "bytes": sum(e.nbytes for e in self._entries.values())}


class CachedVisionEncoder:
    """The model's vision tower behind a ``VisionFeatureCache``: encodes the misses, assembles ``mm_encoder_outputs``."""

    def __init__(self, model: Any, max_frames: int) -> None:
        self.model = model
        self.cache = VisionFeatureCache(max_frames)
        self._output_type: type | None = None  # the model's own output class (Qwen3-VL's has deepstack features)

    @staticmethod
    def supports(model: Any) -> bool:
        return getattr(model.config, "model_type", None) in VERIFIED_MODEL_TYPES

    def encode(self, pixel_values: Any, grid_thw: Any) -> list[ImageFeatures]:
        """Run the vision tower once on these images (patches concatenated, as the processor returns them)."""
        import torch

        with torch.no_grad():
            out = self.model.get_image_features(pixel_values, image_grid_thw=grid_thw, return_dict=True)
        self._output_type = type(out)
        deep = getattr(out, "deepstack_features", None) or []
        # clone: a split is a view that would keep the whole batch's tensor alive after its siblings go
        return [ImageFeatures(tuple(int(v) for v in grid_thw[i].tolist()), embeds.clone(),
                              tuple(layer[i].clone() for layer in deep))
                for i, embeds in enumerate(out.pooler_output)]

    def outputs(self, features: list[ImageFeatures]) -> dict[str, Any]:
        """``mm_encoder_outputs`` for the model's forward / generate: the images' features in prompt order."""
        if self._output_type is None:
            raise RuntimeError("no image was encoded yet")
        fields: dict[str, Any] = {"pooler_output": tuple(f.embeds for f in features)}
        if features and features[0].deepstack:
            fields["deepstack_features"] = [tuple(f.deepstack[layer] for f in features)
                                            for layer in range(len(features[0].deepstack))]
        return {"image": self._output_type(**fields)}


def expand_prompt(processor: Any, text: str, grid_thw: Any, max_length: int | None = None) -> dict[str, Any]:
    """The processor's text side without its image side: ``<|image_pad|>`` expanded per grid, tokenized.

    Mirrors ``ProcessorMixin.__call__`` with the processor's own ``replace_image_token``,
    ``get_text_with_replacements`` and ``create_mm_token_type_ids``, so cached frames need no
    preprocessing (the backend checks once that it equals the processor's output). ``max_length``
    truncates as the processor's ``truncation=True, max_length=...`` does.
    """
    import torch

    inputs = {"image_grid_thw": grid_thw}
    replacements = [processor.replace_image_token(inputs, image_idx=i) for i in range(len(grid_thw))]
    texts, _ = processor.get_text_with_replacements([text], replacements)
    tokenizer = processor.tokenizer
    bos = tokenizer.bos_token
    limit: dict[str, Any] = {"truncation": True, "max_length": max_length} if max_length is not None else {}
    encoded = tokenizer(texts, return_tensors="pt", add_special_tokens=not (bos is not None and text.startswith(bos)),
                        **limit)
    return {"input_ids": encoded["input_ids"], "attention_mask": encoded["attention_mask"],
            "mm_token_type_ids": torch.tensor(processor.create_mm_token_type_ids(encoded["input_ids"])),
            "image_grid_thw": grid_thw}

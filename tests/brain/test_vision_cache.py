"""The transformers backend's per-frame vision-feature cache: exact, hits, bounded (tiny Qwen2.5-VL and Qwen3-VL)."""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.dialects.agentvln import PromptBuilder, sample_history
from agentvln.services.brain.dialects.tools import DONE_TOOL, SYSTEM
from agentvln.services.brain.vlm.vision_cache import CachedVisionEncoder, ImageFeatures, VisionFeatureCache, frame_key

try:
    import torch
except ImportError:  # pragma: no cover - the README install has the [vlm] extra
    if os.environ.get("CI"):
        raise
    pytest.skip("the [vlm] extra (torch, transformers) is not installed", allow_module_level=True)

HISTORY = 8


@pytest.fixture(scope="module", params=["qwen2_5_vl", "qwen3_vl"])
def tiny_model(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen, build_tiny_qwen3_vl

    build = build_tiny_qwen if request.param == "qwen2_5_vl" else build_tiny_qwen3_vl
    return build(tmp_path_factory.mktemp(request.param))


def _policy(folder: Path, frames: int = 128):
    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy

    return TransformersPolicy(folder, device="cpu", max_new_tokens=12, vision_cache_frames=frames)


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(n)]


def _decisions(frames: list[np.ndarray], tools: bool = False) -> list[DecisionInput]:
    """One input per decision as the loop builds them: history sampled from the past frames, then the current one."""
    builder = PromptBuilder()
    out = []
    for n in range(len(frames)):
        history = [frames[i] for i in sample_history(n, HISTORY)]
        if tools:
            prompt = "These are your historical observations: " + "<image>" * len(history) + ". Current view: <image>."
            extra: dict = {"system": SYSTEM, "tools": [DONE_TOOL]}
        else:
            prompt, extra = builder.build("Walk past the sofa to the fridge", [(320, 400)], len(history)), {}
        out.append(DecisionInput(instruction="x", prompt=prompt, images=[*history, frames[n]], frame=None,  # type: ignore[arg-type]
                                 candidates=[], decision=n, client=None, **extra))  # type: ignore[arg-type]
    return out


class EncoderCalls:
    """Counts the vision tower's calls and the images it encoded in each."""

    def __init__(self, model) -> None:  # noqa: ANN001
        self.images: list[int] = []
        model.model.visual.register_forward_pre_hook(lambda _m, args, kwargs: self.images.append(
            int((kwargs.get("grid_thw") if "grid_thw" in kwargs else args[1]).shape[0])), with_kwargs=True)


def test_the_lru_is_bounded_and_counts() -> None:
    cache = VisionFeatureCache(2)
    entry = ImageFeatures((1, 2, 2), torch.zeros(1, 4))
    cache.put(b"a", entry)
    cache.put(b"b", entry)
    assert cache.get(b"a") is entry  # "a" is now the most recent
    cache.put(b"c", entry)
    assert len(cache) == 2 and b"b" not in cache and b"a" in cache and b"c" in cache
    assert cache.get(b"b") is None
    assert cache.stats() == {"frames": 2, "max_frames": 2, "hits": 1, "misses": 1, "evictions": 1, "bytes": 32}
    with pytest.raises(ValueError):
        VisionFeatureCache(0)


def test_the_key_is_the_content_and_the_budget() -> None:
    frame = _frames(1)[0]
    assert frame_key(frame, 1000) == frame_key(frame.copy(), 1000)
    assert frame_key(frame, 1000) != frame_key(frame, 2000)
    changed = frame.copy()
    changed[10, 10, 0] ^= 1
    assert frame_key(changed, 1000) != frame_key(frame, 1000)
    assert frame_key(frame[:, :, ::-1], 1000) != frame_key(frame, 1000)  # a view: its bytes in logical order


def test_only_verified_architectures_use_it() -> None:
    assert CachedVisionEncoder.supports(SimpleNamespace(config=SimpleNamespace(model_type="qwen2_5_vl")))
    assert not CachedVisionEncoder.supports(SimpleNamespace(config=SimpleNamespace(model_type="llava")))


@pytest.mark.parametrize("tools", [False, True], ids=["agentvln", "tools"])
@pytest.mark.timeout(360)  # 12 decisions, two models, four forwards each: minutes on a loaded 2-core machine
def test_same_logits_and_text_with_and_without_the_cache(tiny_model: Path, tools: bool) -> None:
    cached, plain = _policy(tiny_model), _policy(tiny_model, frames=0)
    assert cached.vision is not None and plain.vision is None
    calls = EncoderCalls(cached.model)
    seen: set[bytes] = set()
    for inp in _decisions(_frames(12), tools):
        keys = {frame_key(rgb, budget) for rgb, budget in zip(inp.images, cached.budgets(inp), strict=True)}
        new = len(keys - seen)
        seen |= keys
        before = len(calls.images)
        with torch.inference_mode():
            got = cached.model(**cached.model_inputs(inp)).logits
            want = plain.model(**plain.model_inputs(inp)).logits
        assert calls.images[before:] == ([new] if new else [])  # one call per decision, on the new frames only
        assert cached.last_call["encoded"] == new
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)  # bit-identical on this CPU
        before = len(calls.images)
        assert cached.generate(inp) == plain.generate(inp)
        assert len(calls.images) == before  # the same decision again: every frame cached
    assert cached.skip_processor  # the expanded prompt matched the processor's
    assert sum(calls.images) == len(seen) < 9 * 12
    stats = cached.vision.cache.stats()
    assert stats["misses"] == len(seen) and stats["hits"] > stats["misses"] and stats["evictions"] == 0


def test_cached_frames_are_not_resized_again(tiny_model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from agentvln.services.brain.backends import transformers_vlm
    from agentvln.shared import model_input

    policy = _policy(tiny_model)
    inp = _decisions(_frames(10))[-1]
    policy.generate(inp)
    resized: list[int] = []
    real = model_input.fit_pixels
    for module in (transformers_vlm, model_input):  # the backend's misses and the shared chat turn
        monkeypatch.setattr(module, "fit_pixels", lambda rgb, budget: resized.append(budget) or real(rgb, budget))
    policy.generate(inp)
    assert resized == [] and policy.last_call["encoded"] == 0 and policy.last_call["encode_s"] == 0.0


def test_eviction_keeps_the_bound_and_the_output(tiny_model: Path) -> None:
    cached, plain = _policy(tiny_model, frames=4), _policy(tiny_model, frames=0)
    for inp in _decisions(_frames(10, seed=1)):
        assert cached.generate(inp) == plain.generate(inp)
        assert len(cached.vision.cache) <= 4
    assert cached.vision.cache.evictions > 0


def test_a_prompt_expansion_mismatch_falls_back_to_the_processor(tiny_model: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    from agentvln.services.brain.vlm import vision_cache

    real = vision_cache.expand_prompt

    def wrong(processor, text, grid_thw, max_length=None):  # noqa: ANN001, ANN202 - a stand-in with one token off
        out = real(processor, text, grid_thw, max_length)
        out["input_ids"] = out["input_ids"].clone()
        out["input_ids"][0, 0] += 1
        return out

    monkeypatch.setattr(vision_cache, "expand_prompt", wrong)
    cached, plain = _policy(tiny_model), _policy(tiny_model, frames=0)
    calls = EncoderCalls(cached.model)
    decisions = _decisions(_frames(5))
    for inp in decisions:
        assert cached.generate(inp) == plain.generate(inp)
    assert not cached.skip_processor
    assert sum(calls.images) < sum(len(d.images) for d in decisions)  # features still cached

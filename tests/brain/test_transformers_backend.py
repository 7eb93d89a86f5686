"""The transformers backend on a tiny random Qwen2.5-VL of the real architecture, built offline."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.dialects.agentvln import PromptBuilder, parse
from agentvln.services.brain.dialects.tools import DONE_TOOL, SYSTEM

try:
    import torch  # noqa: F401
except ImportError:  # pragma: no cover - the README install has the [vlm] extra
    if os.environ.get("CI"):
        raise
    pytest.skip("the [vlm] extra (torch, transformers) is not installed", allow_module_level=True)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    return build_tiny_qwen(tmp_path_factory.mktemp("tiny-qwen"))


@pytest.fixture(scope="module")
def policy(tiny_model: Path):
    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy

    return TransformersPolicy(tiny_model, device="cpu", max_new_tokens=16)


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(n)]


def _input(prompt: str, images: list[np.ndarray], **extra: object) -> DecisionInput:
    return DecisionInput(instruction="x", prompt=prompt, images=images, frame=None, candidates=[],  # type: ignore[arg-type]
                         decision=0, client=None, **extra)  # type: ignore[arg-type]


def test_the_tiny_model_loads_like_a_checkpoint(tiny_model: Path) -> None:
    from transformers import AutoConfig

    config = AutoConfig.from_pretrained(tiny_model, local_files_only=True)
    assert config.model_type == "qwen2_5_vl"
    files = {p.name for p in tiny_model.iterdir()}
    assert {"config.json", "model.safetensors", "tokenizer.json", "processor_config.json"} <= files


def test_images_go_in_prompt_order_with_smaller_history(policy) -> None:
    prompt = PromptBuilder().build("Walk to the sofa", [(320, 400)], history_frames=2)
    messages = policy.messages(_input(prompt, _frames(3)))
    parts = messages[-1]["content"]
    images = [p["image"] for p in parts if p["type"] == "image"]
    assert len(images) == 3 and parts[-1] == {"type": "text", "text": "."}
    assert images[-1].size == (640, 480)  # the current frame at full resolution
    assert all(im.size[0] * im.size[1] <= 128 * 28 * 28 for im in images[:2])
    with pytest.raises(ValueError, match="markers"):
        policy.messages(_input(prompt, _frames(2)))


def test_generation_runs_in_both_dialects_and_goes_through_the_parser(policy) -> None:
    prompt = PromptBuilder().build("Walk to the sofa", [(320, 400)], history_frames=8)
    out = policy.generate(_input(prompt, _frames(9)))
    assert isinstance(out, str)
    assert parse(out).kind in {"stop", "waypoint", "target", "actions", "unknown", "fail"}
    tools_out = policy.generate(_input("Current view: <image>.\nInstruction: go", _frames(1), system=SYSTEM,
                                       tools=[DONE_TOOL]))
    assert isinstance(tools_out, str)

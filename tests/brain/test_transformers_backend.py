"""The transformers backend on a tiny random Qwen2.5-VL of the real architecture, built offline."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.dialects.agentvln import PromptBuilder, parse
from agentvln.services.brain.dialects.tools import DONE_TOOL, SYSTEM
from agentvln.shared.model_input import InputBudgets

try:
    import torch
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


def test_images_go_in_prompt_order_at_full_size_by_default(policy) -> None:
    """The official checkpoint's input: all nine frames at their own size, 4096-token truncation."""
    assert policy.input_budgets == InputBudgets() and InputBudgets().max_length == 4096
    prompt = PromptBuilder().build("Walk to the sofa", [(320, 400)], history_frames=2)
    messages = policy.messages(_input(prompt, _frames(3)))
    parts = messages[-1]["content"]
    images = [p["image"] for p in parts if p["type"] == "image"]
    assert len(images) == 3 and parts[-1] == {"type": "text", "text": "."}
    assert all(im.size == (640, 480) for im in images)
    with pytest.raises(ValueError, match="markers"):
        policy.messages(_input(prompt, _frames(2)))


def test_smaller_history_budgets_come_from_the_checkpoint_and_a_setting_overriding_them_warns(
        tiny_model: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import shutil

    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy, resolve_budgets
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.model_input import TRAINING_FILE

    folder = tmp_path / "ckpt"
    shutil.copytree(tiny_model, folder)
    (folder / TRAINING_FILE).write_text(json.dumps({"history_max_pixels": 64 * 28 * 28, "max_length": 2048, "lr": 1}))
    trained = InputBudgets(history_max_pixels=64 * 28 * 28, max_length=2048)
    policy = TransformersPolicy(folder, device="cpu", max_new_tokens=4)
    assert policy.input_budgets == trained
    prompt = PromptBuilder().build("Walk to the sofa", [(320, 400)], history_frames=2)
    images = [p["image"] for p in policy.messages(_input(prompt, _frames(3)))[-1]["content"] if p["type"] == "image"]
    assert all(im.size[0] * im.size[1] <= 64 * 28 * 28 for im in images[:2]) and images[-1].size == (640, 480)
    with caplog.at_level(logging.WARNING):
        assert resolve_budgets(BrainSettings(model_path=folder)) == trained
        assert not caplog.records
        assert resolve_budgets(BrainSettings(model_path=folder, history_max_pixels=0, max_length=2048)) == \
            InputBudgets(max_length=2048)
    assert [r.getMessage().split(" ")[0] for r in caplog.records] == ["history_max_pixels"]
    assert "not trained on" in caplog.records[0].getMessage()
    assert resolve_budgets(BrainSettings(model_path=tiny_model)) == InputBudgets()  # not ours: the official


def test_prompts_beyond_max_length_are_truncated_as_in_training(tiny_model: Path) -> None:
    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy
    from agentvln.training.train import encode

    policy = TransformersPolicy(tiny_model, device="cpu", max_new_tokens=4, vision_cache_frames=0,
                                budgets=InputBudgets(max_length=200))
    # the current frame first: a cut inside an image is refused by the processor (in training too)
    inp = _input("<image>." + " Walk past the sofa and the kitchen table" * 40, _frames(1))
    ids = policy.model_inputs(inp)["input_ids"]
    assert ids.shape[1] == 200
    with pytest.raises(ValueError, match="max_length"):  # training would learn nothing from it: refused
        encode(policy.processor, [*policy.messages(inp), {"role": "assistant", "content": "STOP"}],
               InputBudgets(max_length=200))
    short = _input("<image>. Walk past the sofa", _frames(1))
    trained = encode(policy.processor, [*policy.messages(short), {"role": "assistant", "content": "STOP"}],
                     InputBudgets(max_length=200))
    n = policy.model_inputs(short)["input_ids"].shape[1]
    assert torch.equal(trained["input_ids"][:, :n], policy.model_inputs(short)["input_ids"])


def test_generation_runs_in_both_dialects_and_goes_through_the_parser(policy) -> None:
    prompt = PromptBuilder().build("Walk to the sofa", [(320, 400)], history_frames=8)
    out = policy.generate(_input(prompt, _frames(9)))
    assert isinstance(out, str)
    assert parse(out).kind in {"stop", "waypoint", "target", "actions", "unknown", "fail"}
    tools_out = policy.generate(_input("Current view: <image>.\nInstruction: go", _frames(1), system=SYSTEM,
                                       tools=[DONE_TOOL]))
    assert isinstance(tools_out, str)

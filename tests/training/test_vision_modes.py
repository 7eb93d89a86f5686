"""What of the vision side trains (frozen by default, the merger as the official code, or all of it for a
model trained from scratch), the constant schedule and the cache of encoded samples."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from safetensors.torch import load_file  # noqa: E402

from agentvln.training import train as training  # noqa: E402
from agentvln.training.train import TrainConfig, trainable  # noqa: E402
from tests.support import run_cli  # noqa: E402
from tests.training.synthetic import chat_export  # noqa: E402

pytestmark = pytest.mark.timeout(300)


def _config(tmp_path: Path, tiny: Path, **kw: object) -> TrainConfig:
    return TrainConfig(model=tiny, data=tmp_path / "chat", out=tmp_path / "out", **kw)


def test_the_defaults_freeze_the_vision_side_and_decay_by_cosine(tmp_path: Path, tiny: Path) -> None:
    c = _config(tmp_path, tiny)
    assert (c.vision, c.lr_schedule, c.cache_encoded) == ("frozen", "cosine", False)  # paper; no cache


@pytest.mark.parametrize("vision", ["frozen", "merger", "all"])
def test_what_trains_on_the_vision_side(tmp_path: Path, tiny: Path, vision: str) -> None:
    from agentvln.services.brain.vlm.loader import load_model

    model, _ = load_model(tiny, "cpu")
    model = trainable(model, _config(tmp_path, tiny, vision=vision))
    grads = {name: p.requires_grad for name, p in model.named_parameters()}
    visual = {n: g for n, g in grads.items() if ".visual." in f".{n}"}
    merger = {n: g for n, g in visual.items() if ".merger." in n}
    encoder = {n: g for n, g in visual.items() if n not in merger}
    language = {n: g for n, g in grads.items() if n not in visual}
    assert merger and encoder and language
    assert all(language.values())
    assert set(merger.values()) == {vision != "frozen"}
    assert set(encoder.values()) == {vision == "all"}


def test_a_bad_mode_is_refused_before_anything_loads(tmp_path: Path) -> None:
    chat = chat_export(tmp_path / "chat", 2)
    (tmp_path / "model").mkdir()
    done = run_cli("train", "--model", str(tmp_path / "model"), "--data", str(chat), "--out", str(tmp_path / "out"),
                   "--batch-size", "1", "--vision", "some", timeout=120)
    assert done.returncode == 2 and "vision" in done.stderr and "'frozen', 'merger' or 'all'" in done.stderr, \
        done.stderr[-2000:]


def test_cached_samples_are_encoded_once_and_the_constant_lr_stays(tmp_path: Path, tiny: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    chat_export(tmp_path / "chat", 2)
    encoded: list[int] = []
    load = training.load_sample

    def counting(data: training.Data, processor: object, index: int) -> dict:
        encoded.append(index)
        return load(data, processor, index)

    monkeypatch.setattr(training, "load_sample", counting)
    config = _config(tmp_path, tiny, lr=1e-3, batch_size=1, max_steps=6, warmup_ratio=0.0, lr_schedule="constant",
                     vision="all", cache_encoded=True, save_every=100)
    result = training.train(config)
    assert sorted(encoded) == [0, 1]  # three epochs of two samples, each encoded once
    assert result["lrs"] == [1e-3] * 6
    before, after = load_file(str(next(tiny.glob("*.safetensors")))), load_file(str(next(config.out.glob(
        "*.safetensors"))))
    vision = [k for k in before if k.startswith("visual.")]
    assert vision and sum(not before[k].equal(after[k]) for k in vision) > len(vision) // 2  # the encoder trained

"""The defaults are the paper's, then the official code's where the paper is silent; the batch is
global and must split over the processes."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from agentvln.training.train import TrainConfig, accumulation, param_groups  # noqa: E402


def _config(**kw: object) -> TrainConfig:
    return TrainConfig(model=Path("m"), data=Path("d"), out=Path("o"), **kw)


def test_the_defaults_are_the_paper_s_then_the_official_code_s() -> None:
    c = _config()
    assert (c.lr, c.warmup_ratio, c.batch_size) == (2e-5, 0.03, 128)  # paper
    assert (c.weight_decay, c.decay_norms_and_biases, c.embedding_lr, c.epochs, c.grad_clip, c.seed) == (
        0.01, True, None, 3.0, 1.0, 42)  # official code
    assert c.cotrain_data is None and c.cotrain_video_frames == 8


class _Tiny(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed_tokens = torch.nn.Embedding(4, 2)
        self.proj = torch.nn.Linear(2, 2)
        self.norm = torch.nn.LayerNorm(2)
        self.frozen = torch.nn.Linear(2, 2).requires_grad_(False)


def test_one_group_decays_every_trainable_parameter_by_default() -> None:
    groups = param_groups(_Tiny(), _config())
    assert len(groups) == 1 and groups[0]["weight_decay"] == 0.01 and groups[0]["lr"] == 2e-5
    assert len(groups[0]["params"]) == 5  # embedding, proj weight+bias, norm weight+bias; not the frozen layer


def test_the_optional_groups() -> None:
    groups = param_groups(_Tiny(), _config(decay_norms_and_biases=False, embedding_lr=1e-4))
    assert [(len(g["params"]), g["weight_decay"], g["lr"]) for g in groups] == [
        (1, 0.01, 2e-5), (3, 0.0, 2e-5), (1, 0.01, 1e-4)]  # the embedding is a matrix: decayed


def test_the_batch_is_global() -> None:
    assert accumulation(_config(), 1) == 128 and accumulation(_config(), 8) == 16
    with pytest.raises(ValueError, match="does not split into 3 processes"):
        accumulation(_config(batch_size=128), 3)


def test_a_state_from_the_earlier_trainer_is_refused_before_the_model_loads(tmp_path: Path) -> None:
    from tests.support import run_cli
    from tests.training.synthetic import chat_export

    chat = chat_export(tmp_path / "chat", 2)
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "config.json").write_text("{}")  # never loaded: the refusal comes first
    state = tmp_path / "out" / "trainer-state"
    state.mkdir(parents=True)
    (state / "progress.json").write_text('{"step": 3, "losses": [1, 1, 1]}')
    (state / "scheduler.bin").write_bytes(b"")  # what accelerate wrote for a prepared scheduler
    done = run_cli("train", "--model", str(tmp_path / "model"), "--data", str(chat), "--out", str(tmp_path / "out"),
                   "--batch-size", "2", timeout=120)
    assert done.returncode == 1 and "earlier trainer" in done.stderr, done.stderr[-2000:]

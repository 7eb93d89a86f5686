"""`agentvln eval --model`: the checkpoint the transformers brain is started with, refused where it means nothing."""

from __future__ import annotations

from pathlib import Path

from tests.support import run_cli


def test_model_is_refused_for_other_brains_with_connect_and_without_a_model_folder(tmp_path: Path) -> None:
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "config.json").write_text("{}")
    out = str(tmp_path / "run")
    done = run_cli("eval", "--brain", "oracle", "--model", str(tmp_path / "ckpt"), "--out", out)
    assert done.returncode == 2 and "--model is for --brain transformers" in done.stderr
    done = run_cli("eval", "--brain", "transformers", "--model", str(tmp_path / "ckpt"), "--connect",
                   "tcp/127.0.0.1:1", "--out", out)
    assert done.returncode == 2 and "with --connect" in done.stderr
    done = run_cli("eval", "--brain", "transformers", "--model", str(tmp_path), "--out", out)
    assert done.returncode == 2 and "not a model folder" in done.stderr

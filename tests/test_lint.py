"""The code passes ruff (rules in pyproject.toml): part of the suite, so `pytest` is the one command."""

from __future__ import annotations

import subprocess

from tests.support import BIN, REPO


def test_ruff_finds_nothing() -> None:
    done = subprocess.run([str(BIN / "ruff"), "check", "--output-format", "concise", "."], capture_output=True,
                          text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr

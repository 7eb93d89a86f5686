"""The code passes ruff, and shared/ passes mypy (both configured in pyproject.toml): part of the suite,
so `pytest` is the one command."""

from __future__ import annotations

import subprocess

from tests.support import BIN, REPO


def test_ruff_finds_nothing() -> None:
    done = subprocess.run([str(BIN / "ruff"), "check", "--output-format", "concise", "."], capture_output=True,
                          text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr


def test_mypy_finds_nothing_in_shared() -> None:
    done = subprocess.run([str(BIN / "mypy"), "--no-error-summary", "--cache-dir", str(REPO / ".mypy_cache")],
                          capture_output=True, text=True, timeout=600, cwd=REPO)
    assert done.returncode == 0, done.stdout + done.stderr

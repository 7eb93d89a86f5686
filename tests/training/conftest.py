"""The training tests' tiny Qwen2.5-VL, built once for all of them (they only read it)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A randomly initialised tiny model of the real architecture, built offline (``vlm/tiny.py``)."""
    pytest.importorskip("torch")
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    return build_tiny_qwen(tmp_path_factory.mktemp("tiny") / "qwen")

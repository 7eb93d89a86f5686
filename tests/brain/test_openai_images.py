"""The openai backend's image parts: the history budget applied client-side, JPEG or lossless PNG."""

from __future__ import annotations

import base64

import cv2
import numpy as np

from agentvln.services.brain.backends.openai import user_content


def _decoded(part: dict) -> tuple[str, np.ndarray]:
    head, data = part["image_url"]["url"].split(",", 1)
    image = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
    return head, cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def test_history_frames_are_fitted_to_the_budget_and_the_current_frame_is_not() -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    parts = user_content("H: <image><image>. Now: <image>.", [rgb, rgb, rgb], history_max_pixels=56 * 56)
    images = [_decoded(p)[1] for p in parts if p["type"] == "image_url"]
    assert [im.shape[:2] for im in images] == [(48, 64), (48, 64), (480, 640)]  # as fit_pixels: aspect kept


def test_png_parts_carry_the_exact_frame() -> None:
    rgb = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    (part,) = [p for p in user_content("Now: <image>.", [rgb], image_format="png") if p["type"] == "image_url"]
    head, image = _decoded(part)
    assert head == "data:image/png;base64" and np.array_equal(image, rgb)
    (jpeg,) = [p for p in user_content("Now: <image>.", [rgb]) if p["type"] == "image_url"]
    assert _decoded(jpeg)[0] == "data:image/jpeg;base64"  # the default: small, lossy

"""Visual prompts drawn on the frame: numbered markers at the candidates' pixels (the paper's figures).

Shared because two sides draw them: perception's `perceive` (its ``overlay``) and the brain (the
image a tools-dialect VLM sees, and the event thumbnails); the dataset draws the same for training.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from agentvln.shared.messages import CandidateWaypoint


@dataclass(frozen=True)
class MarkerStyle:
    radius: int = 11
    fill: tuple[int, int, int] = (40, 200, 60)  # RGB
    outline: tuple[int, int, int] = (255, 255, 255)
    text: tuple[int, int, int] = (255, 255, 255)
    numbers: bool = True


def draw_candidates(rgb: np.ndarray, candidates: list[CandidateWaypoint], style: MarkerStyle) -> np.ndarray:
    out = np.ascontiguousarray(rgb.copy())
    for c in candidates:
        u, v = int(round(c.pixel[0])), int(round(c.pixel[1]))
        cv2.circle(out, (u, v), style.radius, style.fill, -1, cv2.LINE_AA)
        cv2.circle(out, (u, v), style.radius, style.outline, 2, cv2.LINE_AA)
        if style.numbers:
            label = str(c.id)
            (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
            cv2.putText(out, label, (u - tw // 2, v + th // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, style.text, 1,
                        cv2.LINE_AA)
    return out


def encode_image(rgb: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> bytes:
    ext = ".png" if fmt == "png" else ".jpg"
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == ".jpg" else []
    ok, data = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise RuntimeError("image encoding failed")
    return data.tobytes()

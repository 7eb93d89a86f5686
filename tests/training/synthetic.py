"""Small generated training inputs: a chat export like `agentvln dataset export` writes, and a
LLaVA-format co-training file with images and a video, so tests need neither the simulator nor a hub."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _jpeg(path: Path, seed: int, size: tuple[int, int] = (64, 48)) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.random.default_rng(seed).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path)


def chat_export(root: Path, n: int) -> Path:
    """``n`` navigation samples: one history frame, the current frame, an AgentVLN-grammar answer."""
    lines = []
    for i in range(n):
        _jpeg(root / "images" / f"s{i}" / "h.jpg", 2 * i)
        _jpeg(root / "images" / f"s{i}" / "c.jpg", 2 * i + 1)
        content = [{"type": "text", "text": "Your task is to walk to the sofa. These are your historical "
                                            "observations: "},
                   {"type": "image", "image": f"images/s{i}/h.jpg"},
                   {"type": "text", "text": ". Now observe: "},
                   {"type": "image", "image": f"images/s{i}/c.jpg"}, {"type": "text", "text": "."}]
        answer = ["STOP", f"<frontiers_coord> ({10 * i}, {20 + i})", "<action> FORWARD FORWARD"][i % 3]
        lines.append(json.dumps({"id": f"nav{i}", "mode": "x", "messages": [
            {"role": "user", "content": content}, {"role": "assistant", "content": answer}]}))
    (root / "train.jsonl").write_text("\n".join(lines) + "\n")
    return root


def video(path: Path, frames: int, size: tuple[int, int] = (64, 48)) -> None:
    """An MJPG AVI whose frame ``k`` is filled with the value ``10*k`` (so sampled frames can be told apart)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    for k in range(frames):
        writer.write(np.full((size[1], size[0], 3), 10 * k, dtype=np.uint8))
    writer.release()


def llava_file(root: Path, n_images: int, with_video: bool = True) -> Path:
    """LLaVA-format QA: image samples (one multi-turn), and optionally a video sample."""
    records = []
    for i in range(n_images):
        _jpeg(root / "media" / f"img{i}.jpg", 1000 + i, (80, 60))
        turns = [{"from": "human", "value": "<image>\nWhat colour dominates?"}, {"from": "gpt", "value": "Grey."}]
        if i == 0:
            turns += [{"from": "human", "value": "Is it noisy?"}, {"from": "gpt", "value": "Yes, very."}]
        records.append({"id": f"img{i}", "image": f"media/img{i}.jpg", "conversations": turns})
    if with_video:
        video(root / "media" / "clip.avi", 20)
        records.append({"id": "clip", "video": "media/clip.avi", "conversations": [
            {"from": "human", "value": "<image>\nDoes it get brighter?"}, {"from": "gpt", "value": "Yes."}]})
    path = root / "cotrain.json"
    path.write_text(json.dumps(records))
    return path

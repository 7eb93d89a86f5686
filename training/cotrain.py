"""Co-training data in the LLaVA format (the paper mixes in LLaVA-Video-178K to keep general skills).

A JSON list (or JSON lines) of ``{"id", "image" | "video", "conversations": [{"from": "human",
"value": "<image>\\n..."}, {"from": "gpt", "value": ...}, ...]}``. Each becomes the same chat the
navigation samples are (user / assistant turns, images as parts), so ``encode`` trains only the last
answer, as the official code does. A video is read as frames sampled uniformly (8 by default, the
official code's number) that enter the chat as images, which is how the official code feeds
LLaVA-Video too; Qwen's own video input (temporal patches) needs the torchvision video processor,
which does not install beside the CPU torch used here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, ValidationError, field_validator

IMAGE_TOKEN = "<image>"
VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".webm", ".mov", ".m4v"}


class Turn(BaseModel):
    speaker: Literal["human", "gpt"] = Field(alias="from")
    value: str


class LlavaRecord(BaseModel):
    id: str | int | None = None
    image: str | list[str] | None = None
    video: str | None = None
    conversations: list[Turn] = Field(min_length=2)

    @field_validator("conversations")
    @classmethod
    def _alternates_and_ends_with_an_answer(cls, turns: list[Turn]) -> list[Turn]:
        if turns[0].speaker != "human" or turns[-1].speaker != "gpt":
            raise ValueError("a conversation starts with a human turn and ends with a gpt turn")
        if any(a.speaker == b.speaker for a, b in zip(turns, turns[1:], strict=False)):
            raise ValueError("human and gpt turns alternate")
        return turns

    def media(self) -> list[str]:
        if self.image is None:
            return []
        return [self.image] if isinstance(self.image, str) else list(self.image)


def read_cotrain(path: Path) -> list[LlavaRecord]:
    """Every record checked up front, so a bad line fails the run before the model loads."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    try:
        raw = json.loads(text) if text.lstrip().startswith("[") else [
            json.loads(line) for line in text.splitlines() if line.strip()]
    except ValueError as exc:
        raise ValueError(f"{path} is neither a JSON list nor JSON lines: {exc}") from None
    out = []
    for n, item in enumerate(raw, 1):
        try:
            record = LlavaRecord.model_validate(item)
        except ValidationError as exc:
            first = exc.errors()[0]
            raise ValueError(f"{path}: record {n} is not a LLaVA conversation: {first['msg']}") from None
        if record.image is not None and record.video is not None:
            raise ValueError(f"{path}: record {n} has both an image and a video")
        out.append(record)
    if not out:
        raise ValueError(f"{path} holds no samples")
    return out


def video_frames(path: Path, count: int) -> list[np.ndarray]:
    """``count`` RGB frames at ``linspace(0, n-1)`` of a video file (OpenCV) or a folder of frame images."""
    if path.is_dir():
        from PIL import Image

        files = sorted(p for p in path.iterdir() if p.suffix.lower() in {".jpg", ".jpeg", ".png", ".webp"})
        if not files:
            raise ValueError(f"{path} holds no frame images")
        picks = np.linspace(0, len(files) - 1, min(count, len(files))).round().astype(int)
        frames = []
        for i in picks:
            with Image.open(files[i]) as im:
                frames.append(np.asarray(im.convert("RGB")))
        return frames
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ValueError(f"cannot open the video {path}")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0:  # some containers do not say: count by decoding
            while cap.grab():
                n += 1
            cap.release()
            cap = cv2.VideoCapture(str(path))
        wanted = set(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist()) if n > 0 else set()
        frames = []
        for i in range(n):  # sequential grabs: seeking is inexact in many codecs
            if not cap.grab():
                break
            if i in wanted:
                ok, bgr = cap.retrieve()
                if ok:
                    frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"no frames could be decoded from {path}")
    return frames


def cotrain_messages(record: LlavaRecord, media_root: Path, image_max_pixels: int | None,
                     frame_max_pixels: int | None,
                     video_frames_count: int) -> list[dict[str, Any]]:
    """The LLaVA conversation as a chat: ``<image>`` in a human turn becomes the image parts there (all
    the frames, for a video); media without a placeholder go before the first human text, as in LLaVA."""
    from agentvln.shared.model_input import fit_pixels

    try:
        if record.video is not None:
            arrays = [fit_pixels(f, frame_max_pixels)
                      for f in video_frames(media_root / record.video, video_frames_count)]
            groups = [arrays]  # one placeholder stands for the whole clip
        else:
            groups = [[fit_pixels(_read_image(media_root / name), image_max_pixels)] for name in record.media()]
    except (OSError, ValueError) as exc:
        raise ValueError(f"co-training sample {record.id}: {exc}") from None
    placeholders = sum(t.value.count(IMAGE_TOKEN) for t in record.conversations if t.speaker == "human")
    if placeholders not in (0, len(groups)):
        raise ValueError(f"co-training sample {record.id}: {placeholders} {IMAGE_TOKEN} for {len(groups)} media")
    pending = list(groups)
    messages: list[dict[str, Any]] = []
    for n, turn in enumerate(record.conversations):
        if turn.speaker == "gpt":
            messages.append({"role": "assistant", "content": turn.value})
            continue
        content: list[dict[str, Any]] = []
        if placeholders == 0 and n == 0:
            content += [{"type": "image", "image": a} for g in pending for a in g]
            pending = []
        for k, text in enumerate(turn.value.split(IMAGE_TOKEN)):
            if k:
                content += [{"type": "image", "image": a} for a in pending.pop(0)]
            text = text.strip("\n")  # LLaVA writes "<image>\n" before the question
            if text:
                content.append({"type": "text", "text": text})
        messages.append({"role": "user", "content": content})
    return messages


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))

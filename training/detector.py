"""Training the learned detector (``services/perception/learned.py``): frames, a network, an IoU table.

``agentvln perception train`` runs ``train_detector``:

1. **Frames.** For each scene of the split (train scenes only: ``TRAIN_SPLIT``; val_unseen scenes are
   held out, their frames only measure IoU) the simulator renders RGB, depth and instance ids at
   poses drawn from a seeded generator: mostly looking at a random piece of furniture from 0.8-5 m
   (yaw jittered by up to 40 degrees), the rest anywhere, any way. Instance ids become per-pixel
   category indices (walls, floors, unseen: background). Frames are kept at the network's input size.
2. **Training.** ``segnet.SegNet`` with cross-entropy weighted by inverse square-root class frequency
   (small objects count), Adam with a cosine schedule, horizontal flips; one torch thread by default.
3. **Evaluation.** Per-category IoU (intersection over union of predicted and true pixels, summed
   over all val_unseen frames) and the mean over categories that occur, printed and written to
   ``iou.json`` in the checkpoint folder beside ``config.json`` and ``model.pt``.

Deterministic for a seed (frames, initial weights, batch order) on one thread.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, Field

from agentvln.services.perception.learned import BACKGROUND, VERSION, WEIGHTS, CheckpointConfig, save_config
from agentvln.shared.contracts.vocabulary import OBJECT_WORDS

TRAIN_SPLIT = "train"
EVAL_SPLIT = "val_unseen"
CATEGORIES = [BACKGROUND, *OBJECT_WORDS]


class TrainConfig(BaseModel):
    """The knobs of ``agentvln perception train`` (its options), recorded in the checkpoint's config."""

    out: Path
    train_scenes: int = Field(default=80, ge=1, le=5000)
    frames_per_scene: int = Field(default=8, ge=1, le=500)
    val_scenes: int = Field(default=10, ge=1, le=5000)
    val_frames_per_scene: int = Field(default=8, ge=1, le=500)
    epochs: int = Field(default=6, ge=1, le=1000)
    batch: int = Field(default=8, ge=1, le=256)
    lr: float = Field(default=3e-3, gt=0, le=1)
    width: int = Field(default=16, ge=4, le=128)
    input_width: int = Field(default=128, ge=16, le=1280, multiple_of=8)
    input_height: int = Field(default=96, ge=16, le=1280, multiple_of=8)
    max_depth: float = Field(default=10.0, gt=0)
    seed: int = 0
    threads: int = Field(default=1, ge=1, le=64)
    render_backend: str = "auto"


@dataclass
class Frames:
    """Network-size frames: RGB (N x h x w x 3 uint8), depth (N x h x w float32), labels (N x h x w int64)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    scenes: list[str]


Progress = Callable[[str, int], None]
"""(what, amount done since the last call): the CLI's progress bar."""


def scene_seeds(split: str, scenes: int) -> list[int]:
    from agentvln.services.sim.episodes import split_scene_seeds

    return split_scene_seeds(split, scenes)  # type: ignore[arg-type]


def poses(scene: Any, grid: Any, count: int, rng: np.random.Generator) -> Iterator[tuple[float, float, float]]:
    """``count`` free poses, about three in four facing a piece of furniture from 0.8-5 m."""
    free = np.argwhere(grid.navigable)
    furniture = scene.furniture
    made = tries = 0
    while made < count and tries < count * 50:
        tries += 1
        r, c = free[int(rng.integers(len(free)))]
        x, y = grid.center_of(int(r), int(c))
        if not grid.fits(x, y):
            continue
        if furniture and rng.random() < 0.75:
            ox, oy = furniture[int(rng.integers(len(furniture)))].position
            d = math.hypot(ox - x, oy - y)
            if not 0.8 <= d <= 5.0:
                continue
            yaw = math.atan2(oy - y, ox - x) + float(rng.uniform(-0.7, 0.7))
        else:
            yaw = float(rng.uniform(-math.pi, math.pi))
        made += 1
        yield x, y, yaw


def render_frames(split: str, scenes: int, per_scene: int, config: TrainConfig,
                  progress: Progress | None = None) -> Frames:
    """Frames of ``split``'s first ``scenes`` scenes with their category labels, at the network's size."""
    from agentvln.services.sim.generator import generate
    from agentvln.services.sim.navigation import NavGrid
    from agentvln.services.sim.world import SimWorld

    index = {name: i for i, name in enumerate(CATEGORIES)}
    size = (config.input_width, config.input_height)
    rgbs, depths, labels, names = [], [], [], []
    world = SimWorld(backend=config.render_backend)
    try:
        for seed in scene_seeds(split, scenes):
            scene = generate(seed)
            grid = NavGrid(scene, radius=world.radius)
            lut = np.zeros(max(o.instance for o in scene.objects) + 2, np.int64)
            for inst, category in scene.instance_categories().items():
                lut[inst] = index.get(category, 0)
            rng = np.random.default_rng([config.seed, seed, 0x64657465])
            for x, y, yaw in poses(scene, grid, per_scene, rng):
                world.use(scene, grid, x, y, yaw)
                frame = world.observe(instances=True)
                assert frame.instance is not None
                ids = np.clip(frame.instance, 0, len(lut) - 1)
                rgbs.append(cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA))
                depths.append(cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST))
                labels.append(cv2.resize(lut[ids].astype(np.uint8), size, interpolation=cv2.INTER_NEAREST))
                names.append(scene.scene_id)
            if progress:
                progress(f"rendering {split}", 1)
    finally:
        world.close()
    return Frames(np.stack(rgbs), np.stack(depths).astype(np.float32), np.stack(labels).astype(np.int64), names)


def checkpoint_config(config: TrainConfig, frames: Frames, extra: dict[str, Any]) -> CheckpointConfig:
    rgb = frames.rgb.reshape(-1, 3).astype(np.float64) / 255.0
    return CheckpointConfig(
        version=VERSION, categories=CATEGORIES, input_width=config.input_width, input_height=config.input_height,
        mean=tuple(float(m) for m in rgb.mean(axis=0)), std=tuple(float(s) + 1e-6 for s in rgb.std(axis=0)),  # type: ignore[arg-type]
        max_depth=config.max_depth, width=config.width,
        trained={**config.model_dump(mode="json", exclude={"out", "threads", "render_backend"}), **extra})


def encode_all(frames: Frames, ck: CheckpointConfig) -> np.ndarray:
    from agentvln.services.perception.segnet import encode

    return np.stack([encode(r, d, ck) for r, d in zip(frames.rgb, frames.depth, strict=True)])


def class_weights(labels: np.ndarray, classes: int) -> np.ndarray:
    """Inverse square-root frequency, normalised to mean 1 over the classes present; absent ones 0."""
    counts = np.bincount(labels.ravel(), minlength=classes).astype(np.float64)
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(counts, 1)), 0.0)
    return (w / w[counts > 0].mean()).astype(np.float32)


def fit(x: np.ndarray, y: np.ndarray, ck: CheckpointConfig, config: TrainConfig,
        progress: Progress | None = None) -> tuple[Any, list[float]]:
    """The trained network and the mean loss of each epoch."""
    import torch

    from agentvln.services.perception.segnet import build

    torch.manual_seed(config.seed)
    model = build(ck)
    weights = torch.from_numpy(class_weights(y, len(ck.categories)))
    loss_fn = torch.nn.CrossEntropyLoss(weight=weights)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    steps = config.epochs * math.ceil(len(x) / config.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=steps, pct_start=0.15)
    rng = np.random.default_rng([config.seed, 0x666974])
    xs, ys = torch.from_numpy(x), torch.from_numpy(y)
    losses = []
    model.train()
    for _ in range(config.epochs):
        order = rng.permutation(len(x))
        total = 0.0
        for i in range(0, len(order), config.batch):
            idx = torch.from_numpy(order[i:i + config.batch])
            bx, by = xs[idx], ys[idx]
            if rng.random() < 0.5:
                bx, by = bx.flip(-1), by.flip(-1)
            loss = loss_fn(model(bx), by)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
            if progress:
                progress("training", len(idx))
        losses.append(total / len(x))
    return model.eval(), losses


def iou_table(model: Any, x: np.ndarray, y: np.ndarray, categories: list[str], batch: int = 16) -> dict[str, Any]:
    """Per-category IoU over all frames (pixels summed, then divided), the mean over categories present
    in the labels, and pixel accuracy."""
    import torch

    k = len(categories)
    confusion = np.zeros((k, k), np.int64)
    with torch.inference_mode():
        for i in range(0, len(x), batch):
            pred = model(torch.from_numpy(x[i:i + batch])).argmax(dim=1).numpy()
            confusion += np.bincount(y[i:i + batch].ravel() * k + pred.ravel(), minlength=k * k).reshape(k, k)
    tp = np.diag(confusion).astype(np.float64)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - tp
    present = confusion.sum(axis=1) > 0
    per = {categories[c]: {"iou": round(float(tp[c] / union[c]), 4) if union[c] else None,
                           "pixels": int(confusion[c].sum())} for c in range(k)}
    objects = [c for c in range(1, k) if present[c]]
    return {"per_category": per,
            "mean_iou_objects": round(float(np.mean([tp[c] / union[c] for c in objects])), 4) if objects else None,
            "pixel_accuracy": round(float(tp.sum() / confusion.sum()), 4),
            "frames": int(len(x))}


def train_detector(config: TrainConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Render, train, evaluate, save: the checkpoint folder ``config.out`` and its IoU table (returned)."""
    import torch

    from agentvln.services.perception.segnet import save_model

    torch.set_num_threads(config.threads)
    started = time.monotonic()
    train = render_frames(TRAIN_SPLIT, config.train_scenes, config.frames_per_scene, config, progress)
    val = render_frames(EVAL_SPLIT, config.val_scenes, config.val_frames_per_scene, config, progress)
    assert not set(train.scenes) & set(val.scenes), "a val_unseen scene among the training frames"
    rendered = time.monotonic()
    ck = checkpoint_config(config, train, {"train_frames": len(train.labels)})
    x, xv = encode_all(train, ck), encode_all(val, ck)
    model, losses = fit(x, train.labels, ck, config, progress)
    trained = time.monotonic()
    table = iou_table(model, xv, val.labels, CATEGORIES)
    table.update(split=EVAL_SPLIT, val_scenes=sorted(set(val.scenes)), train_split=TRAIN_SPLIT,
                 train_frames=len(train.labels), epochs=config.epochs, losses=[round(v, 4) for v in losses],
                 seconds={"render": round(rendered - started, 1), "train": round(trained - rendered, 1)})
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    save_model(out / WEIGHTS, model)
    save_config(out, ck)
    (out / "iou.json").write_text(json.dumps(table, indent=2) + "\n")
    return table

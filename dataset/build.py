"""Builds AgentVLN-Instruct from expert rollouts: one LMDB of frames per scene, one columnar JSON.

Frames are PNG by default (``image_format``): lossless, so training sees the pixels the brain sees;
JPEG (the official tool's, quality 85) is an option that costs that exactness.

Resumable: each finished scene's tasks are appended to ``tasks.jsonl`` (their frames committed to
the scene's LMDB first), and a rerun skips those (an interruption costs at most the scene in hand);
``exploration_data.json`` is assembled from it at the end.
Parallel over scenes: a worker process owns whole scenes, so each LMDB has one writer.
"""

from __future__ import annotations

import gzip
import json
import multiprocessing
import random
from collections import defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import cv2
import lmdb
import numpy as np

from agentvln.dataset.schema import SCHEMA_VERSION, VISIBILITY_MAP, GenerationConfig, lmdb_key
from agentvln.services.sim.episodes import Episode

LMDB_MAP_SIZE = 8 << 30  # virtual; LMDB grows the file as it fills


def jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return data.tobytes()


def png(rgb: np.ndarray) -> bytes:
    """Lossless: training decodes exactly the pixels the brain is shown (JPEG would not)."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def encode_frame(rgb: np.ndarray, config: GenerationConfig, quality: int) -> bytes:
    return png(rgb) if config.image_format == "png" else jpeg(rgb, quality)


def image_suffix(data: bytes) -> str:
    """The file suffix of stored frame bytes (PNG or JPEG, by their signature)."""
    return ".png" if data[:8] == b"\x89PNG\r\n\x1a\n" else ".jpg"


def done_tasks(out: Path) -> dict[str, dict[str, Any]]:
    path = out / "tasks.jsonl"
    found: dict[str, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                task = json.loads(line)
                found[task["task_id"]] = task
    return found


def build_scene(out: Path, episodes: list[Episode], config: GenerationConfig, quality: int) -> list[dict[str, Any]]:
    """Roll out one scene's episodes (in a worker process); returns their task columns."""
    from agentvln.dataset.rollout import rollout
    from agentvln.services.perception.candidates import CandidateConfig
    from agentvln.services.sim.world import SimWorld

    world = SimWorld(noise_factor=config.actuation_noise_factor, noise_seed=config.actuation_noise_seed)
    tasks = []
    env = lmdb.open(str(out / f"{episodes[0].scene_key}.lmdb"), map_size=LMDB_MAP_SIZE, subdir=True)
    try:
        for ep in episodes:
            rng = random.Random(f"{config.perturbation_seed}/{ep.episode_id}")
            result = rollout(world, ep, config, CandidateConfig(), rng)
            with env.begin(write=True) as txn:
                for step, rgb in enumerate(result.frames):
                    txn.put(lmdb_key(result.task["task_id"], step), encode_frame(rgb, config, quality))
            tasks.append(result.task)
    finally:
        env.close()
        world.close()
    return tasks


def build(out: Path, episodes: list[Episode], config: GenerationConfig, workers: int = 1, quality: int = 85,
          on_task: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    finished = done_tasks(out)
    todo: dict[str, list[Episode]] = defaultdict(list)
    for ep in episodes:
        if str(ep.episode_id) not in finished:
            todo[ep.scene_key].append(ep)
    log = (out / "tasks.jsonl").open("a")
    try:
        for tasks in _run(out, list(todo.values()), config, workers, quality):
            for task in tasks:
                log.write(json.dumps(task, separators=(",", ":")) + "\n")
                log.flush()
                finished[task["task_id"]] = task
                if on_task is not None:
                    on_task(task)
    finally:
        log.close()
    order = {str(ep.episode_id): i for i, ep in enumerate(episodes)}
    tasks = sorted((t for t in finished.values() if t["task_id"] in order), key=lambda t: order[t["task_id"]])
    data = {"schema_version": SCHEMA_VERSION, "generation_config": config.model_dump(), "tasks": tasks,
            "visibility_map": VISIBILITY_MAP}
    text = json.dumps(data, separators=(",", ":"))
    (out / "exploration_data.json").write_text(text)
    (out / "exploration_data.json.gz").write_bytes(gzip.compress(text.encode(), 6))
    return data


def _run(out: Path, scenes: list[list[Episode]], config: GenerationConfig, workers: int,
         quality: int) -> Iterator[list[dict[str, Any]]]:
    if workers <= 1:
        for eps in scenes:
            yield build_scene(out, eps, config, quality)
        return
    # spawn, not fork: a forked child would inherit the parent's GL state (MuJoCo's EGL) and hang
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(build_scene, out, eps, config, quality) for eps in scenes]
        for future in as_completed(futures):
            yield future.result()


def load(path: Path) -> dict[str, Any]:
    """exploration_data.json(.gz), or the folder holding it, with a clear error when unreadable."""
    path = Path(path)
    if path.is_dir():
        path = path / "exploration_data.json"
    try:
        raw = path.read_bytes()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        data = json.loads(raw)
    except (OSError, EOFError, ValueError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("tasks"), list):
        raise ValueError(f"{path} has no 'tasks' list: not AgentVLN-Instruct")
    return data


class FrameReader:
    """Frames' encoded bytes (PNG or JPEG) from the scenes' LMDBs, each LMDB opened once (read-only) for all its frames."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._envs: dict[str, Any] = {}

    def get(self, scene_id: str, task_id: str, step: int) -> bytes | None:
        env = self._envs.get(scene_id)
        if env is None:
            env = self._envs[scene_id] = lmdb.open(str(self.root / f"{scene_id}.lmdb"), readonly=True, lock=False,
                                                   subdir=True)
        with env.begin() as txn:
            value = txn.get(lmdb_key(task_id, step))
            return bytes(value) if value is not None else None

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def __enter__(self) -> FrameReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""Episodes in the R2R-CE / VLN-CE on-disk format, and their generation from scenes.

On disk (``.json.gz`` or ``.json``): ``{"episodes": [...]}`` with episode_id, scene_id,
start_position, start_rotation, goals[{position, radius}], reference_path, info.geodesic_distance
and instruction.instruction_text - positions in Habitat's y-up frame ``(x, z, -y)`` of ours and
rotations as Habitat quaternions ``[x, y, z, w]``; the element, ``Episode``, and the only conversions
live in ``shared/contracts/episode.py`` (``sim/reset`` also takes an episode by content).

Splits: ``train`` and ``val_seen`` use the train scenes (seeds from 0), with different episodes;
``val_unseen`` uses held-out scenes (seeds from 500000).
"""

from __future__ import annotations

import gzip
import json
import math
import os
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ValidationError

from agentvln.services.sim.generator import generate, scene_id_for, seed_of
from agentvln.services.sim.instructions import generate_instruction, goal_candidates, goal_point
from agentvln.services.sim.navigation import NavGrid, path_length
from agentvln.shared.files import AllowedFiles, read_bounded
from agentvln.shared.geometry import subdivide
from agentvln.services.sim.scene import Scene
from agentvln.shared.contracts.episode import (SUCCESS_RADIUS, Episode, Goal, InstructionText, from_habitat,
                                               habitat_rotation_to_yaw, to_habitat, yaw_to_habitat_rotation)

Split = Literal["train", "val_seen", "val_unseen"]
SPLIT_SCENE_SEED0: dict[str, int] = {"train": 0, "val_seen": 0, "val_unseen": 500_000}
_SPLIT_STREAM = {"train": 1, "val_seen": 2, "val_unseen": 3}
MAX_EPISODE_FILE_BYTES = 512 * 1024 * 1024


# -- the file format (its element, Episode, is a shared contract) -------------------------------

class EpisodeFile(BaseModel):
    model_config = {"extra": "allow"}

    episodes: list[Episode]


def load_episodes(path: Path, max_bytes: int = MAX_EPISODE_FILE_BYTES) -> list[Episode]:
    """Read an R2R-CE episode file, with a clear error for anything unreadable, too large or malformed."""
    return parse_episodes(read_bounded(Path(path), max_bytes, "episode file"), str(path))


def parse_episodes(raw: bytes, name: str) -> list[Episode]:
    """Episodes from a file's (decompressed) bytes; ``name`` is how errors call the file."""
    try:
        data = json.loads(raw)
    except RecursionError:
        raise ValueError(f"episode file {name} is not (gzipped) JSON: nested too deeply") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"episode file {name} is not (gzipped) JSON: {exc}") from None
    try:
        return EpisodeFile.model_validate(data).episodes
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(map(str, first["loc"]))
        raise ValueError(f"episode file {name} is malformed at {where}: {first['msg']}") from None
    except RecursionError:
        raise ValueError(f"episode file {name} is malformed: nested too deeply") from None


class EpisodeFiles:
    """The episode files ``reset`` reads on a peer's request, each parsed once.

    Only files ``allowed`` takes are opened (``FileRefused``, ``FileTooLarge`` otherwise); the cache
    is keyed by the real file, its size and modification time (a ``../`` spelling of a file is that
    file, an edited file is read again) and keeps the ``cache_files`` most recently used.
    """

    def __init__(self, allowed: AllowedFiles, cache_files: int = 4) -> None:
        self.allowed = allowed
        self.cache_files = cache_files
        self._cache: OrderedDict[tuple[Path, int, int], dict[str, Episode]] = OrderedDict()

    def episode(self, requested: str | Path, episode_id: str) -> Episode:
        """Raises ``FileRefused``/``FileTooLarge``/``ValueError`` for the file, ``KeyError`` for the id."""
        real = self.allowed.resolve(requested)
        info = os.stat(real)
        key = (real, info.st_size, info.st_mtime_ns)
        episodes = self._cache.get(key)
        if episodes is None:
            raw = self.allowed.read(real)
            episodes = {str(e.episode_id): e for e in parse_episodes(raw, self.allowed.shown(real))}
            del raw
            self._cache[key] = episodes
            while len(self._cache) > self.cache_files:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        try:
            return episodes[str(episode_id)]
        except KeyError:
            raise KeyError(f"no episode {episode_id!r} in {self.allowed.shown(real)}") from None

    @property
    def cached(self) -> int:
        return len(self._cache)


def save_episodes(path: Path, episodes: list[Episode]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"episodes": [e.model_dump(mode="json") for e in episodes]}).encode()
    path.write_bytes(gzip.compress(text, mtime=0) if path.suffix == ".gz" else text)


# -- generation ---------------------------------------------------------------------------------

def split_scene_seeds(split: Split, scenes: int) -> list[int]:
    base = SPLIT_SCENE_SEED0[split]
    return list(range(base, base + scenes))


def scene_episodes(scene: Scene, grid: NavGrid, split: Split, count: int, first_id: int,
                   min_geodesic: float = 4.0, max_geodesic: float = 20.0, tries: int = 400) -> list[Episode]:
    """Up to ``count`` episodes in one scene, deterministic for (scene, split)."""
    rng = np.random.default_rng([scene.seed, _SPLIT_STREAM[split], 0x65706973])
    goals = goal_candidates(scene)
    episodes: list[Episode] = []
    for _ in range(tries):
        if len(episodes) >= count or not goals:
            break
        goal_obj = goals[int(rng.integers(len(goals)))]
        goal = goal_point(grid, goal_obj, rng)
        if goal is None:
            continue
        field_, _ = grid.distance_field(*goal)
        reach = np.isfinite(field_) & (field_ >= min_geodesic) & (field_ <= max_geodesic)
        options = np.argwhere(reach)
        if len(options) == 0:
            continue
        r, c = options[int(rng.integers(len(options)))]
        start = grid.center_of(int(r), int(c))
        if not grid.fits(*start):
            continue
        path = grid.shortest_path(start, goal)
        if len(path) < 2:
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        instruction = generate_instruction(rng, scene, path, yaw, goal_obj)
        if instruction is None:
            continue
        geodesic = float(grid.geodesic_in(field_, start))
        episodes.append(Episode(
            episode_id=first_id + len(episodes), trajectory_id=first_id + len(episodes), scene_id=scene.scene_id,
            start_position=to_habitat(*start), start_rotation=yaw_to_habitat_rotation(yaw),
            goals=[Goal(position=to_habitat(*goal), radius=SUCCESS_RADIUS)],
            reference_path=[to_habitat(*p) for p in resample(path, 2.0)],
            instruction=InstructionText(instruction_text=instruction.text),
            info={"geodesic_distance": round(geodesic, 4), "split": split, "goal_instance": goal_obj.instance,
                  "goal_category": goal_obj.category, "goal_room": scene.rooms[goal_obj.room].type,
                  "landmarks": [{"instance": m.instance, "name": m.name, "side": m.side} for m in instruction.landmarks],
                  "path_length": round(path_length(path), 4)},
        ))
    return episodes


def resample(path: list[tuple[float, float]], spacing: float) -> list[tuple[float, float]]:
    """Keep every vertex and add points so that no two consecutive points are over ``spacing`` apart."""
    return [(round(x, 4), round(y, 4)) for x, y in subdivide(path, spacing)]


def generate_split(split: Split, scenes: int, per_scene: int, radius: float = 0.18) -> Iterator[tuple[Scene, list[Episode]]]:
    """Scenes of a split with their episodes, one scene at a time (for progress bars)."""
    next_id = 0
    for seed in split_scene_seeds(split, scenes):
        scene = generate(seed)
        grid = NavGrid(scene, radius=radius)
        episodes = scene_episodes(scene, grid, split, per_scene, next_id)
        next_id += per_scene
        yield scene, episodes


def scene_for(episode: Episode) -> Scene:
    """The scene an episode names (regenerated from its id: scenes are a function of their seed)."""
    return generate(seed_of(episode.scene_key))


__all__ = ["SUCCESS_RADIUS", "Episode", "EpisodeFile", "EpisodeFiles", "generate_split", "load_episodes", "parse_episodes",
           "save_episodes", "scene_episodes", "scene_for", "scene_id_for", "Goal", "InstructionText", "from_habitat",
           "habitat_rotation_to_yaw", "to_habitat", "yaw_to_habitat_rotation"]

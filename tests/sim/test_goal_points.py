"""Goal points are beside their object: in its room, with no wall between them and its footprint."""

from __future__ import annotations

import numpy as np
import pytest

from agentvln.services.sim.episodes import Episode, generate_split, scene_episodes
from agentvln.services.sim.generator import generate
from agentvln.services.sim.instructions import footprint_distance, goal_candidates, goal_point
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.scene import Scene, SceneObject

REACH = 0.6


def _nearest_on_footprint(obj: SceneObject, p: np.ndarray) -> np.ndarray:
    parts = [q for q in obj.parts if q.blocks_floor] or obj.parts
    best, best_d = p, np.inf
    for q in parts:
        c = np.array(q.center[:2])
        if q.kind == "box":
            h = np.array(q.size[:2])
            target = np.clip(p, c - h, c + h)
        else:
            v = p - c
            n = float(np.hypot(*v))
            target = p if n <= q.size[0] else c + v * q.size[0] / n
        d = float(np.hypot(*(p - target)))
        if d < best_d:
            best, best_d = target, d
    return best


def _crosses_a_wall(scene: Scene, a: np.ndarray, b: np.ndarray, step: float = 0.005) -> bool:
    """Whether the segment a-b passes through a wall piece that blocks the floor (sampled every 5 mm)."""
    n = max(2, int(np.ceil(np.hypot(*(b - a)) / step)) + 1)
    pts = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
    for wall in (o for o in scene.objects if o.category == "wall"):
        for part in wall.parts:
            if not part.blocks_floor:
                continue
            (x, y), (hx, hy) = part.center[:2], part.size[:2]
            if ((np.abs(pts[:, 0] - x) <= hx) & (np.abs(pts[:, 1] - y) <= hy)).any():
                return True
    return False


def _beside(scene: Scene, obj: SceneObject, point: tuple[float, float]) -> list[str]:
    """What is wrong with ``point`` as the place to "stop next to" ``obj`` (empty: nothing)."""
    p = np.array(point, float)
    wrong = []
    if float(footprint_distance(obj, p[None])[0]) > REACH + 1e-9:
        wrong.append("out of reach")
    if not scene.rooms[obj.room].contains(*point):
        here = scene.room_at(*point)
        wrong.append(f"in the {here.type if here else 'no room'}, not the object's {scene.rooms[obj.room].type}")
    if _crosses_a_wall(scene, p, _nearest_on_footprint(obj, p)):
        wrong.append("a wall between it and the object")
    return wrong


def _check(split: str, scenes: int, per_scene: int) -> int:
    checked = 0
    for scene, episodes in generate_split(split, scenes, per_scene):
        grid = NavGrid(scene)
        for e in episodes:
            obj = scene.object(e.info["goal_instance"])
            assert grid.navigable[grid.cell_of(*e.goal)], (scene.scene_id, e.episode_id)
            wrong = _beside(scene, obj, e.goal)
            assert not wrong, f"{split} {scene.scene_id} episode {e.episode_id}: goal {e.goal} of {obj.name}: {wrong}"
            checked += 1
    return checked


def test_every_val_unseen_goal_point_is_beside_its_object() -> None:
    assert _check("val_unseen", 5, 5) == 25  # apt1-500003 held an across-the-wall goal point


def test_every_train_goal_point_is_beside_its_object() -> None:
    assert _check("train", 6, 5) == 30


@pytest.fixture(scope="module")
def plant_scene() -> tuple[Scene, NavGrid, SceneObject]:
    scene = generate(500003)
    plant = next(o for o in scene.furniture if o.name == "orange plant")
    return scene, NavGrid(scene), plant


def test_the_plant_against_the_bedroom_wall(plant_scene) -> None:
    """Benchmark episode 17 (val_unseen, apt1-500003): its goal point was in the bedroom, across the wall
    from the living room's orange plant, 0.58 m from the plant's footprint."""
    scene, grid, plant = plant_scene
    old = (5.325, 2.725)
    assert grid.is_navigable(*old) and float(footprint_distance(plant, np.array([old]))[0]) <= REACH
    assert _beside(scene, plant, old)  # in the bedroom, behind the wall
    episodes: list[Episode] = scene_episodes(scene, grid, "val_unseen", 5, 15)
    third = episodes[2]
    assert third.info["goal_instance"] == plant.instance
    assert third.goal != pytest.approx(old)
    assert not _beside(scene, plant, third.goal)
    for seed in range(200):  # every draw is beside the plant; some 14 % of the cells in reach are not
        point = goal_point(grid, plant, np.random.default_rng(seed))
        assert point is not None and not _beside(scene, plant, point), (seed, point)


def test_goal_points_already_beside_their_object_are_drawn_as_before(plant_scene) -> None:
    """The draw over every cell within reach is kept; only one that is not beside its object is redrawn."""
    scene, grid, _ = plant_scene
    cells = np.argwhere(grid.navigable)
    centres = (cells[:, ::-1] + 0.5) * grid.resolution
    kept = redrawn = 0
    for obj in goal_candidates(scene):
        near = np.nonzero(footprint_distance(obj, centres) <= REACH)[0]
        if len(near) == 0:  # nothing within reach (a fridge in a recess): no goal point, before or after
            assert goal_point(grid, obj, np.random.default_rng(0)) is None
            continue
        for seed in range(20):
            before = centres[int(np.random.default_rng(seed).choice(near))]
            after = goal_point(grid, obj, np.random.default_rng(seed))
            if _beside(scene, obj, tuple(before)):
                redrawn += 1
                assert after is not None and not _beside(scene, obj, after)
            else:
                kept += 1
                assert after == (float(before[0]), float(before[1]))
    assert kept and redrawn

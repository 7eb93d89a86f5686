"""Procedural apartments: deterministic, varied, connected, and described once."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from scipy import ndimage

from agentvln.services.sim.furniture import CATEGORIES
from agentvln.services.sim.generator import ROOM_FURNITURE, generate, scene_id_for, seed_of
from agentvln.services.sim.navigation import NavGrid

SEEDS = range(12)


@pytest.fixture(scope="module")
def scenes():
    return [generate(s) for s in SEEDS]


def test_same_seed_same_scene() -> None:
    assert generate(7).model_dump_json() == generate(7).model_dump_json()
    assert generate(7).model_dump_json() != generate(8).model_dump_json()


def test_scene_ids_name_generator_and_seed() -> None:
    assert scene_id_for(42) == "apt1-000042" and seed_of("apt1-000042") == 42
    for bad in ["", "apt2-000001", "apt1-12", "mp3d/x.glb", "apt1-00000x"]:
        with pytest.raises(ValueError, match="unknown scene"):
            seed_of(bad)


def test_rooms_and_furniture_vary(scenes) -> None:
    counts = [len(s.rooms) for s in scenes]
    assert min(counts) >= 3 and max(counts) <= 8 and len(set(counts)) >= 3
    types = {r.type for s in scenes for r in s.rooms}
    assert {"living_room", "kitchen", "bedroom", "bathroom", "office", "dining_room"} <= types
    categories = Counter(o.category for s in scenes for o in s.furniture)
    assert len(categories) >= 20, categories
    assert set(categories) <= set(CATEGORIES)
    colours = {o.colour for s in scenes for o in s.furniture}
    assert len(colours) >= 8
    sizes = {(s.width, s.depth) for s in scenes}
    assert len(sizes) == len(scenes)


def test_every_room_has_its_must_have_furniture(scenes) -> None:
    for scene in scenes:
        for room in scene.rooms:
            required = {c for c, _, lo, _ in ROOM_FURNITURE[room.type] if lo > 0}
            present = {o.category for o in scene.furniture if o.room == room.index}
            assert required <= present, (scene.scene_id, room.type, required - present)


def test_objects_stand_in_their_rooms_and_ids_are_unique(scenes) -> None:
    for scene in scenes:
        ids = [o.instance for o in scene.objects]
        assert len(ids) == len(set(ids)) and min(ids) == 1
        for obj in scene.furniture:
            room = scene.rooms[obj.room]
            assert room.contains(*obj.position), (scene.scene_id, obj.name)


def test_every_room_is_reachable(scenes) -> None:
    for scene in scenes[:6]:
        grid = NavGrid(scene)
        for room in scene.rooms:
            r0, c0 = grid.cell_of(room.x0 + 0.1, room.y0 + 0.1)
            r1, c1 = grid.cell_of(room.x1 - 0.1, room.y1 - 0.1)
            assert grid.navigable[r0:r1, c0:c1].sum() * grid.resolution**2 > 1.0, (scene.scene_id, room.type)
        labels, count = ndimage.label(grid.navigable)
        assert count == 1


def test_doors_join_rooms_that_touch(scenes) -> None:
    for scene in scenes:
        for door in scene.doors:
            a, b = (scene.rooms[i] for i in door.rooms)
            x, y = door.position
            assert a.contains(x, y) and b.contains(x, y)


def test_nav_grid_respects_clearance(scenes) -> None:
    grid = NavGrid(scenes[0])
    cells = np.argwhere(grid.navigable)
    centres = (cells[:, ::-1] + 0.5) * grid.resolution
    assert (grid.footprints.clearance(centres) > grid.radius).all()


def test_topdown_picture_shows_rooms_path_and_agent(scenes) -> None:
    import cv2

    from agentvln.services.sim.topdown import render_topdown, topdown_png

    scene = scenes[0]
    plain = render_topdown(scene, pixels_per_metre=40)
    assert plain.shape == (int(scene.depth * 40) + 40, int(scene.width * 40) + 40, 3)
    grid = NavGrid(scene)
    cells = np.argwhere(grid.navigable)
    a, b = grid.center_of(*cells[0]), grid.center_of(*cells[-1])
    drawn = render_topdown(scene, pixels_per_metre=40, path=grid.shortest_path(a, b), agent=(a[0], a[1], 0.0))
    changed = (np.abs(drawn.astype(int) - plain.astype(int)).sum(axis=2) > 0).mean()
    assert 0.001 < changed < 0.2  # the path and the agent, not a repaint
    png = topdown_png(scene)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape[2] == 3

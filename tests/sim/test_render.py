"""MuJoCo rendering: exact metric depth, instance ids that agree with the scene, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.sim.generator import _structure
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.scene import WALL_THICKNESS, Room, Scene
from agentvln.services.sim.world import SimWorld
from agentvln.shared.geometry import backproject_to_world


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    w.load("apt1-000002")
    yield w
    w.close()


@pytest.fixture(scope="module")
def box_room() -> Scene:
    """One empty 4 x 3 m room: walls at known places."""
    room = Room(index=0, type="living_room", x0=0.0, y0=0.0, x1=4.0, y1=3.0)
    walls = [("y", 0.0, 0.0, 4.0), ("y", 3.0, 0.0, 4.0), ("x", 0.0, 0.0, 3.0), ("x", 4.0, 0.0, 3.0)]
    return Scene(scene_id="box", generator="test", seed=0, width=4.0, depth=3.0, rooms=[room], doors=[],
                 objects=_structure([room], [], walls, 4.0, 3.0))


def test_depth_of_a_wall_at_a_known_distance_is_exact(box_room: Scene) -> None:
    world = SimWorld()
    try:
        x_face = 4.0 - WALL_THICKNESS / 2  # inner face of the east wall
        world.use(box_room, NavGrid(box_room), x_face - 1.7, 1.5, 0.0)
        frame = world.observe(instances=True)
    finally:
        world.close()
    assert np.allclose(frame.depth[230:250, 310:330], 1.7, atol=1e-4)
    # z-depth, not ray length: the wall reads 1.7 m off-centre too (it spans |u - cx| < fx * 1.45 / 1.7)
    wall_rows = frame.depth[200:280, 140:500]
    assert np.allclose(wall_rows, 1.7, atol=1e-3)
    assert frame.depth[479, 320] == pytest.approx(1.25 / ((479 - 239.5) / frame.intrinsics.fy), abs=2e-3)
    # back-projecting the centre patch lands on the wall plane (equations 6-7 agree with the renderer)
    vs, us = np.mgrid[230:250, 310:330]
    points = backproject_to_world(frame.intrinsics, frame.pose, us, vs, frame.depth[230:250, 310:330])
    assert np.allclose(points[..., 0], x_face, atol=1e-3)
    categories = box_room.instance_categories()
    assert categories[int(frame.instance[240, 320])] == "wall"
    assert categories[int(frame.instance[470, 320])] == "floor"
    assert categories[int(frame.instance[5, 320])] == "ceiling"


def test_instance_ids_agree_with_the_scene(world: SimWorld) -> None:
    scene = world.scene
    checked = 0
    for obj in scene.furniture:
        if obj.category in ("rug",) or checked >= 6:
            continue
        top = max(p.z_range[1] for p in obj.parts if p.blocks_floor) if any(p.blocks_floor for p in obj.parts) else 0
        if top < 0.6:
            continue
        ox, oy = obj.position
        for yaw in np.linspace(-math.pi, math.pi, 16, endpoint=False):
            x, y = ox - 1.6 * math.cos(yaw), oy - 1.6 * math.sin(yaw)
            if world.grid.fits(x, y) and scene.room_at(x, y) is not None and scene.room_at(x, y).index == obj.room:
                world.load(scene.scene_id, x, y, float(yaw))
                frame = world.observe(instances=True)
                mask = frame.instance == obj.instance
                if mask.sum() < 200:
                    continue
                # the object's pixels carry its id, and sit at the object's distance
                vs, us = np.nonzero(mask)
                pts = backproject_to_world(frame.intrinsics, frame.pose, us, vs, frame.depth[vs, us])
                inside = np.hypot(pts[:, 0] - ox, pts[:, 1] - oy) < 1.6
                assert inside.mean() > 0.97, (obj.name, inside.mean())
                checked += 1
                break
    assert checked >= 3


def test_rendering_is_deterministic(world: SimWorld) -> None:
    world.load("apt1-000002")
    a = world.renderer.render(world.body.x, world.body.y, 0.4)
    b = world.renderer.render(world.body.x, world.body.y, 0.4)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)
    assert a[0].dtype == np.uint8 and a[1].dtype == np.float32 and a[2].dtype == np.int32


def test_unknown_scene_is_a_clear_error(world: SimWorld) -> None:
    with pytest.raises(ValueError, match="unknown scene"):
        world.load("not-a-scene")
    assert world.observe().rgb.shape == (480, 640, 3)  # still usable


def test_osmesa_fallback_renders_the_same_images(tmp_path) -> None:
    """The OSMesa route (no EGL) gives the same bytes as EGL (the GL backend is fixed per process)."""
    import subprocess
    import sys

    script = (
        "import sys, hashlib, numpy as np\n"
        "from agentvln.services.sim.world import SimWorld\n"
        "w = SimWorld(backend=sys.argv[1]); w.load('apt1-000002'); w.body.yaw = 0.7\n"
        "rgb, depth, ids = w.renderer.render(w.body.x, w.body.y, w.body.yaw)\n"
        "print(hashlib.sha256(rgb.tobytes() + depth.tobytes() + ids.tobytes()).hexdigest()); w.close()\n"
    )
    hashes = {}
    for backend in ("egl", "osmesa"):
        env = {k: v for k, v in __import__("os").environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
        done = subprocess.run([sys.executable, "-c", script, backend], capture_output=True, text=True, timeout=120,
                              env=env)
        assert done.returncode == 0, done.stderr[-2000:]
        hashes[backend] = done.stdout.strip().splitlines()[-1]
    assert hashes["egl"] == hashes["osmesa"]

"""Motion never passes through anything; geodesics are sound."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.sim.body import Body, noise_scale
from agentvln.services.sim.generator import generate
from agentvln.services.sim.navigation import NavGrid, path_length


@pytest.fixture(scope="module", params=[1, 4, 9])
def grid(request) -> NavGrid:
    return NavGrid(generate(request.param))


def _random_start(grid: NavGrid, rng: np.random.Generator) -> tuple[float, float]:
    cells = np.argwhere(grid.navigable)
    return grid.center_of(*cells[int(rng.integers(len(cells)))])


def _sampled_clear(grid: NavGrid, a: tuple[float, float], b: tuple[float, float]) -> bool:
    """An independent check of a straight move: clearance every 5 mm along it."""
    n = max(2, int(math.dist(a, b) / 0.005) + 1)
    return bool((grid.footprints.clearance(np.linspace(a, b, n)) >= grid.radius - 1e-9).all())


def test_segment_clearance_is_exact(grid: NavGrid) -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        a = tuple(rng.uniform(0, [grid.scene.width, grid.scene.depth]))
        b = tuple(np.array(a) + rng.normal(0, 0.7, 2))
        exact = grid.footprints.segment_clearance(a, b)
        sampled = grid.footprints.clearance(np.linspace(a, b, 2000)).min()
        assert exact <= sampled + 1e-9 and sampled - exact < 2e-3


def test_random_walks_never_cross_walls_or_objects(grid: NavGrid) -> None:
    rng = np.random.default_rng(0)
    body = Body(grid, *_random_start(grid, rng), yaw=0.0)
    blocked = 0
    for _ in range(3000):
        a = rng.integers(0, 4)
        if a <= 1:
            blocked += body.forward(0.25).collided
        else:
            body.turn(math.radians(15) * (1 if a == 2 else -1))
    points = np.array(body.trajectory)
    assert (grid.footprints.clearance(points) >= grid.radius - 1e-9).all()
    for a, b in zip(points, points[1:], strict=False):  # the straight moves between them are clear too
        assert _sampled_clear(grid, tuple(a), tuple(b))
    assert blocked > 0 and body.collisions == blocked


def test_velocity_mode_respects_walls(grid: NavGrid) -> None:
    rng = np.random.default_rng(1)
    body = Body(grid, *_random_start(grid, rng), yaw=0.3)
    for _ in range(1500):
        body.drive(float(rng.uniform(-0.2, 0.5)), float(rng.uniform(-1, 1)), 0.05)
    assert (grid.footprints.clearance(np.array(body.trajectory)) >= grid.radius - 1e-9).all()


def test_blocked_move_is_reported_and_stops_short(grid: NavGrid) -> None:
    rng = np.random.default_rng(2)
    body = Body(grid, *_random_start(grid, rng), yaw=0.0)
    for _ in range(400):
        if body.forward(0.25).collided:
            break
    else:
        pytest.fail("never reached a wall")
    result = body.forward(0.25)
    assert result.collided and result.moved < 0.03


def test_geodesic_at_least_euclidean_and_paths_are_clear(grid: NavGrid) -> None:
    rng = np.random.default_rng(3)
    for _ in range(8):
        a, b = _random_start(grid, rng), _random_start(grid, rng)
        geodesic = grid.geodesic(a, b)
        assert geodesic >= math.dist(a, b) - 1e-6
        path = grid.shortest_path(a, b)
        assert path[0] == a and path[-1] == b
        for p, q in zip(path, path[1:], strict=False):
            assert _sampled_clear(grid, p, q) and grid.segment_clear(p, q)
        assert path_length(path) <= geodesic + 1e-6  # string pulling only shortens the grid path
        assert path_length(path) >= math.dist(a, b) - 1e-6


def test_a_bad_start_is_refused(grid: NavGrid) -> None:
    with pytest.raises(ValueError, match="not a free spot"):
        Body(grid, -1.0, -1.0, 0.0)
    body = Body(grid, *_random_start(grid, np.random.default_rng(4)), yaw=0.0)
    with pytest.raises(ValueError):
        body.forward(math.nan)
    with pytest.raises(ValueError):
        body.turn(math.inf)


def test_actuation_noise_is_the_official_scheme() -> None:
    assert noise_scale(0.0, 1, "s", "t", 0, "forward") == 1.0
    scales = [noise_scale(0.2, 7, "apt1-000001", "3", step, "forward") for step in range(500)]
    assert all(0.8 <= s <= 1.2 for s in scales) and np.std(scales) > 0.05
    assert scales == [noise_scale(0.2, 7, "apt1-000001", "3", step, "forward") for step in range(500)]
    with pytest.raises(ValueError):
        noise_scale(1.0, 0, "", "", 0, "forward")


def test_sliding_follows_obstacles_and_never_crosses_them(grid: NavGrid) -> None:
    """habitat-sim's allow_sliding: a blocked move keeps its free component; still reported as blocked."""
    rng = np.random.default_rng(7)
    gained = 0
    for _ in range(300):
        start, yaw = _random_start(grid, rng), float(rng.uniform(-math.pi, math.pi))
        stiff, slider = Body(grid, *start, yaw=yaw), Body(grid, *start, yaw=yaw, sliding=True)
        a, b = stiff.forward(0.5), slider.forward(0.5)
        assert grid.fits(slider.x, slider.y) and b.moved >= a.moved - 1e-9
        if not a.collided:  # a free move is the same move
            assert not b.collided and (slider.x, slider.y) == (stiff.x, stiff.y)
        gained += a.collided and b.moved > a.moved + 0.05
    assert gained > 0
    walker = Body(grid, *_random_start(grid, rng), yaw=0.0, sliding=True)
    for _ in range(2000):
        if rng.integers(0, 3):
            walker.forward(0.25)
        else:
            walker.turn(math.radians(15) * (1 if rng.integers(0, 2) else -1))
    assert (grid.footprints.clearance(np.array(walker.trajectory)) >= grid.radius - 1e-9).all()

"""Path search, keep-out zones and the two followers, without processes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.planner.follower import PurePursuit, VertexFollower
from agentvln.services.planner.search import Grid, astar, in_keepout, keepout_mask, nearest_passable, smooth, weights
from agentvln.services.sim.body import Body
from agentvln.services.sim.generator import generate
from agentvln.services.sim.navigation import NavGrid


def _grid_from_truth(nav: NavGrid, margin: float = 0.0) -> Grid:
    """A costmap from the true navigability: lethal where the disc does not fit, inscribed within ``margin``."""
    from scipy import ndimage

    cost = np.where(nav.navigable, 0, 254).astype(np.uint8)
    if margin > 0:
        near = ndimage.distance_transform_edt(nav.navigable) * nav.resolution <= margin
        cost[near & nav.navigable] = 253
    return Grid(cost=cost, resolution=nav.resolution, origin=(0.0, 0.0))


@pytest.fixture(scope="module")
def nav() -> NavGrid:
    return NavGrid(generate(4))


def test_astar_then_smoothing_finds_the_geodesic(nav: NavGrid) -> None:
    """pyastar2d prices diagonal steps like straight ones, so its raw paths zig-zag; smoothing them on
    the costmap gives a path no longer than the 8-connected geodesic, and never through obstacles."""
    grid = _grid_from_truth(nav)
    w = weights(grid, allow_unknown=False)
    cells = np.argwhere(nav.navigable)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a, b = (tuple(int(v) for v in cells[rng.integers(len(cells))]) for _ in range(2))
        path = astar(w, a, b)
        assert path is not None and path[0] == a and path[-1] == b
        assert all(nav.navigable[r, c] for r, c in path)
        short = smooth(path, w)
        length = sum(math.dist(p, q) for p, q in zip(short, short[1:], strict=False)) * nav.resolution
        geodesic = nav.geodesic(nav.center_of(*a), nav.center_of(*b))
        straight = math.dist(a, b) * nav.resolution
        assert straight - 1e-6 <= length <= geodesic + 0.05
        for p, q in zip(short, short[1:], strict=False):
            if max(abs(q[0] - p[0]), abs(q[1] - p[1])) == 1:
                continue  # a single A* step between two navigable cells
            n = max(abs(q[0] - p[0]), abs(q[1] - p[1])) * 2 + 1
            rows = np.round(np.linspace(p[0], q[0], n)).astype(int)
            cols = np.round(np.linspace(p[1], q[1], n)).astype(int)
            assert nav.navigable[rows, cols].all()


def test_unreachable_goals_give_none() -> None:
    cost = np.zeros((50, 50), np.uint8)
    cost[:, 25] = 254
    w = weights(Grid(cost, 0.05, (0, 0)), allow_unknown=False)
    assert astar(w, (5, 5), (5, 45)) is None
    cost[:, 25] = 255  # unknown: passable only toward frontiers
    g = Grid(cost, 0.05, (0, 0))
    assert astar(weights(g, allow_unknown=False), (5, 5), (5, 45)) is None
    assert astar(weights(g, allow_unknown=True), (5, 5), (5, 45)) is not None


def test_keepout_zones_are_never_entered() -> None:
    grid = Grid(np.zeros((80, 80), np.uint8), 0.05, (0.0, 0.0))
    zone = [[(1.5, 0.0), (2.5, 0.0), (2.5, 3.5), (1.5, 3.5)]]
    w = weights(grid, allow_unknown=False, keepout=zone)
    mask = keepout_mask(grid, zone)
    path = astar(w, grid.cell(0.5, 0.5), grid.cell(3.5, 0.5))
    assert path is not None and not any(mask[r, c] for r, c in path)
    assert max(grid.center(r, c)[1] for r, c in path) > 3.5  # it went around the zone
    assert in_keepout((2.0, 1.0), zone) and not in_keepout((0.5, 0.5), zone)


def test_smoothing_stays_on_cheap_cells() -> None:
    cost = np.zeros((60, 60), np.uint8)
    cost[20:40, 20:40] = 254
    w = weights(Grid(cost, 0.05, (0, 0)), allow_unknown=False)
    path = astar(w, (10, 10), (50, 50))
    short = smooth(path, w)
    assert len(short) < len(path) and short[0] == path[0] and short[-1] == path[-1]
    for a, b in zip(short, short[1:], strict=False):
        n = max(abs(b[0] - a[0]), abs(b[1] - a[1])) * 2 + 1
        rows = np.round(np.linspace(a[0], b[0], n)).astype(int)
        cols = np.round(np.linspace(a[1], b[1], n)).astype(int)
        assert np.isfinite(w[rows, cols]).all()


def test_nearest_passable_snaps_only_nearby() -> None:
    cost = np.full((20, 20), 254, np.uint8)
    cost[10, 15] = 0
    w = weights(Grid(cost, 0.05, (0, 0)), allow_unknown=False)
    assert nearest_passable(w, (10, 12), 4) == (10, 15)
    assert nearest_passable(w, (10, 2), 4) is None


def _truth_path(nav: NavGrid, a: tuple[float, float], b: tuple[float, float]) -> list[tuple[float, float]]:
    grid = _grid_from_truth(nav, margin=0.1)  # the margin perception's costmap inflates by
    w = weights(grid, allow_unknown=False)
    cells = astar(w, grid.cell(*a), grid.cell(*b))
    assert cells is not None
    return [grid.center(r, c) for r, c in smooth(cells, w)[1:]] + [b]


def _far_pair(nav: NavGrid, rng: np.random.Generator) -> tuple[tuple[float, float], tuple[float, float]]:
    clear = np.argwhere(np.asarray(_grid_from_truth(nav, 0.1).cost) == 0)
    while True:
        a, b = (nav.center_of(*clear[rng.integers(len(clear))]) for _ in range(2))
        if 3.0 < nav.geodesic(a, b) < 12.0:
            return a, b


def test_primitive_follower_reaches_goals_without_collisions(nav: NavGrid) -> None:
    rng = np.random.default_rng(1)
    for _ in range(6):
        a, b = _far_pair(nav, rng)
        path = _truth_path(nav, a, b)
        body = Body(nav, *a, yaw=float(rng.uniform(-math.pi, math.pi)))
        follower = VertexFollower(path, forward_step=0.25, turn_step=math.radians(15))
        for _ in range(400):
            if math.dist((body.x, body.y), b) <= 0.3:
                break
            kind, amount = follower.next(body.x, body.y, body.yaw)
            result = body.forward(amount) if kind == "forward" else body.turn(amount)
            assert not result.collided
        assert math.dist((body.x, body.y), b) <= 0.3


def test_pure_pursuit_reaches_goals_within_limits(nav: NavGrid) -> None:
    rng = np.random.default_rng(2)
    for _ in range(4):
        a, b = _far_pair(nav, rng)
        path = _truth_path(nav, a, b)
        body = Body(nav, *a, yaw=0.0)
        control = PurePursuit(path, max_v=0.4, max_omega=1.0, max_accel=0.5)
        last_v = 0.0
        for _ in range(3000):
            if math.dist((body.x, body.y), b) <= 0.3:
                break
            v, omega = control.command(body.x, body.y, body.yaw, 0.05)
            assert abs(v) <= 0.4 + 1e-9 and abs(omega) <= 1.0 + 1e-9
            assert abs(v - last_v) <= 0.5 * 0.05 + 1e-9  # acceleration limit
            last_v = v
            assert not body.drive(v, omega, 0.05).collided
        assert math.dist((body.x, body.y), b) <= 0.3


class _StubPerception:
    """The planner's one seam to perception: its `map` reply."""

    def __init__(self, reply: dict) -> None:
        self.reply = reply
        from agentvln.services.planner.settings import PlannerSettings

        self.settings = PlannerSettings(map_max_age_s=5.0)

    async def perception(self, skill: str, request: object, output: type) -> object:
        defaults = {"resolution": 0.05, "origin": [0, 0], "shape": [0, 0], "explored_m2": 0.0, "updated_at": 0.0}
        return output.model_validate({**defaults, **self.reply})  # as PlannerState.perception validates


@pytest.mark.parametrize(("reply", "code"), [
    ({"frames": 0, "costmap": None}, "no_map"),
    ({"frames": 3, "costmap": {"dtype": "uint8", "shape": [2, 2], "data": bytes(4)}, "resolution": 0.05,
      "origin": [0, 0], "updated_at": 1.0}, "stale_map"),
])
async def test_missing_or_stale_maps_are_refused(reply: dict, code: str) -> None:
    from agentvln.services.planner.skills import _grid
    from agentvln.shared.skills import SkillError

    with pytest.raises(SkillError) as exc:
        await _grid(_StubPerception(reply))  # type: ignore[arg-type]
    assert exc.value.code == code

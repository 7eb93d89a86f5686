"""The navigate loop in-process: every termination reason, replanning on a growing map, failed replans,
the velocity budget and limits, e-stop and cancel, keep-out zones - against a simulated disc body and
a scripted perception map, on a virtual clock (no processes, no waiting)."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import pytest
from scipy import ndimage

from agentvln.shared.safety import EstopLatch
from agentvln.services.planner import skills as planner
from agentvln.services.planner.search import Grid, KeepOut, keepout_mask
from agentvln.services.planner.settings import PlannerSettings
from agentvln.services.planner.skills import MoveRequest, NavigateRequest, move, navigate
from agentvln.services.planner.state import PlannerState
from agentvln.services.sim.body import Body
from agentvln.shared.messages import BodyState
from agentvln.shared.skills import SkillContext, SkillError
from pydantic import BaseModel

ResultT = TypeVar("ResultT", bound=BaseModel)

RES, RADIUS, MARGIN = 0.05, 0.18, 0.1
W, H = 8.0, 6.0  # metres: one room, walls all round


def room(*walls: tuple[float, float, float, float]) -> np.ndarray:
    """Occupied cells: the border, and each wall rectangle (x0, y0, x1, y1) in metres."""
    occupied = np.zeros((int(H / RES), int(W / RES)), bool)
    occupied[:2, :] = occupied[-2:, :] = occupied[:, :2] = occupied[:, -2:] = True
    for x0, y0, x1, y1 in walls:
        occupied[int(y0 / RES):int(math.ceil(y1 / RES)), int(x0 / RES):int(math.ceil(x1 / RES))] = True
    return occupied


def costmap(occupied: np.ndarray) -> np.ndarray:
    """Nav2 costs the way perception makes them: lethal, inscribed within the radius, a decaying margin."""
    clearance = ndimage.distance_transform_edt(~occupied) * RES
    cost = np.zeros(occupied.shape, np.uint8)
    ramp = np.clip(1.0 - (clearance - RADIUS) / MARGIN, 0.0, 1.0)
    inflated = clearance <= RADIUS + MARGIN
    cost[inflated] = (ramp[inflated] * 252).astype(np.uint8) + 1
    cost[clearance <= RADIUS] = 253
    cost[occupied] = 254
    return cost


class Floor:
    """The body's truth for ``Body``: the disc fits where its centre is more than its radius from a wall."""

    radius = RADIUS

    def __init__(self, occupied: np.ndarray) -> None:
        self.clearance = ndimage.distance_transform_edt(~occupied) * RES

    def fits(self, x: float, y: float) -> bool:
        r, c = int(y / RES), int(x / RES)
        return 0 <= r < self.clearance.shape[0] and 0 <= c < self.clearance.shape[1] and \
            self.clearance[r, c] > RADIUS + RES


class Clock:
    """Virtual time: the control-period sleep advances it, so velocity runs take no wall time."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep(self, dt: float) -> None:
        self.t += dt
        await asyncio.sleep(0)


class FakePlanner(PlannerState):
    """The planner's state with its two seams replaced: the body (a ``Body`` on ``truth``) and the
    perception map (``maps(call_number)`` gives the occupied cells the map shows, or a whole reply)."""

    def __init__(self, settings: PlannerSettings, truth: np.ndarray, maps: Callable[[int], Any],
                 start: tuple[float, float, float] = (1.0, 3.0, 0.0), clock: Clock | None = None) -> None:
        self.settings = settings
        self.session = None  # type: ignore[assignment]
        self.latch = EstopLatch(None, settings.keys, lambda engaged: None, authority="none")  # type: ignore[arg-type]
        self.estop = False
        self.motion = asyncio.Lock()
        self.active = None
        self.body_state = None
        self._keepout = KeepOut(settings.keepout, self.geometry.radius, settings.keepout_margin)
        self.truth = Body(Floor(truth), *start)  # type: ignore[arg-type]
        self.maps, self.map_calls = maps, 0
        self.virtual = clock or Clock()
        self.clock, self.sleep = self.virtual.now, self.virtual.sleep  # injected, as PlannerState allows
        self.v = self.omega = 0.0
        self.drives: list[tuple[float, float]] = []
        self.on_drive: Callable[[FakePlanner], None] | None = None
        self.act_seconds = 0.0  # virtual seconds one primitive takes

    def _state(self, collided: bool = False) -> BodyState:
        b = self.truth
        return BodyState(seq=0, x=b.x, y=b.y, yaw=b.yaw, v=self.v, omega=self.omega,
                         estop=self.estop or self.body_estop, collided=collided)

    async def drive(self, v: float, omega: float) -> None:
        """A velocity tick: an answered drive query, or (the default) a put on the stream, which an
        e-stopped body drops without a word (the planner sees the e-stop in the body's state)."""
        if self.settings.velocity_transport == "query":
            return await super().drive(v, omega)  # PlannerState.drive -> self.body("drive", ...)
        self.refuse_if_estopped()
        if self.body_estop:
            return
        self._body("drive", {"v": v, "omega": omega})

    async def body(self, skill: str, request: BaseModel, output: type[ResultT], timeout: float = 10.0) -> ResultT:
        """The body's reply, validated into ``output`` as ``PlannerState.body`` does."""
        return output.model_validate(self._body(skill, request.model_dump(exclude_none=True)))

    def _body(self, skill: str, request: dict[str, Any]) -> dict[str, Any]:
        if skill in ("act", "drive") and self.body_estop:
            raise SkillError("estop", "the e-stop is engaged")
        if skill == "act":
            self.virtual.t += self.act_seconds
            if "forward" in request:
                result = self.truth.forward(request["forward"])
            elif "turn" in request:
                result = self.truth.turn(math.radians(request["turn"]))
            elif request["action"] == "forward":
                result = self.truth.forward(self.geometry.forward_step)
            else:
                result = self.truth.turn(math.radians(15.0 if request["action"] == "left" else -15.0))
            return {"moved": result.moved, "turned": math.degrees(result.turned), "collided": result.collided,
                    "state": self._state(result.collided).model_dump()}
        if skill == "drive":
            if self.on_drive is not None:
                self.on_drive(self)
                if self.body_estop:
                    raise SkillError("estop", "the e-stop is engaged")
            self.v, self.omega = request["v"], request["omega"]
            self.drives.append((self.v, self.omega))
            return {"v": self.v, "omega": self.omega, "clamped": False, "deadman_s": 0.5}
        raise AssertionError(skill)

    body_estop = False  # the body's own latched e-stop (the planner's is ``estop``)

    async def pose(self) -> BodyState:
        collided = False
        if self.v or self.omega:  # velocity mode: one control period passes between poses
            collided = self.truth.drive(self.v, self.omega, 1.0 / self.settings.control_hz).collided
        self.body_state = self._state(collided)
        return self.body_state

    async def perception(self, skill: str, request: BaseModel, output: type[ResultT],
                         timeout: float = 10.0) -> ResultT:
        assert skill == "map"
        shown = self.maps(self.map_calls)
        self.map_calls += 1
        if isinstance(shown, dict):
            reply = {"resolution": RES, "origin": [0.0, 0.0], "shape": [0, 0], "explored_m2": 0.0, "frames": 0,
                     "updated_at": 0.0, **shown}
        else:
            reply = {"frames": self.map_calls, "costmap": costmap(shown), "resolution": RES, "origin": [0.0, 0.0],
                     "shape": list(shown.shape), "explored_m2": 0.0, "updated_at": time.time()}
        return output.model_validate(reply)


@pytest.fixture
def virtual_clock() -> Clock:
    return Clock()


def _settings(**values: Any) -> PlannerSettings:
    return PlannerSettings(_env_file=None, **values)  # type: ignore[call-arg]


async def _navigate(state: FakePlanner, request: dict[str, Any],
                    events: list | None = None) -> tuple[planner.NavigateResult, SkillContext]:
    ctx = SkillContext(planner.skills["navigate"], "call-1", state,
                       publish=(events.append if events is not None else None))
    return await navigate(NavigateRequest(**request), ctx), ctx


def _plans(events: list) -> list[list[tuple[float, float]]]:
    return [[tuple(p) for p in e.data["plan"]] for e in events if "plan" in e.data]


GOAL = {"point": (7.0, 3.0)}
WALL_WITH_GAP = (3.9, 1.4, 4.1, 6.0)  # x = 4 m, open below y = 1.4 m
WALL = (3.9, 0.0, 4.1, 6.0)


# -- termination reasons (discrete body) ------------------------------------------------------------

async def test_reached(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(), room(), lambda _: room(), clock=virtual_clock)
    events: list = []
    result, _ = await _navigate(state, GOAL, events)
    assert result.reason == "reached" and result.final_distance <= 0.3 and result.collisions == 0
    assert result.detail is None and result.replans >= 1 and _plans(events)  # the plan is in the progress


async def test_steps_exhausted(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(), room(), lambda _: room(), clock=virtual_clock)
    result, _ = await _navigate(state, {**GOAL, "max_steps": 5})
    assert result.reason == "steps_exhausted" and result.steps == 5 and "5 primitives" in result.detail
    assert result.path_length == pytest.approx(5 * 0.25)


async def test_timeout(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(max_seconds=2.0), room(), lambda _: room(), clock=virtual_clock)
    state.act_seconds = 0.6  # a slow body: each primitive takes 0.6 s
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "timeout" and result.steps == 4 and "2 s budget" in result.detail


async def test_blocked_by_an_obstacle_the_map_does_not_show(virtual_clock: Clock) -> None:
    """The map shows an open room; the body meets a wall: no progress for blocked_steps primitives (recovery
    off: tests/planner/test_recovery.py has what a blocked navigate does with it)."""
    state = FakePlanner(_settings(recovery_enabled=False), room(WALL), lambda _: room(), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "blocked" and "12 primitives" in result.detail
    assert result.collisions >= 10 and state.truth.x < 4.0
    assert result.steps < 40  # it stops soon after the wall, not after the 200-step budget


async def test_an_unreachable_goal_ends_no_path_at_once(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(), room(WALL), lambda _: room(WALL), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "no_path" and result.steps == 0 and "no path" in result.detail
    assert (state.truth.x, state.truth.y) == (1.0, 3.0)


async def test_replans_follow_the_growing_map(virtual_clock: Clock) -> None:
    """The first map shows an open room; from the first replan on it shows the wall (with a gap) the body
    would have hit: the new plan goes through the gap, and the goal is reached without a collision."""
    state = FakePlanner(_settings(), room(WALL_WITH_GAP), lambda n: room() if n == 0 else room(WALL_WITH_GAP),
                        clock=virtual_clock)
    events: list = []
    result, _ = await _navigate(state, GOAL, events)
    assert result.reason == "reached" and result.collisions == 0 and result.replans >= 2
    plans = _plans(events)
    assert len(plans) >= 2 and plans[0] != plans[1]
    assert all(abs(y - 3.0) < 0.1 for _, y in plans[0])  # straight at the goal, through the unseen wall
    assert any(y < 1.4 and 3.5 < x < 4.5 for x, y in plans[1])  # through the gap
    assert state.map_calls >= 2


# -- failed replans -----------------------------------------------------------------------------------

def _stale_after_first(occupied: np.ndarray) -> Callable[[int], Any]:
    def maps(n: int) -> Any:
        if n == 0:
            return occupied
        return {"frames": 1, "costmap": costmap(occupied), "resolution": RES, "origin": [0.0, 0.0],
                "updated_at": time.time() - 1000}
    return maps


async def test_a_stale_map_keeps_the_last_plan_with_a_warning(virtual_clock: Clock,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    state = FakePlanner(_settings(max_replan_failures=100), room(), _stale_after_first(room()), clock=virtual_clock)
    with caplog.at_level(logging.WARNING, logger="agentvln.services.planner.skills"):
        result, _ = await _navigate(state, GOAL)
    assert result.reason == "reached" and result.replans == 0 and result.replan_failures >= 3
    assert "stale_map" in result.detail and "last plan was kept" in result.detail
    assert any("keeping the last plan" in r.getMessage() for r in caplog.records)


async def test_failed_replans_in_a_row_end_map_unavailable(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(max_replan_failures=3), room(), _stale_after_first(room()), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "map_unavailable" and result.replan_failures == 3
    assert result.steps == 3 * 4 and "3 replans in a row failed" in result.detail and "stale_map" in result.detail


async def test_a_route_the_updated_map_closes_ends_no_path(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(), room(), lambda n: room() if n == 0 else room(WALL), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "no_path" and result.replan_failures == 3 and result.steps == 12
    assert "A* found no path" in result.detail


# -- velocity bodies ------------------------------------------------------------------------------------

def _velocity(**values: Any) -> PlannerSettings:
    return _settings(body_mode="velocity", **values)


def _within_limits(drives: list[tuple[float, float]], s: PlannerSettings) -> None:
    dt = 1.0 / s.control_hz
    previous = (0.0, 0.0)
    for v, omega in drives:
        assert abs(v - previous[0]) <= s.max_accel * dt + 1e-9, (previous, (v, omega))
        assert abs(omega - previous[1]) <= s.max_alpha * dt + 1e-9, (previous, (v, omega))
        assert abs(v) <= s.max_v + 1e-9 and abs(omega) <= s.max_omega + 1e-9
        previous = (v, omega)


async def test_velocity_navigation_reaches_within_limits_and_ramps_down(virtual_clock: Clock) -> None:
    s = _velocity(max_alpha=0.8)  # a configurable angular acceleration limit
    state = FakePlanner(s, room(WALL_WITH_GAP), lambda _: room(WALL_WITH_GAP), start=(1.0, 3.0, math.pi / 2),
                        clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "reached" and result.collisions == 0
    _within_limits(state.drives, s)  # the halt included: it ramps down, never jumps
    assert state.drives[-1] == (0.0, 0.0)
    assert result.steps > s.max_steps  # control ticks: not what limits a velocity run


async def test_velocity_budget_is_distance_not_ticks(virtual_clock: Clock) -> None:
    s = _velocity()
    state = FakePlanner(s, room(), lambda _: room(), clock=virtual_clock)
    result, _ = await _navigate(state, {**GOAL, "max_steps": 8})  # 8 x 0.25 m = 2 m
    assert result.reason == "steps_exhausted" and "of the 2.00 m budget" in result.detail
    assert result.steps > 8 and 2.0 <= result.path_length <= 2.0 + 0.4 ** 2 / (2 * s.max_accel) + 0.05
    _within_limits(state.drives, s)
    longer = FakePlanner(_velocity(max_distance=1.0), room(), lambda _: room(), clock=Clock())
    assert (await _navigate(longer, GOAL))[0].detail.startswith("travelled 1.0")  # max_distance wins


async def test_velocity_timeout_ramps_down(virtual_clock: Clock) -> None:
    s = _velocity(max_seconds=4.0)
    state = FakePlanner(s, room(), lambda _: room(), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "timeout"
    assert max(v for v, _ in state.drives) > 0.35  # it was at speed ...
    _within_limits(state.drives, s)  # ... and slowed within max_accel, not at once


async def test_velocity_estop_halts_at_once(virtual_clock: Clock) -> None:
    s = _velocity()
    state = FakePlanner(s, room(), lambda _: room(), clock=virtual_clock)

    def engage(fake: FakePlanner) -> None:
        if len(fake.drives) == 40:
            fake.estop = True  # the planner's e-stop subscriber fired between two ticks
    state.on_drive = engage
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "estop" and result.steps == 41  # the tick in flight, no more
    assert state.drives[-2][0] > 0.3 and state.drives[-1] == (0.0, 0.0)  # zero at once, not ramped
    assert len(state.drives) == 42


@pytest.mark.parametrize("transport", ["stream", "query"])
async def test_velocity_estop_latched_by_the_body(virtual_clock: Clock, transport: str) -> None:
    """Through a drive query the body refuses; on the stream it drops the command and says so in its state."""
    state = FakePlanner(_velocity(velocity_transport=transport), room(), lambda _: room(), clock=virtual_clock)

    def engage(fake: FakePlanner) -> None:
        if len(fake.drives) == 30:
            fake.body_estop = True
            fake.v = fake.omega = 0.0  # the body stopped itself
    state.on_drive = engage
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "estop" and len(state.drives) == 30 and "e-stop" in result.detail
    x = state.truth.x
    await state.pose()
    assert state.truth.x == x


async def test_velocity_cancel_stops_at_once(virtual_clock: Clock) -> None:
    state = FakePlanner(_velocity(), room(), lambda _: room(), clock=virtual_clock)
    contexts: list[SkillContext] = []

    def cancel(fake: FakePlanner) -> None:
        if len(fake.drives) == 40:
            contexts[0].cancel()
    state.on_drive = cancel
    ctx = SkillContext(planner.skills["navigate"], "call-2", state)
    contexts.append(ctx)
    result = await navigate(NavigateRequest(**GOAL), ctx)
    assert result.reason == "cancelled" and state.drives[-2][0] > 0.3 and state.drives[-1] == (0.0, 0.0)


async def test_velocity_replans_run_beside_the_control_loop(virtual_clock: Clock) -> None:
    """A velocity body keeps being commanded while a replan fetches the map."""
    s = _velocity(replan_every=5)
    state = FakePlanner(s, room(WALL_WITH_GAP), lambda n: room() if n == 0 else room(WALL_WITH_GAP),
                        start=(1.0, 1.0, 0.0), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "reached" and result.replans >= 3 and result.collisions == 0


# -- keep-out zones ----------------------------------------------------------------------------------------

ZONE = [(3.5, 2.0), (4.5, 2.0), (4.5, 4.2), (3.5, 4.2)]  # across the straight line from start to goal


def test_keepout_geometry_is_exact() -> None:
    zones = KeepOut([ZONE], radius=RADIUS, margin=MARGIN)
    assert zones.distance((4.0, 3.0)) == pytest.approx(-0.5)  # inside: negative, to the nearest edge
    assert zones.distance((3.0, 3.0)) == pytest.approx(0.5)
    assert zones.distance((5.0, 5.2)) == pytest.approx(math.hypot(0.5, 1.0))
    assert zones.segment_distance((3.0, 1.0), (5.0, 1.0)) == pytest.approx(1.0)
    assert zones.segment_distance((3.0, 3.0), (5.0, 3.0)) <= 0  # crosses it
    assert zones.segment_distance((3.0, 1.9), (5.0, 1.9)) == pytest.approx(0.1)
    assert zones.enters((3.0, 1.9), (5.0, 1.9))  # the disc would overlap (0.1 < radius)
    assert not zones.enters((3.0, 1.5), (5.0, 1.5))
    assert not zones.enters((4.0, 1.9), (4.0, 1.5))  # already overlapping, moving away: allowed
    assert not KeepOut([]).enters((0, 0), (9, 9)) and KeepOut([]).distance((0, 0)) == math.inf


@pytest.mark.parametrize("origin", [(0.0, 0.0), (-1.013, 0.377)])
def test_the_grown_mask_keeps_every_free_cell_centre_clear(origin: tuple[float, float]) -> None:
    grid = Grid(np.zeros((120, 160), np.uint8), RES, origin)
    rng = np.random.default_rng(0)
    polygons = [ZONE, [(7.5, 5.5), (9.5, 5.6), (8.0, 7.0)], [(1.0, 1.0), (1.02, 4.0), (1.04, 1.0)]]  # off-grid, thin
    zones = KeepOut(polygons, radius=RADIUS, margin=MARGIN)
    assert zones.field(grid) is zones.field(grid)  # cached: the zones are static
    for mask, grow in ((zones.mask(grid), RADIUS), (keepout_mask(grid, polygons, RADIUS + MARGIN), RADIUS + MARGIN)):
        rows, cols = np.nonzero(~mask)
        for k in rng.choice(len(rows), 2000, replace=False):
            assert zones.distance(grid.center(int(rows[k]), int(cols[k]))) >= grow - 1e-9
        inside = np.argwhere(mask)  # and it is not grossly larger than the grown zone
        far = [zones.distance(grid.center(int(r), int(c))) for r, c in inside[rng.choice(len(inside), 500)]]
        assert max(far) <= grow + 1.5 * RES
    assert keepout_mask(grid, [ZONE]).sum() < zones.mask(grid).sum()  # ungrown: the polygon alone
    w = zones.weights(grid)
    field = np.array([[zones.distance(grid.center(r, c)) for c in range(0, 160, 2)] for r in range(0, 120, 2)])
    sub = w[::2, ::2]
    assert np.isinf(sub[field < RADIUS]).all() and (sub[field > RADIUS + MARGIN + RES] == 1.0).all()
    band = (field > RADIUS + RES) & (field < RADIUS + MARGIN - RES / 2)
    assert band.any() and (np.isfinite(sub[band]) & (sub[band] > 1.0)).all()  # a premium, not a wall


async def test_navigate_goes_around_a_keepout_zone(virtual_clock: Clock) -> None:
    s = _settings(keepout=[ZONE])
    state = FakePlanner(s, room(), lambda _: room(), clock=virtual_clock)
    events: list = []
    result, _ = await _navigate(state, GOAL, events)
    assert result.reason == "reached" and result.replans >= 1
    zones = state.keepout
    plans = _plans(events)
    assert len(plans) >= 2
    for plan in plans:  # every plan, replans included, keeps the disc clear, and the margin where there is room
        for a, b in zip(plan, plan[1:], strict=False):
            assert zones.segment_distance(a, b) >= RADIUS + MARGIN / 2, (a, b)
    walked = state.truth.trajectory
    assert min(zones.segment_distance(a, b) for a, b in zip(walked, walked[1:], strict=False)) >= RADIUS


async def test_velocity_navigation_goes_around_a_keepout_zone(virtual_clock: Clock) -> None:
    s = _velocity(keepout=[ZONE])
    state = FakePlanner(s, room(), lambda _: room(), clock=virtual_clock)
    result, _ = await _navigate(state, GOAL)
    assert result.reason == "reached" and result.collisions == 0
    walked = state.truth.trajectory
    assert min(state.keepout.segment_distance(a, b) for a, b in zip(walked, walked[1:], strict=False)) >= RADIUS
    _within_limits(state.drives, s)


@pytest.mark.parametrize(("goal", "words"), [((4.0, 3.0), "inside a keep-out zone"),
                                             ((3.4, 3.0), "would overlap it")])
async def test_a_goal_in_a_keepout_zone_is_refused(virtual_clock: Clock, goal: tuple[float, float],
                                                   words: str) -> None:
    state = FakePlanner(_settings(keepout=[ZONE]), room(), lambda _: room(), clock=virtual_clock)
    with pytest.raises(SkillError) as exc:
        await _navigate(state, {"point": goal})
    assert exc.value.code == "goal_in_keepout" and words in exc.value.detail
    assert state.truth.trajectory == [(1.0, 3.0)]


def test_the_last_segment_to_the_raw_goal_is_checked_against_zones() -> None:
    """A goal in an obstacle's inscribed pocket snaps to the nearest free cell, here across a thin zone:
    the plan must not run on from that cell through the zone to the raw goal."""
    pocket = room((5.0, 1.6, 6.0, 4.4), (4.52, 3.1, 5.2, 3.8), (4.52, 2.2, 5.2, 2.9))  # open only to the west
    zone = [(4.5, 2.0), (4.52, 2.0), (4.52, 4.0), (4.5, 4.0)]  # a thin zone across the opening
    state = FakePlanner(_settings(keepout=[zone], goal_snap=0.8), pocket, lambda _: pocket)
    grid = Grid(costmap(pocket), RES, (0.0, 0.0))
    goal = (4.9, 3.0)
    assert state.keepout.distance(goal) > RADIUS  # not refused as goal_in_keepout ...
    path = planner._plan(state, grid, (1.0, 3.0), goal, False)
    assert isinstance(path, list) and path[-1] != goal  # ... but the plan ends short of it
    pts = [(1.0, 3.0), *path]
    assert min(state.keepout.segment_distance(a, b) for a, b in zip(pts, pts[1:], strict=False)) >= RADIUS
    without = FakePlanner(_settings(goal_snap=0.8), pocket, lambda _: pocket)
    assert planner._plan(without, grid, (1.0, 3.0), goal, False)[-1] == goal  # no zone: on to the goal


async def test_move_stops_before_a_keepout_zone(virtual_clock: Clock) -> None:
    state = FakePlanner(_settings(keepout=[ZONE]), room(), lambda _: room(), start=(2.5, 3.0, 0.0),
                        clock=virtual_clock)
    ctx = SkillContext(planner.skills["move"], "call-3", state)
    result = await move(MoveRequest(action="forward", count=10), ctx)
    # the zone's edge is at x = 3.5: 2.5 -> 3.25 leaves the disc 0.25 m from it; the next step would reach it
    assert result.reason == "keepout" and result.executed == 3 and "keep-out" in result.detail
    assert state.truth.x == pytest.approx(3.25) and state.keepout.distance((state.truth.x, 3.0)) >= RADIUS
    again = await move(MoveRequest(action="forward"), ctx)
    assert again.reason == "keepout" and again.executed == 0
    turned = await move(MoveRequest(action="left", count=12), ctx)  # turning in place is always allowed
    assert turned.reason == "done" and turned.executed == 12
    away = await move(MoveRequest(action="forward", count=2), ctx)  # now facing away from it
    assert away.reason == "done" and state.truth.x == pytest.approx(2.75)


async def test_a_body_error_zeroes_a_velocity_body_at_once(virtual_clock: Clock) -> None:
    state = FakePlanner(_velocity(), room(), lambda _: room(), clock=virtual_clock)
    failed: list[int] = []

    def fail_once(fake: FakePlanner) -> None:
        if len(fake.drives) == 30 and not failed:
            failed.append(1)
            raise SkillError("body_error", "the robot's driver went away")
    state.on_drive = fail_once
    with pytest.raises(SkillError) as exc:
        await _navigate(state, GOAL)
    assert exc.value.code == "body_error"
    assert state.drives[-2][0] > 0.3 and state.drives[-1] == (0.0, 0.0)  # not left running until the deadman

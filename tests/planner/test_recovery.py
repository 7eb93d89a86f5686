"""Recovery behaviours (services/planner/recovery.py) in-process, on the navigate loop's simulated disc body
and scripted map: each behaviour, the rounds a blocked navigate runs, and the safety properties (never
under an e-stop, never into a keep-out zone, bounded in steps and time, cancelled with its skill)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from agentvln.services.planner import skills as planner
from agentvln.services.planner.recovery import BumperMarks, blocked_by_marks, free_run
from agentvln.services.planner.search import Grid
from agentvln.services.planner.settings import PlannerSettings
from agentvln.services.planner.skills import MoveRequest, NavigateRequest, move, navigate
from agentvln.shared.contracts.brain import DecisionRecord
from agentvln.shared.contracts.planner import MoveResult, NavigateResult
from agentvln.shared.messages import BodyState
from agentvln.shared.skills import SkillContext
from tests.planner.test_navigate_loop import RADIUS, RES, Clock, FakePlanner, costmap, room

GOAL = {"point": (7.0, 3.0)}
POST = (3.95, 2.9, 4.05, 3.1)  # a leg on the straight line from (1, 3) to the goal, missing from the map
WALL = (3.9, 0.0, 4.1, 6.0)  # the room cut in two: the goal cannot be reached


class Hooked(FakePlanner):
    """The fake planner with every act call recorded (request, pose after) and a hook before each."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.acts: list[tuple[dict[str, Any], tuple[float, float]]] = []
        self.before_act: Callable[[Hooked, dict[str, Any]], None] | None = None

    def _body(self, skill: str, request: dict[str, Any]) -> dict[str, Any]:
        if skill == "act" and self.before_act is not None:
            self.before_act(self, request)
        reply = super()._body(skill, request)
        if skill == "act":
            self.acts.append((request, (self.truth.x, self.truth.y)))
        return reply


def _settings(**values: Any) -> PlannerSettings:
    return PlannerSettings(_env_file=None, **values)  # type: ignore[call-arg]


async def _navigate(state: FakePlanner, request: dict[str, Any] | None = None,
                    ctx: SkillContext | None = None) -> NavigateResult:
    ctx = ctx or SkillContext(planner.skills["navigate"], "call-r", state)
    return await navigate(NavigateRequest(**(request or GOAL)), ctx)


def backed(state: Hooked) -> bool:
    """Whether the body has backed up yet (a recovery began)."""
    return any(r.get("forward", 0.0) < 0 for r, _ in state.acts)


def _behaviours(result: NavigateResult | MoveResult) -> list[str]:
    return [r.behaviour for r in result.recoveries or []]


# -- a blocked navigate recovers -----------------------------------------------------------------------------

async def test_an_obstacle_the_map_misses_is_gone_around_after_a_recovery() -> None:
    """The map shows an open room; a pillar on the straight line stops the body. Without recovery the
    navigate ends blocked against it; with it, the body backs off, turns, replans around the bumper marks
    and reaches the goal."""
    off = Hooked(_settings(recovery_enabled=False), room(POST), lambda _: room(), clock=Clock())
    before = await _navigate(off)
    assert before.reason == "blocked" and before.recoveries is None

    on = Hooked(_settings(), room(POST), lambda _: room(), clock=Clock())
    result = await _navigate(on)
    assert result.reason == "reached" and result.final_distance <= 0.3
    assert result.recoveries and result.recoveries[0].round == 1
    assert _behaviours(result)[:3] == ["back_up", "rotate", "replan"]
    assert result.recoveries[0].moved == pytest.approx(0.25) and result.recoveries[2].outcome == "done"
    assert result.steps == len(on.acts)  # recovery primitives are counted in steps
    assert before.final_distance > 2.5 and before.collisions >= 3


async def test_rounds_are_bounded_and_the_navigate_ends_blocked() -> None:
    state = Hooked(_settings(recovery_rounds=2), room(WALL), lambda _: room(), clock=Clock())
    result = await _navigate(state)
    assert result.reason == "blocked"
    assert {r.round for r in result.recoveries or []} == {1, 2}
    assert result.steps == len(state.acts) < 100


async def test_recovery_off_is_the_old_loop() -> None:
    """recovery_enabled = false: the blocked test is the no-progress window alone, nothing is recorded."""
    state = Hooked(_settings(recovery_enabled=False), room(WALL), lambda _: room(), clock=Clock())
    result = await _navigate(state)
    assert result.reason == "blocked" and "12 primitives" in (result.detail or "") and result.recoveries is None
    assert all("turn" in r or r.get("forward", 1.0) > 0 for r, _ in state.acts)  # never backed up


# -- each behaviour -------------------------------------------------------------------------------------------

async def test_back_up_stops_at_a_contact_behind() -> None:
    """Facing a wall with another 0.1 m behind the disc: back_up reports partial, the disc keeps out of it."""
    walls = room((2.2, 0.0, 2.4, 6.0), (1.3, 0.0, 1.5, 6.0))  # x = 2.2 ahead, x = 1.5 behind
    state = Hooked(_settings(recovery=["back_up"], recovery_back_up=0.5, recovery_rounds=1), walls, lambda _: room(),
                   start=(1.85, 3.0, 0.0), clock=Clock())
    result = await _navigate(state)
    backing = [r for r in result.recoveries or [] if r.behaviour == "back_up"]
    assert backing and backing[0].outcome == "partial" and backing[0].collisions == 1
    assert 0.0 < backing[0].moved < 0.5 and state.truth.x > 1.5 + RADIUS


async def test_back_up_never_enters_a_keepout_zone() -> None:
    zone = [(0.3, 2.0), (1.2, 2.0), (1.2, 4.0), (0.3, 4.0)]  # right behind the start
    occupied = room((1.75, 2.0, 1.95, 4.0))  # 0.07 m ahead of the disc
    state = Hooked(_settings(keepout=[zone]), occupied, lambda _: occupied, start=(1.45, 3.0, 0.0), clock=Clock())
    result = await move(MoveRequest(action="forward", count=2), SkillContext(planner.skills["move"], "m", state))
    backing = [r for r in result.recoveries or [] if r.behaviour == "back_up"]
    assert backing and backing[0].outcome == "keepout" and backing[0].steps == 0 and "keep-out" in backing[0].detail
    assert all(state.keepout.distance(p) >= RADIUS for _, p in state.acts)
    assert not any(r.get("forward", 0.0) < 0 for r, _ in state.acts)


async def test_rotate_turns_toward_free_space_by_the_smallest_turn() -> None:
    occupied = room((2.0, 0.0, 2.2, 3.6))  # a wall ahead, open above y = 3.6 (to the left)
    grid = Grid(cost=costmap(occupied), resolution=RES, origin=(0.0, 0.0))
    none = np.zeros(grid.cost.shape, bool)
    assert free_run(grid, none, 1.5, 3.0, 0.0, 1.0) < 0.5  # straight ahead: the wall
    assert free_run(grid, none, 1.5, 3.0, math.pi / 2, 1.0) == 1.0
    state = Hooked(_settings(recovery=["rotate"], recovery_rounds=1), occupied, lambda _: occupied,
                   start=(1.5, 3.0, 0.0), clock=Clock())
    result = await move(MoveRequest(action="forward", count=1), SkillContext(planner.skills["move"], "m", state))
    del result  # the forward was not blocked (0.25 m are free): no recovery
    state.settings = _settings(recovery_move=["rotate"])
    blocked = await move(MoveRequest(action="forward", count=2), SkillContext(planner.skills["move"], "m2", state))
    turn = [r for r in blocked.recoveries or [] if r.behaviour == "rotate"]
    assert turn and turn[0].outcome == "done" and turn[0].turned > 0  # left: toward the opening
    assert turn[0].turned <= 90.0 and "free costmap" in (turn[0].detail or "")


async def test_wait_takes_its_time_on_the_clock_and_clear_drops_the_marks() -> None:
    state = Hooked(_settings(recovery=["back_up", "replan", "clear", "wait"], recovery_wait_s=2.5, recovery_rounds=1),
                   room(WALL), lambda _: room(WALL) if backed(state) else room(), clock=Clock())
    result = await _navigate(state)
    by = {r.behaviour: r for r in result.recoveries or []}
    assert by["replan"].outcome == "failed"  # the updated map shows the wall: no way through
    assert by["clear"].outcome == "done" and "bumper marks cleared" in (by["clear"].detail or "")
    assert by["wait"].outcome == "done" and by["wait"].seconds == pytest.approx(2.5)


def test_bumper_marks_block_the_disc_around_each_contact() -> None:
    grid = Grid(cost=np.zeros((60, 80), np.uint8), resolution=RES, origin=(0.0, 0.0))
    marks = BumperMarks()
    marks.add(BodyState(seq=0, x=2.0, y=1.5, yaw=0.0), RADIUS, 1)
    (x, y), = marks.points()
    assert x == pytest.approx(2.0 + RADIUS + 0.03) and y == pytest.approx(1.5)
    blocked = blocked_by_marks(grid, marks.points(), RADIUS + 0.05)
    assert blocked[grid.cell(x, y)] and not blocked[grid.cell(2.0 - 0.05, 1.5)]  # a step back is open again
    assert blocked.sum() * RES * RES == pytest.approx(math.pi * (RADIUS + 0.05) ** 2, rel=0.25)
    assert marks.clear() == 1 and not marks.points()


# -- safety ------------------------------------------------------------------------------------------------------

async def test_an_estop_during_a_recovery_ends_it_before_the_next_primitive() -> None:
    state = Hooked(_settings(recovery_back_up=1.0), room(WALL), lambda _: room(), clock=Clock())

    def engage(fake: Hooked, request: dict[str, Any]) -> None:
        if request.get("forward", 0.0) < 0:  # the first back-up primitive is under way
            fake.estop = True
    state.before_act = engage
    result = await _navigate(state)
    assert result.reason == "estop"
    backing = result.recoveries[-1] if result.recoveries else None
    assert backing is not None and backing.behaviour == "back_up" and backing.outcome == "estop"
    assert backing.steps == 1 and sum(1 for r, _ in state.acts if r.get("forward", 0.0) < 0) == 1


async def test_the_bodys_estop_refusal_ends_a_recovery() -> None:
    state = Hooked(_settings(), room(WALL), lambda _: room(), clock=Clock())

    def latch(fake: Hooked, request: dict[str, Any]) -> None:
        if "turn" in request and any(r.get("forward", 0.0) < 0 for r, _ in fake.acts):
            fake.body_estop = True  # the body latched its own e-stop: it refuses the rotate's turn
    state.before_act = latch
    result = await _navigate(state)
    assert result.reason == "estop" and (result.recoveries or [])[-1].outcome == "estop"


async def test_a_cancel_during_a_recovery_ends_the_navigate() -> None:
    state = Hooked(_settings(recovery=["wait"], recovery_wait_s=5.0), room(WALL), lambda _: room(), clock=Clock())
    ctx = SkillContext(planner.skills["navigate"], "call-c", state)
    sleep = state.sleep

    async def cancelling(dt: float) -> None:
        if state.virtual.t > 1.0 and any(True for _ in state.acts):
            ctx.cancel()
        await sleep(dt)
    state.sleep = cancelling
    result = await _navigate(state, ctx=ctx)
    assert result.reason == "cancelled"
    waited = (result.recoveries or [])[-1]
    assert waited.behaviour == "wait" and waited.outcome == "cancelled" and waited.seconds < 5.0


async def test_recovery_primitives_count_against_the_step_budget() -> None:
    state = Hooked(_settings(recovery_back_up=1.0), room(WALL), lambda _: room(), clock=Clock())
    result = await _navigate(state, {**GOAL, "max_steps": 14})  # 10 steps to the wall, 3 blocked, one back
    assert result.reason == "steps_exhausted" and result.steps == 14 == len(state.acts)
    assert (result.recoveries or [])[-1].outcome == "budget"


async def test_a_behaviour_is_bounded_in_time() -> None:
    clock = Clock()
    state = Hooked(_settings(recovery=["wait"], recovery_wait_s=30.0, recovery_max_seconds=2.0, recovery_rounds=1),
                   room(WALL), lambda _: room(), clock=clock)
    result = await _navigate(state)
    waited = (result.recoveries or [])[0]
    assert waited.seconds == pytest.approx(2.0)


async def test_velocity_bodies_halt_then_recover_with_primitives() -> None:
    s = _settings(body_mode="velocity", recovery_rounds=1)
    state = Hooked(s, room(WALL), lambda _: room(), clock=Clock())
    result = await _navigate(state)
    assert result.recoveries and _behaviours(result)[0] == "back_up"
    assert state.acts and state.acts[0][0].get("forward", 0.0) < 0
    assert state.drives[-1] == (0.0, 0.0)  # at rest at the end


# -- move ---------------------------------------------------------------------------------------------------------

async def test_a_blocked_forward_move_backs_off_turns_and_goes_on() -> None:
    occupied = room((2.0, 0.0, 2.2, 3.6))
    state = Hooked(_settings(), occupied, lambda _: occupied, start=(1.6, 3.0, 0.0), clock=Clock())
    result = await move(MoveRequest(action="forward", count=4), SkillContext(planner.skills["move"], "m", state))
    assert _behaviours(result) == ["back_up", "rotate"]
    assert result.executed == 4 and len(state.acts) == 4 + sum(r.steps for r in result.recoveries or [])
    assert state.truth.y > 3.2  # the forwards after the recovery went on toward the opening
    off = Hooked(_settings(recovery_enabled=False), occupied, lambda _: occupied, start=(1.6, 3.0, 0.0),
                 clock=Clock())
    pushed = await move(MoveRequest(action="forward", count=4), SkillContext(planner.skills["move"], "m", off))
    assert pushed.recoveries is None and pushed.collisions >= 3 and off.truth.y == pytest.approx(3.0)


# -- settings and records ---------------------------------------------------------------------------------------

def test_settings_read_behaviour_lists(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AGENTVLN_PLANNER_RECOVERY", "back_up, wait")
    monkeypatch.setenv("AGENTVLN_PLANNER_RECOVERY_MOVE", '["rotate"]')
    s = PlannerSettings(_env_file=None)  # type: ignore[call-arg]
    assert s.recovery == ["back_up", "wait"] and s.recovery_move == ["rotate"]
    monkeypatch.setenv("AGENTVLN_PLANNER_RECOVERY", "back_up,spin")
    with pytest.raises(ValueError):
        PlannerSettings(_env_file=None)  # type: ignore[call-arg]


def test_old_records_still_read_and_recoveries_travel_in_decision_events() -> None:
    old = {"reason": "blocked", "steps": 12, "path_length": 0.0, "final_distance": 2.0, "collisions": 12,
           "replans": 1, "goal": [1.0, 2.0]}
    assert NavigateResult.model_validate(old).recoveries is None
    assert MoveResult.model_validate({"executed": 1, "collisions": 0, "moved": 0.25, "turned": 0.0,
                                      "reason": "done"}).recoveries is None
    record = {"behaviour": "back_up", "round": 1, "outcome": "done", "steps": 1, "moved": 0.25}
    event = DecisionRecord.model_validate({"decision": 1, "stage": "global",
                                           "result": {**old, "recoveries": [record]}})
    again = DecisionRecord.model_validate_json(event.model_dump_json())
    assert isinstance(again.result, NavigateResult) and again.result.recoveries
    assert again.result.recoveries[0].behaviour == "back_up"

"""The two execution modes of the official grammar, rule by rule (services/brain/README.md, "Execution modes").

In-process against a fake planner that answers ``navigate`` with the goal it was given, refuses a pixel
outside the image as the real planner does, and takes the steps a test scripts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel

from agentvln.services.brain.execution import StopRule, floor_ray, runs
from agentvln.services.perception.pixel import pixel_to_world
from agentvln.shared.contracts.brain import DecisionRecord
from agentvln.shared.contracts.planner import MoveRequest, NavigateRequest, NavigateResult
from agentvln.shared.geometry import camera_pose
from agentvln.shared.messages import Pose, RGBDFrame, TaskState
from agentvln.shared.skills import SkillReplyError
from tests.brain.test_runner import CANDIDATES, K, FakeServices, run


class Planner(FakeServices):
    """``navigate`` reaches the goal it names: a candidate's or point's world, a pixel's at (u / 10, v / 10)."""

    def __init__(self, candidates: bool = True) -> None:
        super().__init__()
        self.nav: list[tuple[str, int]] = []  # scripted (reason, steps) per navigate; default reached in 4 or fewer
        self.candidates = candidates

    async def call(self, skill: str, request: BaseModel, *, output: type[BaseModel] | None = None,
                   timeout: float = 0) -> Any:
        if skill == "perception/perceive" and not self.candidates:
            result = await super().call(skill, request, output=output, timeout=timeout)
            return result.model_copy(update={"candidates": []})
        if skill != "planner/navigate" or self.refusals:
            return await super().call(skill, request, output=output, timeout=timeout)
        assert isinstance(request, NavigateRequest)
        self.calls.append((skill, request))
        if request.pixel is not None:
            u, v = request.pixel
            if not (0 <= u < K.width and 0 <= v < K.height):
                raise SkillReplyError(skill, "perception_error", f"pixel ({u}, {v}) is outside the image")
            goal = (u / 10, v / 10)
        elif request.point is not None:
            goal = request.point
        else:
            assert request.waypoint is not None
            goal = request.waypoint.world[:2]
        reason, steps = self.nav.pop(0) if self.nav else ("reached", min(4, request.max_steps or 4))
        return NavigateResult(reason=reason, steps=steps, path_length=0.25 * steps, final_distance=0.1, collisions=0,
                              replans=0, goal=goal)


def decisions(events: list) -> list[DecisionRecord]:
    return [e.data for e in events if e.kind == "decision"]


def navigates(services: FakeServices) -> list[NavigateRequest]:
    return [r for r in services.motions() if isinstance(r, NavigateRequest)]


# -- action sequences -----------------------------------------------------------------------------

@pytest.mark.parametrize("execution", ["paper", "official"])
async def test_a_mixed_action_sequence_is_executed_whole_one_move_per_run(execution: str) -> None:
    services = Planner()
    task, events = await run(["<action> TURN_LEFT FORWARD FORWARD", "STOP"], services, execution=execution)
    assert services.motions() == [MoveRequest(action="left", count=1), MoveRequest(action="forward", count=2)]
    assert task.steps == 3 and task.decisions == 2
    first = decisions(events)[0]
    assert first.execution.actions == ["left", "forward", "forward"]
    assert [c.why for c in first.execution.calls] == ["output", "sequence"]
    assert first.call == first.execution.calls[0].call  # the event's call is the first of them


async def test_official_executes_plan_interval_primitives_then_asks_again() -> None:
    services = Planner()
    task, events = await run(["<action> FORWARD FORWARD FORWARD FORWARD FORWARD FORWARD", "STOP"], services,
                             execution="official", plan_interval=4)
    assert services.motions() == [MoveRequest(action="forward", count=4)]
    first = decisions(events)[0]
    assert first.execution.step_limit == 4 and first.execution.actions == ["forward"] * 4
    paper = Planner()  # the paper's execution runs the whole chunk
    await run(["<action> FORWARD FORWARD FORWARD FORWARD FORWARD FORWARD", "STOP"], paper)
    assert paper.motions() == [MoveRequest(action="forward", count=6)]


def test_runs_split_at_the_move_limit() -> None:
    assert runs(["left", "left", "forward"]) == [("left", 2), ("forward", 1)]
    assert runs(["forward"] * 25) == [("forward", 20), ("forward", 5)]


async def test_a_sequence_stops_at_a_run_that_does_not_finish() -> None:
    services = Planner()
    services.refusals = ["busy"]  # the first move is refused: the rest of the sequence is not sent
    _, events = await run(["<action> TURN_LEFT FORWARD", "STOP"], services)
    assert services.motions() == [MoveRequest(action="left", count=1)]
    assert len(decisions(events)[0].execution.calls) == 1


# -- coordinates: bounds, snapping ---------------------------------------------------------------

async def test_official_navigates_are_bounded_by_plan_interval_and_the_follower_radius() -> None:
    services = Planner()
    await run(["<frontiers_coord> (30, 40)", "<target> (30, 20)", "STOP"], services, execution="official")
    waypoint, target = navigates(services)
    assert waypoint == NavigateRequest(waypoint=CANDIDATES[1], max_steps=4, goal_radius=0.5)
    assert target == NavigateRequest(pixel=(30, 20), frame_seq=101, max_steps=4, goal_radius=0.5)
    paper = Planner()
    await run(["<frontiers_coord> (30, 40)", "STOP"], paper)
    assert navigates(paper) == [NavigateRequest(waypoint=CANDIDATES[1], max_steps=500)]  # to its own termination


@pytest.mark.parametrize("execution", ["paper", "official"])
async def test_the_snap_takes_any_coordinate_in_official_and_only_waypoints_in_paper(execution: str) -> None:
    services = Planner()
    _, events = await run(["<target> (36, 32)", "(53, 32)", "<frontiers_coord> (40, 40)", "STOP"], services,
                          execution=execution)
    target, bare, exact = navigates(services)
    # (36, 32) is 10 px from candidate 1 at (30, 40): 10 is not nearer than 10 (the official test is strict)
    assert target.pixel == (36, 32)
    assert bare.waypoint == CANDIDATES[2]  # a bare coordinate 8.5 px from (50, 40) is that candidate, in both modes
    assert exact.pixel == (40, 40)  # halfway between two candidates, 10 px from each: no snap
    services = Planner()
    _, events = await run(["<target> (33, 44)", "STOP"], services, execution=execution)
    (target,) = navigates(services)
    record = decisions(events)[0].execution
    if execution == "official":  # the target pixel is the candidate 5 px away
        assert target.waypoint == CANDIDATES[1] and record.snapped == 1 and record.snap_px == pytest.approx(5.0)
        assert record.goal_source == "candidate"
    else:  # the paper's target is the pixel itself (local target localization)
        assert target.pixel == (33, 44) and record.snapped is None and record.goal_source == "pixel"


# -- fallbacks ------------------------------------------------------------------------------------

async def test_paper_an_out_of_image_pixel_goes_to_the_nearest_candidate_instead_of_standing_still() -> None:
    services = Planner()
    task, events = await run(["<target> (80, 46)"] * 3, services, max_decisions=3)
    assert task.reason == "budget: decisions"
    assert navigates(services) == [NavigateRequest(waypoint=CANDIDATES[2], max_steps=m) for m in (500, 496, 492)]
    assert task.steps == 12  # it moved on every decision
    record = decisions(events)[0].execution
    assert record.fallback == "out_of_image" and "outside the 64x48 image" in record.fallback_detail
    assert [c.why for c in record.calls] == ["fallback"] and record.goal_source == "candidate"
    none = Planner(candidates=False)  # no candidate at all: one FORWARD, the unparseable output's fallback
    task, events = await run(["<target> (80, 46)", "STOP"], none)
    assert none.motions() == [MoveRequest(action="forward", count=1)] and task.steps == 1
    assert decisions(events)[0].stage == "correction"


def test_the_floor_ray_is_perceptions_floor_ray_and_goes_on_past_the_image() -> None:
    pose = camera_pose(Pose.from_planar(1.0, 2.0, 0.3), 1.25)
    frame = RGBDFrame(seq=1, stamp=0.0, intrinsics=K, pose=pose, rgb=np.zeros((48, 64, 3), np.uint8),
                      depth=np.zeros((48, 64), np.float32))  # no depth: perception intersects the floor too
    for pixel in [(32.0, 40.0), (5.0, 47.0), (60.0, 30.0)]:
        seen = pixel_to_world(frame, *pixel)
        assert seen.method == "floor_ray"
        assert floor_ray(frame, pixel, 1.25) == pytest.approx(seen.world[:2], abs=1e-6)
    below = floor_ray(frame, (32.0, 80.0), 1.25)  # below the image: nearer than the bottom row, still ahead
    bottom = floor_ray(frame, (32.0, 47.0), 1.25)
    ahead = (math.cos(0.3), math.sin(0.3))
    along = [(p[0] - 1.0) * ahead[0] + (p[1] - 2.0) * ahead[1] for p in (below, bottom)]
    assert 0 < along[0] < along[1]
    sky = floor_ray(frame, (32.0, -100.0), 1.25)  # above the horizon: 5 m along the ray
    assert math.dist(sky, (1.0, 2.0)) < 5.0 and (sky[0] - 1.0) * ahead[0] + (sky[1] - 2.0) * ahead[1] > 0


async def test_official_an_out_of_image_pixel_is_back_projected_on_the_floor() -> None:
    services = Planner()
    _, events = await run(["<target> (32, 70)", "STOP"], services, execution="official")
    (nav,) = navigates(services)
    assert nav.point is not None and nav.pixel is None and nav.max_steps == 4
    record = decisions(events)[0].execution
    assert record.goal_source == "floor_ray" and record.fallback is None and record.goal == pytest.approx(nav.point)


async def test_paper_a_refused_goal_is_the_policys_to_answer() -> None:
    services = Planner()
    services.refusals = ["goal_in_obstacle"]
    _, events = await run(["<target> (28, 20)", "STOP"], services)
    assert len(navigates(services)) == 1 and services.motions() == navigates(services)  # nothing else was sent
    record = decisions(events)[0].execution
    assert record.fallback is None and len(record.calls) == 1 and record.goal is None


async def test_official_a_refused_goal_falls_back_to_the_nearest_other_candidate_then_forward() -> None:
    execution = "official"
    services = Planner()
    services.refusals = ["goal_in_obstacle"]
    _, events = await run(["<target> (28, 20)", "STOP"], services, execution=execution)
    refused, fallback = navigates(services)
    assert refused.pixel == (28, 20) and fallback.waypoint == CANDIDATES[1]
    record = decisions(events)[0].execution
    assert record.fallback == "refused" and record.fallback_detail.startswith("goal_in_obstacle")
    assert [c.why for c in record.calls] == ["output", "fallback"] and record.goal == (2.0, 0.5)
    services = Planner()
    services.refusals = ["goal_in_obstacle", "goal_in_keepout"]  # the candidate too: one FORWARD
    task, events = await run(["<frontiers_coord> (30, 40)", "STOP"], services, execution=execution)
    assert services.motions()[-1] == MoveRequest(action="forward", count=1) and task.steps == 1
    assert [n.waypoint for n in navigates(services)] == [CANDIDATES[1], CANDIDATES[0]]  # never the refused one twice


@pytest.mark.parametrize("execution", ["paper", "official"])
async def test_an_unparseable_output_is_one_forward_recorded(execution: str) -> None:
    services = Planner()
    _, events = await run(["I would rather not", "STOP"], services, execution=execution)
    assert services.motions() == [MoveRequest(action="forward", count=1)]
    assert decisions(events)[0].execution.fallback == "unparseable"


async def test_official_a_navigate_that_takes_no_step_is_followed_by_one_forward() -> None:
    services = Planner()
    services.nav = [("reached", 0)]  # already within the follower's radius: the official plan is empty
    _, events = await run(["<frontiers_coord> (10, 40)", "STOP"], services, execution="official")
    assert services.motions()[-1] == MoveRequest(action="forward", count=1)
    assert decisions(events)[0].execution.fallback == "no_motion"
    paper = Planner()
    paper.nav = [("reached", 0)]
    await run(["<frontiers_coord> (10, 40)", "STOP"], paper)
    assert len(paper.motions()) == 1  # the paper's navigate was its decision's motion


# -- the consecutive-target stop rule ---------------------------------------------------------------

def test_the_stop_rule_window() -> None:
    rule = StopRule(3, 1.0)
    assert not rule.update("target", (0.0, 0.0)) and not rule.update("target", (0.9, 0.0))
    assert rule.update("target", (1.8, 0.0))  # each within 1 m of the previous one, not of the first
    rule = StopRule(3, 1.0)
    for p in [(0.0, 0.0), (5.0, 0.0), (5.5, 0.0)]:
        assert not rule.update("target", p)  # the first step is 5 m
    assert rule.update("target", (6.0, 0.0)) and rule.points == [(5.0, 0.0), (5.5, 0.0), (6.0, 0.0)]  # slides
    rule = StopRule(3, 1.0)
    rule.update("target", (0.0, 0.0)), rule.update("target", (0.1, 0.0))
    assert not rule.update("waypoint", (0.1, 0.0)) and rule.points == []  # any other output clears it
    assert not rule.update("target", (0.1, 0.0)) and not rule.update("target", None) and rule.points == []
    assert not StopRule(0, 1.0).update("target", (0.0, 0.0))  # count 0: no rule


async def test_official_three_close_targets_drive_to_the_last_and_stop_there() -> None:
    services = Planner()
    outputs = ["<target> (30, 20)", "<target> (31, 21)", "<target> (32, 20)", "<action> FORWARD", "STOP"]
    task, events = await run(outputs, services, execution="official")
    assert task.state is TaskState.SUCCEEDED and task.reason == "stop" and task.decisions == 3  # never asked again
    *bounded, pursuit = navigates(services)
    assert [n.pixel for n in bounded] == [(30, 20), (31, 21), (32, 20)]
    assert pursuit == NavigateRequest(point=(3.2, 2.0), goal_radius=0.5, max_steps=500 - 12)
    records = [d.execution for d in decisions(events)]
    assert [len(r.stop_rule.points) for r in records] == [1, 2, 3]
    assert [r.stop_rule.fired for r in records] == [False, False, True] and records[2].stop_rule.arrived
    assert [c.why for c in records[2].calls] == ["output", "stop_rule"]
    assert decisions(events)[-1].stage == "local"


async def test_official_the_pursuit_goes_on_until_the_planner_has_no_motion_left() -> None:
    services = Planner()
    services.nav = [("reached", 4)] * 3 + [("blocked", 6), ("steps_exhausted", 3), ("no_path", 0)]
    task, events = await run(["<target> (30, 20)"] * 3, services, execution="official")
    assert task.reason == "stop" and task.decisions == 3 and task.steps == 12 + 9
    assert [c.why for c in decisions(events)[-1].execution.calls] == ["output"] + ["stop_rule"] * 3


@pytest.mark.parametrize("outputs", [
    ["<target> (30, 20)", "<target> (31, 21)", "<frontiers_coord> (10, 40)", "<target> (32, 20)"],  # reset between
    ["<target> (10, 20)", "<target> (30, 20)", "<target> (50, 20)"],  # 2 m apart
])
async def test_official_targets_that_are_not_consecutive_or_not_close_do_not_stop(outputs: list[str]) -> None:
    services = Planner()
    task, events = await run([*outputs, "<action> TURN_LEFT"], services, execution="official")
    assert task.decisions == len(outputs) + 2  # all of them, the turn, then the replay's STOP
    assert not any(d.execution.stop_rule.fired for d in decisions(events))


async def test_paper_execution_has_no_stop_rule() -> None:
    services = Planner()
    task, events = await run(["<target> (30, 20)", "<target> (31, 21)", "<target> (32, 20)", "<action> TURN_LEFT"],
                             services)
    assert task.decisions == 5 and all(d.execution.stop_rule is None for d in decisions(events))
    assert all(d.execution.mode == "paper" for d in decisions(events))

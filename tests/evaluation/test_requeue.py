"""``run_all`` over robots that fail: a lost robot's episode runs again on another; a live one's error is kept.

Fake skill clients stand in for the services (the whole path over real hosts is
tests/integration/test_eval_hosts.py, which needs root): each answers the evaluator's calls with
valid contract models, and a "dying" one stops answering ``brain/get`` and leaves liveliness.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from agentvln.evaluation.runner import SERVICES, ResultLog, RunConfig, run_all
from agentvln.shared.contracts.brain import EventList
from agentvln.shared.contracts.episode import Episode
from agentvln.shared.contracts.sim import ResetRequest, ResetResult, Truth
from agentvln.shared.messages import BodyState, Task, TaskState
from agentvln.shared.skills import SkillTimeout, SkillUnavailable

GOAL = (3.0, 4.0)
WINDOW = 1.2  # s of liveliness watching after a failed call: looks 0.5 s apart, so three of them


def _episode(i: int) -> Episode:
    return Episode.model_validate({"episode_id": i, "scene_id": "apt1-000003", "start_position": [0.0, 0.0, 0.0],
                                   "start_rotation": [0.0, 0.0, 0.0, 1.0], "goals": [{"position": [3.0, 0.0, -4.0]}],
                                   "instruction": {"instruction_text": f"go to the sofa {i}"}})


class _Ref:
    def __init__(self, service: str) -> None:
        self.service = service


class FakeClient:
    """One robot: ``dies_on`` (an episode id) makes it vanish at that episode's first ``brain/get``;
    ``fails_on`` makes that call time out while the robot stays live. ``stale`` liveliness looks still show a
    dead robot (its tokens outlive it until a lease runs out); ``blinks`` looks miss a live one (slow replies)."""

    def __init__(self, dies_on: str | None = None, fails_on: str | None = None, stale: int = 0,
                 blinks: int = 0) -> None:
        self.dies_on, self.fails_on = dies_on, fails_on
        self.stale, self.blinks = stale, blinks
        self.looks = 0
        self.alive = True
        self.episode: str | None = None
        self.resets: list[ResetRequest] = []

    async def list_skills(self, timeout: float = 1.0) -> list[_Ref]:
        self.looks += 1
        if self.alive and self.blinks:
            self.blinks -= 1
            return []
        if not self.alive and self.stale:
            self.stale -= 1
            return [_Ref(s) for s in SERVICES]
        return [_Ref(s) for s in SERVICES] if self.alive else []

    async def call(self, skill: str, request: Any, output: Any = None, timeout: float = 0) -> Any:
        await asyncio.sleep(0)  # a call yields, as a real one does: the robots' workers interleave
        if not self.alive:
            raise SkillUnavailable(skill, "no reply: the skill is not served or its process died")
        if skill == "sim/reset":
            self.resets.append(request)
            self.episode = str(request.episode.episode_id)
            return ResetResult(scene_id="apt1-000003", episode_id=self.episode, instruction="x",
                               state=BodyState(seq=0, x=0.0, y=0.0, yaw=0.0))
        if skill == "sim/truth":
            return Truth(scene_id="apt1-000003", episode_id=self.episode, position=GOAL, yaw=0.0, goal=GOAL,
                         geodesic_to_goal=0.0, euclidean_to_goal=0.0, success_radius=3.0, within_success=True,
                         oracle_geodesic=0.0, path_length=5.0, steps=5, collisions=0, start=(0.0, 0.0, 0.0),
                         reference_path=[(0.0, 0.0), GOAL], trajectory=[(0.0, 0.0), GOAL],
                         point_geodesics=[5.0, 0.0] if request.points else None)
        task = Task(task_id="t", instruction="x", state=TaskState.SUCCEEDED, reason="stop", steps=5, decisions=1)
        if skill == "brain/get" and self.episode == self.dies_on:
            self.alive = False
            raise SkillUnavailable(skill, "no reply: the skill is not served or its process died")
        if skill == "brain/get" and self.episode == self.fails_on:
            raise SkillTimeout(skill, timeout)
        if skill == "brain/events":
            return EventList(task=task, events=[], more=False)
        return task


async def _run(tmp_path: Path, clients: dict[str, FakeClient], count: int) -> tuple[ResultLog, list[str]]:
    config = RunConfig(brain="oracle", episodes_file="unused")
    results = ResultLog(tmp_path, config)
    lost = await run_all(clients, [_episode(i) for i in range(count)], config, results, 0,  # type: ignore[arg-type]
                         lambda _: None, lost_window=WINDOW)
    return results, lost


async def test_a_lost_robot_s_episode_is_run_again_on_another(tmp_path: Path) -> None:
    a, b = FakeClient(), FakeClient(dies_on="1")
    results, lost = await _run(tmp_path, {"a": a, "b": b}, 4)
    assert lost == ["b"]
    assert sorted(results.records) == ["0", "1", "2", "3"]
    assert results.records["1"].robot == "a" and results.records["1"].reruns == ["b"]
    assert all(r.outcome == "stop" and not r.reruns for k, r in results.records.items() if k != "1")
    assert all(r.episode is not None and r.episodes_file is None for r in a.resets + b.resets)  # by content
    assert (tmp_path / "episodes.jsonl").read_text().count("\n") == 4  # the lost attempt is not recorded


async def test_a_dead_robot_whose_tokens_linger_is_still_found_lost(tmp_path: Path) -> None:
    """Its call failed before its router withdrew its tokens (or before a dead host's lease ran out): the first
    look still shows it; the episode must not be recorded as that robot's error."""
    a, b = FakeClient(), FakeClient(dies_on="1", stale=1)
    results, lost = await _run(tmp_path, {"a": a, "b": b}, 3)
    assert lost == ["b"] and b.stale == 0
    assert results.records["1"].robot == "a" and results.records["1"].reruns == ["b"]
    assert all(r.outcome == "stop" for r in results.records.values())


async def test_one_missed_liveliness_look_does_not_drop_a_live_robot(tmp_path: Path) -> None:
    client = FakeClient(fails_on="0", blinks=1)
    results, lost = await _run(tmp_path, {"a": client}, 2)
    assert lost == [] and client.blinks == 0 and client.looks >= 3  # watched to the window's end
    assert results.records["0"].outcome.startswith("error: brain/get: no reply within")
    assert results.records["1"].outcome == "stop"


async def test_a_live_robot_s_failed_call_is_that_episode_s_error(tmp_path: Path) -> None:
    results, lost = await _run(tmp_path, {"a": FakeClient(fails_on="0")}, 2)
    assert lost == []
    assert results.records["0"].outcome.startswith("error: brain/get: no reply within")
    assert results.records["1"].outcome == "stop" and not results.records["0"].reruns


async def test_when_every_robot_is_lost_the_rest_stays_unrecorded(tmp_path: Path) -> None:
    results, lost = await _run(tmp_path, {"a": FakeClient(dies_on="1")}, 3)
    assert lost == ["a"] and sorted(results.records) == ["0"]  # a rerun of the command runs 1 and 2

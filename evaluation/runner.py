"""Runs episodes through the real services and records what happened.

Per episode, on one robot: `sim/reset` to the episode, `sim/truth` for the shortest geodesic,
`brain/submit` the instruction, wait for the task to end (`brain/get`), `brain/events` for every
decision, `sim/truth` with the trajectory and the geodesic of each of its points, an optional
top-down picture. Whatever goes wrong ends that episode with a recorded reason; the run goes on.

The episode travels in ``sim/reset`` by content (the record itself, bounded by the contract), so a sim
on another host needs no copy of the evaluator's file. An episode whose robot is lost on the way (a
call fails for want of an answer and the robot's services have left liveliness: its host died, or
its link) is not recorded: it goes back to the queue for another robot, and its record says which
robots lost it (``reruns``); the lost robot takes no more episodes in this run.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
import zlib
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field

from agentvln.evaluation.metrics import EpisodeMetrics, episode_metrics
from agentvln.services.sim.episodes import Episode
from agentvln.shared.contracts.brain import (DecisionRecord, EventList, EventsRequest, OfficialOutput, PlannerOutcome,
                                             SubmitRequest, TaskRef)
from agentvln.shared.contracts.sim import ResetRequest, ResetResult, TopdownRequest, TopdownResult, Truth, TruthRequest
from agentvln.shared.messages import Task, TaskOptions
from agentvln.shared.skills import SkillCallError, SkillClient, SkillTimeout, SkillUnavailable

log = logging.getLogger(__name__)


class RunConfig(BaseModel):
    """What defines a run: two runs with the same config and episodes give the same records."""

    brain: str = Field(description="the brain backend: rules, oracle, random, openai, transformers, ...")
    episodes_file: str
    map_source: Literal["depth", "truth"] = "depth"
    ablations: list[Literal["self_correction", "queries"]] = Field(default_factory=list)
    max_steps: int = 500
    seed: int = 0
    episode_timeout_s: float = 900.0
    label: str = Field(default="", description="how tables name this run (default: brain + options)")
    environment: dict[str, str] = Field(default_factory=dict,
                                        description="the services' AGENTVLN_* settings in the environment it ran with")

    @property
    def name(self) -> str:
        if self.label:
            return self.label
        parts = [self.brain] + [f"no-{a.replace('_', '-')}" for a in self.ablations]
        if self.map_source == "truth":
            parts.append("privileged-map")
        return " ".join(parts)


class EpisodeRecord(BaseModel):
    episode_id: str
    scene_id: str
    instruction: str
    robot: str = Field(description="the robot that ran it to this record")
    reruns: list[str] = Field(default_factory=list, description="robots lost while running it, in order; it was "
                              "run again from its start on `robot` after each")
    outcome: str = Field(description="the task's reason (stop, budget: steps, ...) or what failed")
    task_state: str | None = None
    metrics: EpisodeMetrics | None = Field(default=None, description="None when the episode could not run")
    shortest: float | None = None
    steps: int = 0
    decisions: int = 0
    vlm_calls: int = 0
    parse_failures: int = 0
    collisions: int = 0
    wall_s: float = 0.0
    trajectory: list[tuple[float, float]] = Field(default_factory=list)
    reference: list[tuple[float, float]] = Field(default_factory=list)
    goal: tuple[float, float] | None = None
    decision_log: list[dict[str, Any]] = Field(default_factory=list)
    plot: str | None = None


TRANSPORT_ERRORS = (SkillUnavailable, SkillTimeout)
"""Calls that got no answer: the robot may be gone (its host or link), not just failing."""
SERVICES = frozenset({"sim", "perception", "planner", "brain"})


class TransportFailure(Exception):
    """An episode's call got no answer (``TRANSPORT_ERRORS``); ``record`` is what it had got so far."""

    def __init__(self, record: EpisodeRecord, cause: SkillCallError) -> None:
        super().__init__(str(cause))
        self.record = record


async def run_episode(client: SkillClient, robot: str, episode: Episode, config: RunConfig, plot_dir: Path | None,
                      *, raise_transport: bool = False) -> EpisodeRecord:
    """One episode's record; with ``raise_transport``, a call that got no answer raises ``TransportFailure``
    instead (the caller tells a lost robot from a failing one)."""
    started = time.monotonic()
    record = EpisodeRecord(episode_id=str(episode.episode_id), scene_id=episode.scene_id,
                           instruction=episode.instruction.instruction_text, robot=robot, outcome="")
    try:
        await _run(client, episode, config, plot_dir, record)
    except SkillCallError as exc:
        record.outcome = f"error: {exc}"
        if raise_transport and isinstance(exc, TRANSPORT_ERRORS):
            record.wall_s = time.monotonic() - started
            raise TransportFailure(record, exc) from exc
    except Exception as exc:  # a harness bug must cost one episode, not the run
        log.exception("episode %s", episode.episode_id)
        record.outcome = f"error: {type(exc).__name__}: {exc}"
    record.wall_s = time.monotonic() - started
    return record


async def _run(client: SkillClient, episode: Episode, config: RunConfig, plot_dir: Path | None,
               record: EpisodeRecord) -> None:
    try:  # by content: the sim may be on a host without episodes_file
        await client.call("sim/reset", ResetRequest(episode=episode), output=ResetResult, timeout=120)
    except TRANSPORT_ERRORS:
        raise
    except SkillCallError as exc:
        record.outcome = f"reset failed: {exc}"
        return
    before = await client.call("sim/truth", TruthRequest(), output=Truth, timeout=60)
    shortest = before.geodesic_to_goal
    record.shortest = shortest
    options = TaskOptions(backend=config.brain, max_steps=config.max_steps, max_seconds=config.episode_timeout_s)
    if config.map_source != "depth":
        options.map_source = config.map_source
    if config.ablations:
        options.ablations = config.ablations
    if config.brain == "random":
        options.seed = (config.seed * 1_000_003 + zlib.crc32(record.episode_id.encode())) % (2**31 - 1)
    submitted = await client.call("brain/submit", SubmitRequest(instruction=record.instruction,
                                                                episode_id=record.episode_id, options=options),
                                  output=Task, timeout=30)
    task = await _wait(client, submitted.task_id, config.episode_timeout_s + 60)
    record.task_state, record.steps, record.decisions = task.state.value, task.steps, task.decisions
    record.outcome = task.reason or task.state.value
    await _decisions(client, task.task_id, record)
    truth = await client.call("sim/truth", TruthRequest(trajectory=True), output=Truth, timeout=60)
    trajectory = list(truth.trajectory or []) or [truth.position]
    geodesics = await _geodesics(client, trajectory)
    record.trajectory = trajectory
    record.reference = list(truth.reference_path)
    record.goal = truth.goal
    record.collisions = truth.collisions
    final = truth.geodesic_to_goal
    if final is None or not math.isfinite(final):
        final = truth.euclidean_to_goal or math.inf
    if record.goal is not None and shortest is not None:
        record.metrics = episode_metrics(trajectory=trajectory, geodesics=geodesics, goal=record.goal,
                                         reference=record.reference, shortest=float(shortest),
                                         stopped=task.reason == "stop", final_geodesic=float(final))
    if plot_dir is not None:
        record.plot = await _plot(client, plot_dir, record.episode_id)


async def _wait(client: SkillClient, task_id: str, timeout: float) -> Task:
    deadline = time.monotonic() + timeout
    while True:
        task = await client.call("brain/get", TaskRef(task_id=task_id), output=Task, timeout=30)
        if task.state.terminal:
            return task
        if time.monotonic() > deadline:
            await client.call("brain/cancel", TaskRef(task_id=task_id), output=Task, timeout=30)
            continue
        await asyncio.sleep(0.25)


async def _decisions(client: SkillClient, task_id: str, record: EpisodeRecord) -> None:
    """Every decision, without the frames (results.json stays readable)."""
    after = -1
    while True:
        reply = await client.call("brain/events", EventsRequest(task_id=task_id, after=after, limit=500),
                                  output=EventList, timeout=60)
        for event in reply.events:
            after = event.seq
            if not isinstance(d := event.data, DecisionRecord):
                continue
            record.vlm_calls += 1 + len(d.queries or [])
            record.parse_failures += int(d.parsed is None or (isinstance(d.parsed, OfficialOutput)
                                                              and d.parsed.kind == "fail"))
            record.decision_log.append(d.model_dump(mode="json", include={
                "decision", "stage", "raw", "parsed", "call", "queries", "latency", "pose", "steps"}) |
                {"result": _short(d.result), "execution": _short_execution(d)})
        if not reply.more:
            return


def _short(result: PlannerOutcome | None) -> dict[str, Any] | None:
    """A result's outcome without its plan and state (results.json stays readable); recovery behaviours
    the planner ran are kept."""
    if result is None:
        return None
    return result.model_dump(mode="json", exclude_none=True, include={
        "reason", "steps", "error", "detail", "final_distance", "executed", "collisions", "recoveries"})


def _short_execution(d: DecisionRecord) -> dict[str, Any] | None:
    """How the output was executed (brain README, "Execution modes"), its calls as ``why: skill reason``."""
    if d.execution is None:
        return None
    out = d.execution.model_dump(mode="json", exclude_none=True, exclude={"calls"})
    out["calls"] = [f"{c.why}: {c.call.skill} {getattr(c.result, 'reason', None) or getattr(c.result, 'error', '')}"
                    for c in d.execution.calls]
    return out


async def _geodesics(client: SkillClient, points: list[tuple[float, float]]) -> list[float | None]:
    out: list[float | None] = []
    for i in range(0, len(points), 1000):
        chunk = points[i:i + 1000]
        reply = await client.call("sim/truth", TruthRequest(points=chunk), output=Truth, timeout=120)
        out += reply.point_geodesics or [None] * len(chunk)
    return out


async def _plot(client: SkillClient, plot_dir: Path, episode_id: str) -> str | None:
    try:
        reply = await client.call("sim/topdown", TopdownRequest(reference=True, trajectory=True, pixels_per_metre=40),
                                  output=TopdownResult, timeout=60)
    except SkillCallError:
        return None
    path = plot_dir / f"episode-{episode_id}.png"
    path.write_bytes(reply.png)
    return path.name


class ResultLog:
    """``episodes.jsonl`` in the output folder: one record per finished episode, appended as it ends.

    What is already there is not run again, so an interrupted run resumes where it stopped.
    """

    def __init__(self, folder: Path, config: RunConfig) -> None:
        self.folder = folder
        self.path = folder / "episodes.jsonl"
        folder.mkdir(parents=True, exist_ok=True)
        config_path = folder / "config.json"
        if config_path.exists():
            old = RunConfig.model_validate_json(config_path.read_text())
            if old.model_dump(exclude={"episodes_file", "label"}) != config.model_dump(exclude={"episodes_file", "label"}):
                raise ValueError(f"{folder} holds a run with another configuration ({old.name}); use another --out")
        config_path.write_text(config.model_dump_json(indent=2))
        self.records: dict[str, EpisodeRecord] = {}
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                if line.strip():
                    rec = EpisodeRecord.model_validate_json(line)
                    self.records[rec.episode_id] = rec

    def add(self, record: EpisodeRecord) -> None:
        self.records[record.episode_id] = record
        with self.path.open("a") as fh:
            fh.write(record.model_dump_json() + "\n")


async def robot_lost(client: SkillClient, window: float = 3.0, interval: float = 0.5, misses: int = 2) -> bool:
    """Whether the robot's services have left liveliness (its host or link is gone), watched for ``window`` s.

    Lost once they are missing at ``misses`` looks in a row, so one slow liveliness reply on a busy machine does
    not drop a robot. Seen present is no verdict until the window ends: a dead host's tokens linger until its
    link's lease runs out, and a killed process's call may fail before its router has withdrawn them, so the
    window must outlast the lease.
    """
    loop = asyncio.get_running_loop()
    end, missing = loop.time() + window, 0
    while True:
        present = SERVICES <= {ref.service for ref in await client.list_skills(timeout=min(2.0, window))}
        missing = 0 if present else missing + 1
        if missing >= misses:
            return True
        if loop.time() >= end:
            return False
        await asyncio.sleep(interval)


async def run_all(clients: dict[str, SkillClient], episodes: list[Episode], config: RunConfig, results: ResultLog,
                  plots: int, on_done: Callable[[EpisodeRecord], None],
                  before_episode: Callable[[str], Awaitable[None]] | None = None, lost_window: float = 3.0,
                  ) -> list[str]:
    """Each robot takes the next waiting episode until none is left; the robots lost on the way.

    An episode whose robot is lost (``robot_lost`` over ``lost_window`` s after a call got no answer) is queued
    again for the others, and a worker stays while episodes are in flight, since a lost one may come back to the queue.
    Episodes still waiting when every robot is lost stay unrecorded (a rerun of the command runs them).
    """
    waiting = asyncio.Queue[Episode]()
    for ep in episodes:
        if str(ep.episode_id) not in results.records:
            waiting.put_nowait(ep)
    plot_dir = results.folder / "plots"
    plot_dir.mkdir(exist_ok=True)
    plotted = sum(1 for r in results.records.values() if r.plot)
    lost_on: dict[str, list[str]] = {}
    lost: list[str] = []
    in_flight = 0
    changed = asyncio.Condition()

    async def next_episode() -> Episode | None:
        async with changed:
            await changed.wait_for(lambda: not waiting.empty() or in_flight == 0)
            return None if waiting.empty() else waiting.get_nowait()

    async def worker(robot: str, client: SkillClient) -> None:
        nonlocal plotted, in_flight
        while (ep := await next_episode()) is not None:
            in_flight += 1
            try:
                if before_episode is not None:
                    await before_episode(robot)
                want_plot = plotted < plots
                plotted += want_plot
                try:
                    record = await run_episode(client, robot, ep, config, plot_dir if want_plot else None,
                                               raise_transport=True)
                except TransportFailure as failure:
                    plotted -= want_plot
                    if await robot_lost(client, lost_window):
                        log.warning("robot %s lost during episode %s (%s); queued again for the others", robot,
                                    ep.episode_id, failure)
                        lost.append(robot)
                        lost_on.setdefault(str(ep.episode_id), []).append(robot)
                        waiting.put_nowait(ep)
                        return
                    record = failure.record  # the robot is still there: an error of this episode
                record.reruns = lost_on.get(record.episode_id, [])
                results.add(record)
                on_done(record)
            finally:
                in_flight -= 1
                async with changed:
                    changed.notify_all()

    await asyncio.gather(*(worker(robot, client) for robot, client in clients.items()))
    return lost


def dump_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(value, indent=2, default=str))

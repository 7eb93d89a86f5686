"""Recovery behaviours, the Nav2 way: what the planner does when a motion ends blocked.

A non-sliding body (a real robot, the simulator's default) stops at contact. Where the depth-built
costmap misses or misplaces an obstacle (a doorway corner, a chair leg under the camera's view),
following the plan pushes into it again and again. Nav2 answers with recovery behaviours driven by
its behaviour tree (clear the costmap, back up, spin, wait, then retry); the planner runs an ordered,
configurable list of them (``recovery`` in the settings):

- ``back_up``: reverse up to ``recovery_back_up`` metres in primitives, stopping at a contact;
- ``rotate``: turn toward free space: the smallest turn (within ``recovery_rotate_deg``) to a heading
  with ``recovery_probe`` metres of free costmap, bumper marks counted, else the freest heading; the
  camera sees the spot it could not, and perception maps it;
- ``replan``: a fresh map and a plan that keeps out of the bumper marks; one found ends the round;
- ``clear``: forget the bumper marks (Nav2 clears its costmap around the robot), for when they close
  the passage the robot needs: the next plan is on perception's map alone;
- ``wait``: ``recovery_wait_s`` seconds (something that moved may move away; the map catches up).

Every behaviour is bounded (its own distance or angle, the caller's step budget, and
``recovery_max_seconds``), checks the e-stop and cancel before each primitive, never steps into a
keep-out zone, and reports itself as a ``RecoveryRecord``.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agentvln.services.planner.search import INSCRIBED, Grid
from agentvln.services.planner.settings import PlannerSettings
from agentvln.shared.contracts.body import ActRequest, ActResult
from agentvln.shared.contracts.planner import PlannerError, RecoveryBehaviour, RecoveryRecord
from agentvln.shared.messages import BodyState
from agentvln.shared.skills import SkillError

Point = tuple[float, float]


@dataclass
class BumperMarks:
    """Contact points of the motion (where the disc touched what the map may not show), by round."""

    marks: list[tuple[Point, int]] = field(default_factory=list)

    def add(self, pose: BodyState, radius: float, round_: int) -> None:
        """The contact lies just ahead of the disc: the body stops at the last free sub-step."""
        reach = radius + 0.03
        self.marks.append(((pose.x + reach * math.cos(pose.yaw), pose.y + reach * math.sin(pose.yaw)), round_))

    def clear(self) -> int:
        dropped = len(self.marks)
        self.marks = []
        return dropped

    def points(self) -> list[Point]:
        return [p for p, _ in self.marks]

    def __len__(self) -> int:
        return len(self.marks)


def blocked_by_marks(grid: Grid, marks: Sequence[Point], reach: float) -> np.ndarray:
    """Cells whose centre lies within ``reach`` (the robot radius plus the mark's) of a mark."""
    blocked = np.zeros(grid.cost.shape, bool)
    if not marks:
        return blocked
    cells = int(math.ceil(reach / grid.resolution)) + 1
    for x, y in marks:
        r0, c0 = grid.cell(x, y)
        rows = np.arange(max(r0 - cells, 0), min(r0 + cells + 1, grid.cost.shape[0]))
        cols = np.arange(max(c0 - cells, 0), min(c0 + cells + 1, grid.cost.shape[1]))
        if not len(rows) or not len(cols):
            continue
        cy = grid.origin[1] + (rows + 0.5) * grid.resolution
        cx = grid.origin[0] + (cols + 0.5) * grid.resolution
        near = np.hypot(cy[:, None] - y, cx[None, :] - x) <= reach
        blocked[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] |= near
    return blocked


def free_run(grid: Grid, blocked: np.ndarray, x: float, y: float, heading: float, probe: float) -> float:
    """Metres the disc's centre can go along ``heading`` on free costmap cells (capped at ``probe``).

    The cell the robot stands on is skipped: it may sit in the inflation it is recovering from.
    """
    step = grid.resolution / 2
    start = grid.cell(x, y)
    d = step
    while d <= probe:
        r, c = grid.cell(x + d * math.cos(heading), y + d * math.sin(heading))
        if (r, c) != start:
            if not grid.inside(r, c) or grid.cost[r, c] >= INSCRIBED or blocked[r, c]:
                return d - step
        d += step
    return probe


class Mover(Protocol):
    """What a behaviour needs of the skill it recovers: primitives counted against its budget, and its
    interruptions (e-stop, cancel)."""

    def interruption(self) -> tuple[str | None, str | None]: ...

    def budget_spent(self) -> tuple[str, str] | None: ...

    async def act(self, request: ActRequest) -> ActResult: ...


@dataclass
class Context:
    """One recovery round's inputs: its number, the pose it starts from, the map and plan it may use."""

    round: int
    radius: float
    forward_step: float
    turn_step_deg: float
    grid: Callable[[], Awaitable[Grid]]
    replan: Callable[[BodyState], Awaitable[bool]] | None  # found a plan (navigate only)
    marks: BumperMarks
    enters_keepout: Callable[[Point, Point], bool]


class Recovery:
    """Runs behaviours for one skill call, and keeps their records."""

    def __init__(self, settings: PlannerSettings, mover: Mover, clock: Callable[[], float],
                 sleep: Callable[[float], Awaitable[None]]) -> None:
        self.s = settings
        self.mover, self.clock, self.sleep = mover, clock, sleep
        self.records: list[RecoveryRecord] = []

    async def round(self, behaviours: Sequence[RecoveryBehaviour], ctx: Context,
                    pose: BodyState) -> tuple[BodyState, RecoveryRecord | None, bool]:
        """Run the behaviours in order: (pose, the record that ended the round early or None, a plan was found).

        A replan that finds a plan ends the round; an e-stop, a cancel or a spent budget ends it too
        (that record is returned so the skill ends with that reason).
        """
        for behaviour in behaviours:
            record, pose, planned = await self._run(behaviour, ctx, pose)
            self.records.append(record)
            if record.outcome in ("estop", "cancelled", "budget"):
                return pose, record, False
            if planned:
                return pose, None, True
        return pose, None, False

    async def _run(self, behaviour: RecoveryBehaviour, ctx: Context,
                   pose: BodyState) -> tuple[RecoveryRecord, BodyState, bool]:
        started = self.clock()
        run = _Tally(behaviour=behaviour, round=ctx.round)
        planned = False
        try:
            if behaviour == "clear":
                dropped = ctx.marks.clear()
                run.outcome, run.detail = ("done", f"{dropped} bumper marks cleared") if dropped \
                    else ("skipped", "no bumper marks")
            elif behaviour == "back_up":
                pose = await self._back_up(ctx, pose, run, started)
            elif behaviour == "rotate":
                pose = await self._rotate(ctx, pose, run, started)
            elif behaviour == "replan":
                if ctx.replan is None:
                    run.outcome, run.detail = "skipped", "no plan to retry (move)"
                else:
                    planned = await ctx.replan(pose)
                    run.outcome = "done" if planned else "failed"
                    run.detail = (f"a new plan around {len(ctx.marks)} bumper marks" if planned
                                  else "no plan from here on the updated map")
            else:
                await self._wait(run, started)
        except SkillError as exc:
            if exc.code != PlannerError.ESTOP:
                raise
            run.outcome, run.detail = "estop", "the body refused: e-stop engaged"
        return run.record(self.clock() - started), pose, planned

    # -- the behaviours ----------------------------------------------------------------------------

    def _stop_reason(self, run: _Tally, started: float) -> bool:
        """Whether the behaviour must stop before its next primitive (sets the outcome when so)."""
        reason, why = self.mover.interruption()
        if reason is not None:
            run.outcome, run.detail = reason, why
            return True
        if (spent := self.mover.budget_spent()) is not None:
            run.outcome, run.detail = "budget", spent[1]
            return True
        if self.clock() - started > self.s.recovery_max_seconds:
            run.outcome, run.detail = "partial", f"its {self.s.recovery_max_seconds:g} s budget is spent"
            return True
        return False

    async def _back_up(self, ctx: Context, pose: BodyState, run: _Tally, started: float) -> BodyState:
        left = self.s.recovery_back_up
        while left > 1e-3:
            if self._stop_reason(run, started):
                return pose
            amount = min(ctx.forward_step, left)
            end = (pose.x - amount * math.cos(pose.yaw), pose.y - amount * math.sin(pose.yaw))
            if ctx.enters_keepout((pose.x, pose.y), end):
                run.outcome = "keepout"
                run.detail = f"backing {amount:.2f} m from ({pose.x:.2f}, {pose.y:.2f}) would enter a keep-out zone"
                return pose
            reply = await self.mover.act(ActRequest(forward=-amount))
            run.add(reply)
            pose, left = reply.state, left - amount
            if reply.collided:
                run.outcome, run.detail = "partial", f"blocked behind after {run.moved:.2f} m"
                return pose
        run.outcome = "done"
        return pose

    async def _rotate(self, ctx: Context, pose: BodyState, run: _Tally, started: float) -> BodyState:
        try:
            grid = await ctx.grid()
        except SkillError as exc:
            if exc.code == PlannerError.ESTOP:
                raise
            run.outcome, run.detail = "skipped", f"no map to find free space on: {exc.code}: {exc.detail}"
            return pose
        blocked = blocked_by_marks(grid, ctx.marks.points(), ctx.radius + self.s.recovery_mark_radius)
        probe = self.s.recovery_probe
        n = max(1, int(self.s.recovery_rotate_deg // ctx.turn_step_deg))
        step = math.radians(ctx.turn_step_deg)
        here = free_run(grid, blocked, pose.x, pose.y, pose.yaw, probe)
        turns = sorted((k for k in range(-n, n + 1) if k), key=lambda k: (abs(k), -k))  # nearest first, left first
        runs = {k: free_run(grid, blocked, pose.x, pose.y, pose.yaw + k * step, probe) for k in turns}
        clear = [k for k in turns if runs[k] >= probe]
        best = clear[0] if clear else max(turns, key=lambda k: runs[k])
        if runs[best] <= here:
            run.outcome = "skipped"
            run.detail = f"no heading within {n * ctx.turn_step_deg:g} degrees is freer than this one ({here:.2f} m)"
            return pose
        for _ in range(abs(best)):
            if self._stop_reason(run, started):
                return pose
            reply = await self.mover.act(ActRequest(turn=math.copysign(ctx.turn_step_deg, best)))
            run.add(reply)
            pose = reply.state
        run.outcome = "done"
        run.detail = f"{runs[best]:.2f} m of free costmap ahead (was {here:.2f} m)"
        return pose

    async def _wait(self, run: _Tally, started: float) -> None:
        total = self.s.recovery_wait_s
        end = self.clock() + min(total, self.s.recovery_max_seconds)
        while (left := end - self.clock()) > 0:
            reason, why = self.mover.interruption()
            if reason is not None:
                run.outcome, run.detail = reason, why
                return
            await self.sleep(min(left, 0.1))
        run.outcome, run.detail = "done", f"waited {total:g} s"


@dataclass
class _Tally:
    behaviour: RecoveryBehaviour
    round: int
    outcome: str = "done"
    steps: int = 0
    moved: float = 0.0
    turned: float = 0.0
    collisions: int = 0
    detail: str | None = None

    def add(self, reply: ActResult) -> None:
        self.steps += 1
        self.moved += reply.moved
        self.turned += reply.turned
        self.collisions += int(reply.collided)

    def record(self, seconds: float) -> RecoveryRecord:
        return RecoveryRecord.model_validate({
            "behaviour": self.behaviour, "round": self.round, "outcome": self.outcome, "steps": self.steps,
            "moved": self.moved, "turned": self.turned, "seconds": seconds, "collisions": self.collisions,
            "detail": self.detail})

"""Planning skills (tau > 0): `navigate`, `move`, `stop`."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import Literal

import numpy as np

from agentvln.services.planner.follower import PurePursuit, VertexFollower
from agentvln.services.planner.recovery import BumperMarks, Context, Recovery, blocked_by_marks
from agentvln.services.planner.search import (
    Grid,
    KeepOut,
    astar,
    nearest_passable,
    reachable_from,
    smooth,
    weights,
)
from agentvln.services.planner.state import PlannerState
from agentvln.shared.contracts.body import ActRequest, ActResult, DriveRequest, DriveResult
from agentvln.shared.contracts.perception import MapRequest, MapResult, PixelRequest, PixelResult
from agentvln.shared.contracts.planner import (MoveRequest, MoveResult, NavigateProgress, NavigateRequest, NavigateResult,
                                               PlannerError, Reason, RecoveryRecord, StopRequest, StopResult)
from agentvln.shared.contracts.vocabulary import Cost
from agentvln.shared.messages import BodyState, estop_payload
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("planner")
log = logging.getLogger(__name__)


def _state(ctx: SkillContext) -> PlannerState:
    return ctx.state  # type: ignore[no-any-return]


Plan = list[tuple[float, float]]


async def _resolve_goal(state: PlannerState, request: NavigateRequest) -> tuple[tuple[float, float], bool]:
    """The goal in world metres, and whether it may lie toward unknown space (a frontier)."""
    if request.point is not None:
        return request.point, False
    if request.pixel is not None:
        assert request.frame_seq is not None  # the request model insists
        reply = await state.perception("pixel_to_world", PixelRequest(u=request.pixel[0], v=request.pixel[1],
                                                                      frame_seq=request.frame_seq), PixelResult)
        return (reply.world[0], reply.world[1]), False
    assert request.waypoint is not None
    return (request.waypoint.world[0], request.waypoint.world[1]), request.waypoint.source != "path"


async def _grid(state: PlannerState) -> Grid:
    reply = await state.perception("map", MapRequest(png=False, raw=True), MapResult)
    if not reply.frames or reply.costmap is None:
        raise SkillError(PlannerError.NO_MAP, "perception has no map yet: call perceive first")
    age = time.time() - reply.updated_at
    if age > state.settings.map_max_age_s:
        raise SkillError(PlannerError.STALE_MAP, f"the map was last updated {age:.0f} s ago; call perceive first")
    return Grid(cost=np.asarray(reply.costmap), resolution=reply.resolution, origin=reply.origin)


def _plan(state: PlannerState, grid: Grid, start: tuple[float, float], goal: tuple[float, float],
          toward_unknown: bool, marks: list[tuple[float, float]] | None = None) -> Plan | str:
    """Path vertices from (after) ``start`` to the goal, or why there is none.

    ``marks`` (a recovering navigate's bumper marks) are obstacles the plan keeps the disc off.

    The last vertex is the raw goal unless the segment to it from the last cell would bring the
    disc nearer a keep-out zone than the plan's clearance: then the plan ends on the cell the goal
    snapped to (which ``goal_radius`` usually still counts as reached).
    """
    zones = state.keepout
    w = weights(grid, allow_unknown=toward_unknown, keepout=zones)
    if marks:
        w[blocked_by_marks(grid, marks, state.geometry.radius + state.settings.recovery_mark_radius)] = np.inf
    s = grid.cell(*start)
    g = grid.cell(*goal)
    if not grid.inside(*s):
        raise SkillError(PlannerError.OFF_MAP, "the robot is outside the mapped area")
    if not grid.inside(*g):
        raise SkillError(PlannerError.GOAL_OUTSIDE_MAP, f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is outside the map")
    snapped = nearest_passable(w, g, int(state.settings.goal_snap / grid.resolution))
    if snapped is None:
        return (f"no passable cell within goal_snap {state.settings.goal_snap} m of the goal "
                f"({'unknown' if grid.cost[g] == Cost.UNKNOWN else 'obstacle or keep-out'} space)")
    cells = astar(w, s, snapped)
    if cells is None:
        return "A* found no path from here to the goal on the costmap"
    path = [grid.center(r, c) for r, c in smooth(cells, w)[1:]]
    last = path[-1] if path else grid.center(*s)
    if not zones or _clear_of_zones(zones, grid, last, goal):
        path.append(goal)
    elif not path:
        path = [grid.center(*snapped)]
    return path


def _clear_of_zones(zones: KeepOut, grid: Grid, a: tuple[float, float], b: tuple[float, float]) -> bool:
    """The segment a-b crosses no cell of the grown zones, and the disc along it overlaps no zone."""
    ra, ca = grid.cell(*a)
    rb, cb = grid.cell(*b)
    n = int(max(abs(rb - ra), abs(cb - ca))) * 2 + 1
    rows = np.clip(np.round(np.linspace(ra, rb, n)).astype(int), 0, grid.cost.shape[0] - 1)
    cols = np.clip(np.round(np.linspace(ca, cb, n)).astype(int), 0, grid.cost.shape[1] - 1)
    return not zones.mask(grid)[rows, cols].any() and zones.segment_distance(a, b) >= zones.radius


def _dock(state: PlannerState, grid: Grid, target: tuple[float, float],
          start: tuple[float, float]) -> tuple[float, float]:
    """A pixel usually lands on the object itself (local target localization): dock beside it.

    The goal becomes the cell nearest the object point, within ``dock_radius``, that the robot
    can reach from where it stands (not the far side of a wall); a point with no such cell is
    left as is (and refused as ``goal_in_obstacle``, or ends ``no_path``).
    """
    r, c = grid.cell(*target)
    if not grid.inside(r, c) or grid.cost[r, c] < Cost.INSCRIBED:
        return target
    w = weights(grid, allow_unknown=False, keepout=state.keepout)
    reach = reachable_from(w, grid.cell(*start))
    if reach is None:
        return target
    cell = nearest_passable(np.where(reach, w, np.inf), (r, c), int(state.settings.dock_radius / grid.resolution))
    return target if cell is None else grid.center(*cell)


def _check_goal(state: PlannerState, grid: Grid, goal: tuple[float, float]) -> None:
    zones = state.keepout
    if zones and (inside := zones.distance(goal)) < zones.radius:
        where = "inside a keep-out zone" if inside <= 0 else (
            f"{inside:.2f} m from a keep-out zone: the robot (radius {zones.radius} m) would overlap it")
        raise SkillError(PlannerError.GOAL_IN_KEEPOUT, f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is {where}")
    r, c = grid.cell(*goal)
    if not grid.inside(r, c):
        raise SkillError(PlannerError.GOAL_OUTSIDE_MAP, f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is outside the map")
    if grid.cost[r, c] == Cost.LETHAL:
        raise SkillError(PlannerError.GOAL_IN_OBSTACLE, f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is on an obstacle")


@skills.skill(tau=Tau.PLANNING)
async def navigate(request: NavigateRequest, ctx: SkillContext) -> NavigateResult:
    """Plan on the costmap to a candidate, world point or pixel and drive there; ends reached, blocked, no_path,
    budget, cancelled or estop."""
    state = _state(ctx)
    settings = state.settings
    goal, toward_unknown = await _resolve_goal(state, request)
    grid = await _grid(state)
    if request.pixel is not None:
        pose = await state.pose()
        goal = _dock(state, grid, goal, (pose.x, pose.y))
    _check_goal(state, grid, goal)
    max_steps = request.max_steps or settings.max_steps
    distance = (max_steps * state.geometry.forward_step if request.max_steps or settings.max_distance is None
                else settings.max_distance)
    async with state.exclusive(ctx):
        runner = _Runner(state, ctx, goal, toward_unknown, request.goal_radius or settings.goal_radius,
                         max_steps, distance)
        return await runner.run(grid)


class _KeepoutAhead(Exception):
    """The next primitive would make the disc overlap a keep-out zone."""


def _toward_zero(value: float, step: float) -> float:
    return math.copysign(max(abs(value) - step, 0.0), value)


class _Runner:
    """One navigate call: plan, follow, replan, until a termination condition fires."""

    def __init__(self, state: PlannerState, ctx: SkillContext, goal: tuple[float, float], toward_unknown: bool,
                 radius: float, max_steps: int, max_distance: float) -> None:
        self.state, self.ctx, self.goal = state, ctx, goal
        self.toward_unknown, self.radius, self.max_steps = toward_unknown, radius, max_steps
        self.max_distance = max_distance
        self.velocity = state.settings.body_mode == "velocity"
        self.steps = self.collisions = self.replans = self.replan_failures = 0
        self.failed_in_row = 0
        self.travelled = 0.0
        self.planned: float | None = None
        self.path: Plan = []
        self.detail: str | None = None
        self.follower: VertexFollower | None = None
        self._tick_due: float | None = None  # velocity mode: when the next control tick is due
        self.control: PurePursuit | None = None
        self.new_plan = False
        self.replanned_at = 0  # the step count of the last scheduled replan (once per step count)
        self.pending: asyncio.Task[Plan | str | SkillError] | None = None  # velocity mode: a replan in flight
        self.started = state.clock()
        self.recovery = Recovery(state.settings, self, state.clock, state.sleep)
        self.marks = BumperMarks()  # contacts; kept out of plans once a recovery round has begun
        self.rounds = 0  # recovery rounds run
        self.collided_in_row = 0  # forward primitives in a row that were blocked

    def _result(self, reason: Reason, pose: BodyState, detail: str | None = None) -> NavigateResult:
        return NavigateResult(reason=reason, detail=detail if detail is not None else self.detail, steps=self.steps,
                              path_length=self.travelled, final_distance=math.dist((pose.x, pose.y), self.goal),
                              collisions=self.collisions, replans=self.replans, replan_failures=self.replan_failures,
                              goal=self.goal, planned_length=self.planned, plan=self.path or None,
                              recoveries=self.recovery.records or None)

    def _interrupted(self) -> Reason | None:
        return self._interruption()[0]

    def interruption(self) -> tuple[Reason | None, str | None]:
        return self._interruption()

    def budget_spent(self) -> tuple[Reason, str] | None:
        """The step or time budget, when it is spent (recovery primitives count against both)."""
        s = self.state.settings
        if not self.velocity and self.steps >= self.max_steps:
            return "steps_exhausted", f"{self.max_steps} primitives taken"
        if self.velocity and self.travelled >= self.max_distance:
            return "steps_exhausted", (f"travelled {self.travelled:.2f} m of the {self.max_distance:.2f} m "
                                       "budget (max_steps x forward_step, or max_distance)")
        if self.state.clock() - self.started > s.max_seconds:
            return "timeout", f"the {s.max_seconds:g} s budget is spent"
        return None

    async def act(self, request: ActRequest) -> ActResult:
        """One primitive, counted (steps, metres, collisions); a blocked forward one leaves a bumper mark."""
        reply = await self.state.body("act", request, ActResult)
        self.steps += 1
        self.travelled += reply.moved
        self.collisions += int(reply.collided)
        self.state.body_state = reply.state
        forward = request.action == "forward" or (request.forward or 0.0) > 0
        if forward:
            self.collided_in_row = self.collided_in_row + 1 if reply.collided else 0
            if reply.collided:
                self.marks.add(reply.state, self.state.geometry.radius, self.rounds + 1)
        return reply

    def _interruption(self) -> tuple[Reason | None, str | None]:
        if self.state.estop:
            return "estop", None
        body = self.state.body_state
        if body is not None and body.estop:  # the body's own latch (a stream command gets no refusal)
            return "estop", "the body reports its e-stop engaged"
        if self.ctx.cancelled:
            return "cancelled", self.ctx.commander_lost
        return None, None

    def _use(self, path: Plan) -> None:
        s = self.state.settings
        self.path, self.new_plan = path, True
        g = self.state.geometry
        self.follower = VertexFollower(path, g.forward_step, math.radians(g.turn_step_deg))
        previous = self.control
        self.control = PurePursuit(path, max_v=s.max_v, max_omega=s.max_omega, max_accel=s.max_accel,
                                   max_alpha=s.max_alpha)
        if previous is not None:  # keep the current velocity: no jump at a replan
            self.control.v, self.control.omega = previous.v, previous.omega

    async def run(self, grid: Grid) -> NavigateResult:
        pose = await self.state.pose()
        path = _plan(self.state, grid, (pose.x, pose.y), self.goal, self.toward_unknown)
        if isinstance(path, str):
            return self._result("no_path", pose, path)
        self.planned = float(sum(math.dist(a, b) for a, b in zip([(pose.x, pose.y), *path], path, strict=False)))
        self._use(path)
        try:
            reason, detail, pose = await self._loop(pose)
            while reason == "blocked" and self._may_recover():
                pose = await self._halt(reason, pose)
                reason, detail, pose = await self._recover(pose, detail)
        except (Exception, asyncio.CancelledError):
            if self.velocity:  # a body or perception error: zero the command now, not at the deadman
                with contextlib.suppress(Exception, asyncio.CancelledError):
                    await self.state.body("drive", DriveRequest(v=0.0, omega=0.0), DriveResult, timeout=2.0)
            raise
        finally:
            if self.pending is not None:
                self.pending.cancel()
        pose = await self._halt(reason, pose)
        return self._result(reason, pose, detail)

    async def _loop(self, pose: BodyState) -> tuple[Reason, str | None, BodyState]:
        """Follow and replan until a termination condition fires: (reason, detail, pose)."""
        s = self.state.settings
        best, best_step, best_at = math.dist((pose.x, pose.y), self.goal), self.steps, self.state.clock()
        guarded = False  # a replan was just made because the next step would enter a keep-out zone
        stuck = s.recovery_stuck_collisions if s.recovery_enabled and not self.velocity else None
        self.collided_in_row = 0
        while True:
            reason, why = self._interruption()
            if reason is not None:
                return reason, why, pose
            distance = math.dist((pose.x, pose.y), self.goal)
            if distance <= self.radius:
                return "reached", None, pose
            if (spent := self.budget_spent()) is not None:
                return (*spent, pose)
            if stuck is not None and self.collided_in_row >= stuck:
                return "blocked", f"{self.collided_in_row} forward primitives in a row collided", pose
            if distance < best - s.progress_epsilon:
                best, best_step, best_at = distance, self.steps, self.state.clock()
            elif not self.velocity and self.steps - best_step >= s.blocked_steps:
                return "blocked", f"no progress of {s.progress_epsilon} m in {s.blocked_steps} primitives", pose
            elif self.velocity and self.state.clock() - best_at >= s.blocked_seconds:
                return "blocked", f"no progress of {s.progress_epsilon} m in {s.blocked_seconds:g} s", pose
            if (ended := await self._maybe_replan(pose)) is not None:
                return (*ended, pose)
            try:
                pose = await (self._step_velocity(pose) if self.velocity else self._step_discrete(pose))
                guarded = False
            except _KeepoutAhead:
                if guarded:
                    return "blocked", "the next primitive would enter a keep-out zone, even after replanning", pose
                guarded = True
                outcome = await self._replan_outcome(pose)
                if (ended := self._replanned(outcome)) is not None:
                    return (*ended, pose)
                continue
            except SkillError as exc:
                if exc.code != PlannerError.ESTOP:  # the body latched its e-stop before this loop saw it
                    raise
                return "estop", "the body refused: e-stop engaged", pose
            self.ctx.progress(NavigateProgress(
                step=self.steps, distance=math.dist((pose.x, pose.y), self.goal), x=pose.x, y=pose.y, yaw=pose.yaw,
                collisions=self.collisions, plan=list(self.path) if self.new_plan else None))
            self.new_plan = False

    # -- replanning -------------------------------------------------------------------------------

    async def _maybe_replan(self, pose: BodyState) -> tuple[Reason, str] | None:
        """Every ``replan_every`` steps: discrete bodies wait for the replan; velocity bodies keep driving
        on the last plan while it runs and take it up when it is done."""
        due = self.steps > 0 and self.steps % self.state.settings.replan_every == 0 and self.steps != self.replanned_at
        if due:
            self.replanned_at = self.steps
        if not self.velocity:
            return self._replanned(await self._replan_outcome(pose)) if due else None
        if due and self.pending is None:
            self.pending = asyncio.create_task(self._replan_outcome(pose))
        if self.pending is not None and self.pending.done():
            outcome, self.pending = self.pending.result(), None
            return self._replanned(outcome)
        return None

    async def _replan_outcome(self, pose: BodyState) -> Plan | str | SkillError:
        try:
            grid = await _grid(self.state)
            marks = self.marks.points() if self.rounds else None
            return _plan(self.state, grid, (pose.x, pose.y), self.goal, self.toward_unknown, marks)
        except SkillError as exc:
            return exc

    # -- recovery ---------------------------------------------------------------------------------

    def _may_recover(self) -> bool:
        s = self.state.settings
        return s.recovery_enabled and bool(s.recovery) and self.rounds < s.recovery_rounds

    async def _recover(self, pose: BodyState, why: str | None) -> tuple[Reason, str | None, BodyState]:
        """One recovery round after a blocked ending, then navigation goes on from where it left the body
        (or the run ends: an e-stop, a cancel, a spent budget, a replan failure that ends it)."""
        self.rounds += 1
        if self.pending is not None:  # velocity mode: a replan from before the round is of no use after it
            self.pending.cancel()
            self.pending = None
        g = self.state.geometry
        log.info("navigate %s: blocked (%s); recovery round %d", self.ctx.call_id, why, self.rounds)
        ctx = Context(round=self.rounds, radius=g.radius, forward_step=g.forward_step, turn_step_deg=g.turn_step_deg,
                      grid=lambda: _grid(self.state), replan=self._recovery_replan, marks=self.marks,
                      enters_keepout=self.state.keepout.enters)
        pose, ended, planned = await self.recovery.round(self.state.settings.recovery, ctx, pose)
        self._tick_due = None
        if ended is not None:
            if ended.outcome == "budget" and (spent := self.budget_spent()) is not None:
                return (*spent, pose)
            return ("estop" if ended.outcome == "estop" else "cancelled"), ended.detail, pose
        if not planned and (stop := self._replanned(await self._replan_outcome(pose))) is not None:
            return (*stop, pose)
        return await self._loop(pose)

    async def _recovery_replan(self, pose: BodyState) -> bool:
        """The ``replan`` behaviour: a new plan around the bumper marks, taken up when found."""
        outcome = await self._replan_outcome(pose)
        if isinstance(outcome, list):
            self._replanned(outcome)
            return True
        self.replan_failures += 1
        return False

    def _replanned(self, outcome: Plan | str | SkillError) -> tuple[Reason, str] | None:
        """Take a new plan; or, deliberately, keep the last one after a failed replan (logged, counted)
        until ``max_replan_failures`` fail in a row: then end no_path (the updated map has none) or
        map_unavailable (no fresh map: stale, missing, perception down)."""
        if isinstance(outcome, list):
            self.failed_in_row = 0
            self.replans += 1
            self._use(outcome)
            return None
        self.replan_failures += 1
        self.failed_in_row += 1
        reason: Reason = "no_path" if isinstance(outcome, str) else "map_unavailable"
        why = outcome if isinstance(outcome, str) else f"{outcome.code}: {outcome.detail}"
        limit = self.state.settings.max_replan_failures
        if self.failed_in_row >= limit:
            return reason, f"{self.failed_in_row} replans in a row failed; the last: {why}"
        self.detail = f"a replan failed and the last plan was kept: {why}"
        log.warning("navigate %s: replan failed (%d in a row, %d end it), keeping the last plan: %s",
                    self.ctx.call_id, self.failed_in_row, limit, why)
        return None

    # -- stepping ---------------------------------------------------------------------------------

    async def _step_discrete(self, pose: BodyState) -> BodyState:
        assert self.follower is not None
        kind, amount = self.follower.next(pose.x, pose.y, pose.yaw)
        if kind == "forward" and self.state.keepout.enters(
                (pose.x, pose.y), (pose.x + amount * math.cos(pose.yaw), pose.y + amount * math.sin(pose.yaw))):
            raise _KeepoutAhead
        request = ActRequest(forward=amount) if kind == "forward" else ActRequest(turn=math.degrees(amount))
        return (await self.act(request)).state

    async def _step_velocity(self, pose: BodyState) -> BodyState:
        s = self.state.settings
        control = self.control
        assert control is not None
        dt = 1.0 / s.control_hz
        before = control.v
        v, omega = control.command(pose.x, pose.y, pose.yaw, dt)
        zones = self.state.keepout
        if zones and v > 0:
            def ahead(speed: float) -> tuple[float, float]:  # where braking from ``speed`` would stop
                reach = speed * dt + speed * speed / (2 * s.max_accel)
                return pose.x + reach * math.cos(pose.yaw), pose.y + reach * math.sin(pose.yaw)

            if zones.enters((pose.x, pose.y), ahead(v)):
                v = max(0.0, before - s.max_accel * dt)  # brake within the limit ...
                if zones.enters((pose.x, pose.y), ahead(v)):
                    v = 0.0  # ... or at once: the zone is a hard limit, like an e-stop
                control.v = v
        await self.state.drive(v, omega)
        await self._next_tick(dt)
        self.steps += 1
        new = await self.state.pose()
        self.travelled += math.dist((pose.x, pose.y), (new.x, new.y))
        self.collisions += int(new.collided)
        return new

    async def _next_tick(self, dt: float) -> None:
        """Sleep until the next tick of a fixed-rate schedule: the time spent sending, planning and
        reading the pose comes out of the period instead of adding to it. A late tick is not made up
        for with a burst: the schedule restarts from now."""
        now = self.state.clock()
        due = self._tick_due + dt if self._tick_due is not None else now + dt
        self._tick_due = due if due > now else now
        await self.state.sleep(self._tick_due - now)

    async def _halt(self, reason: Reason, pose: BodyState) -> BodyState:
        """Bring a velocity body to rest: ramped down within max_accel and max_alpha, except after a
        stop (cancelled) or an e-stop, which command zero at once. Discrete bodies are at rest."""
        if not self.velocity:
            return pose
        s = self.state.settings
        control = self.control
        if reason not in ("cancelled", "estop") and control is not None:
            dt = 1.0 / s.control_hz
            v, omega = control.v, control.omega
            while (v or omega) and self._interrupted() is None:
                v, omega = _toward_zero(v, s.max_accel * dt), _toward_zero(omega, s.max_alpha * dt)
                control.v, control.omega = v, omega
                try:
                    await self.state.drive(v, omega)
                except SkillError:
                    break
                await self._next_tick(dt)
                new = await self.state.pose()
                self.travelled += math.dist((pose.x, pose.y), (new.x, new.y))
                pose = new
        try:
            await self.state.body("drive", DriveRequest(v=0.0, omega=0.0), DriveResult)
        except SkillError:
            pass  # the body's deadman stops it anyway
        if control is not None:
            control.v = control.omega = 0.0
        return pose


@skills.skill(tau=Tau.PLANNING)
async def move(request: MoveRequest, ctx: SkillContext) -> MoveResult:
    """Fine-grained self-correction: Forward (0.25 m) / Left / Right (15 degrees), count times; reports
    collisions; never enters a keep-out zone; a blocked forward runs the move recovery once, then the rest
    of the count goes on from there."""
    state = _state(ctx)
    async with state.exclusive(ctx):
        mover = _MoveMover(state, ctx)
        reply: ActResult | None = None
        reason: Literal["done", "cancelled", "estop", "keepout"] = "done"
        detail: str | None = None
        step = state.geometry.forward_step
        for _ in range(request.count):
            stopped, why = mover.interruption()
            if stopped is not None:
                reason, detail = ("estop" if stopped == "estop" else "cancelled"), why
                break
            if request.action == "forward" and state.keepout:
                pose = await state.pose()
                end = (pose.x + step * math.cos(pose.yaw), pose.y + step * math.sin(pose.yaw))
                if state.keepout.enters((pose.x, pose.y), end):
                    reason = "keepout"
                    detail = (f"a {step} m step from ({pose.x:.2f}, {pose.y:.2f}) would bring the robot within "
                              f"its radius ({state.keepout.radius} m) of a keep-out zone")
                    break
            try:
                reply = await state.body("act", ActRequest(action=request.action), ActResult)
            except SkillError as exc:
                if exc.code != PlannerError.ESTOP:
                    raise
                reason = "estop"
                break
            mover.count(reply)
            if request.action == "forward" and reply.collided and mover.may_recover():
                ended = await mover.recover(reply)
                if ended is not None:
                    reason, detail = ("estop" if ended.outcome == "estop" else "cancelled"), ended.detail
                    break
        records = mover.recovery.records
        body = state.body_state if records else (reply.state if reply else None)
        return MoveResult(executed=mover.executed, collisions=mover.collisions, moved=mover.moved, turned=mover.turned,
                          reason=reason, detail=detail, state=body, recoveries=records or None)


class _MoveMover:
    """`move`'s side of a recovery: its interruptions, and primitives recorded apart from ``executed``."""

    def __init__(self, state: PlannerState, ctx: SkillContext) -> None:
        self.state, self.ctx = state, ctx
        self.executed = self.collisions = 0
        self.moved = self.turned = 0.0
        self.recovery = Recovery(state.settings, self, state.clock, state.sleep)
        self.marks = BumperMarks()

    def interruption(self) -> tuple[Reason | None, str | None]:
        if self.state.estop:
            return "estop", None
        if self.ctx.cancelled:
            return "cancelled", self.ctx.commander_lost
        return None, None

    def budget_spent(self) -> tuple[Reason, str] | None:
        return None  # bounded by the behaviours' own limits and the one round a move runs

    def count(self, reply: ActResult) -> None:
        self.executed += 1
        self.collisions += int(reply.collided)
        self.moved += reply.moved
        self.turned += reply.turned
        self.state.body_state = reply.state

    def may_recover(self) -> bool:
        s = self.state.settings
        return s.recovery_enabled and bool(s.recovery_move) and not self.recovery.records

    async def act(self, request: ActRequest) -> ActResult:
        reply = await self.state.body("act", request, ActResult)
        self.state.body_state = reply.state
        return reply

    async def recover(self, blocked: ActResult) -> RecoveryRecord | None:
        """The move recovery round after a blocked forward: the record that ended it (an e-stop, a cancel)."""
        g = self.state.geometry
        self.marks.add(blocked.state, g.radius, 1)
        ctx = Context(round=1, radius=g.radius, forward_step=g.forward_step, turn_step_deg=g.turn_step_deg,
                      grid=lambda: _grid(self.state), replan=None, marks=self.marks,
                      enters_keepout=self.state.keepout.enters)
        _, ended, _ = await self.recovery.round(self.state.settings.recovery_move, ctx, blocked.state)
        return ended


@skills.skill(tau=Tau.PLANNING)
async def stop(request: StopRequest, ctx: SkillContext) -> StopResult:
    """Halt now: the running motion skill ends at its next step; optionally latch the e-stop."""
    state = _state(ctx)
    if request.estop == "release" and not state.latch.release_standalone():
        raise SkillError(PlannerError.ESTOP_RELEASE_REFUSED,
                         "the e-stop is released only by its authority, the gateway (DELETE /v1/estop with its token); "
                         "planner/stop releases only with estop_authority = none (no gateway)")
    active = state.active
    if active is not None:
        active.cancel()
    if request.estop == "engage":
        state.latch.engage("engaged by planner/stop")
    if request.estop is not None:
        engaged = request.estop == "engage"
        state.session.put(state.settings.keys.estop, estop_payload(engaged, source="planner"),
                          encoding="application/json")
    if state.settings.body_mode == "velocity":
        try:
            await state.body("drive", DriveRequest(v=0.0, omega=0.0), DriveResult, timeout=2.0)
        except SkillError:
            pass
    return StopResult(stopped=active is not None, estop=state.estop)

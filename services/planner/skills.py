"""Planning skills (tau > 0): `navigate`, `move`, `stop`."""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from agentvln.services.planner.follower import PurePursuit, VertexFollower
from agentvln.services.planner.search import (
    Grid,
    astar,
    in_keepout,
    nearest_passable,
    reachable_from,
    smooth,
    weights,
)
from agentvln.services.planner.state import PlannerState
from agentvln.shared.arrays import array_from_wire
from agentvln.shared.messages import BodyState, estop_payload
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("planner")
Reason = Literal["reached", "blocked", "no_path", "steps_exhausted", "timeout", "cancelled", "estop"]


def _state(ctx: SkillContext) -> PlannerState:
    return ctx.state  # type: ignore[no-any-return]


def _finite(*values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError("coordinates must be finite numbers")


class NavigateRequest(BaseModel):
    """Exactly one goal: a candidate id of the latest `perceive`, a world point, or an image pixel."""

    candidate: int | None = Field(default=None, ge=0, description="id from the latest perceive")
    point: tuple[float, float] | None = Field(default=None, description="world (x, y), metres")
    pixel: tuple[float, float] | None = Field(default=None, description="(u, v) in the last perceived frame")
    max_steps: int | None = Field(default=None, ge=1, le=10_000)
    goal_radius: float | None = Field(default=None, gt=0.05, le=3.0)

    @model_validator(mode="after")
    def _one_goal(self) -> NavigateRequest:
        given = [g is not None for g in (self.candidate, self.point, self.pixel)]
        if sum(given) != 1:
            raise ValueError("give exactly one of candidate, point, pixel")
        for g in (self.point, self.pixel):
            if g is not None:
                _finite(*g)
        return self


class NavigateResult(BaseModel):
    reason: Reason = Field(description="the termination condition beta that fired")
    steps: int
    path_length: float = Field(description="metres travelled")
    final_distance: float = Field(description="metres from the goal at the end")
    collisions: int
    replans: int
    goal: tuple[float, float]
    planned_length: float | None = Field(default=None, description="length of the first plan, metres")


async def _resolve_goal(state: PlannerState, request: NavigateRequest) -> tuple[tuple[float, float], bool]:
    """The goal in world metres, and whether it may lie toward unknown space (a frontier)."""
    if request.point is not None:
        return request.point, False
    if request.pixel is not None:
        reply = await state.perception("pixel_to_world", {"u": request.pixel[0], "v": request.pixel[1]})
        return (reply["world"][0], reply["world"][1]), False
    latest = state.candidates
    if latest is None:
        raise SkillError("unknown_candidate", "no perceive has offered candidates yet")
    for c in latest["candidates"]:
        if c["id"] == request.candidate:
            return (c["world"][0], c["world"][1]), c["source"] != "path"
    raise SkillError("unknown_candidate", f"candidate {request.candidate} is not among the latest "
                                          f"{len(latest['candidates'])} (frame {latest.get('frame_seq')})")


async def _grid(state: PlannerState) -> Grid:
    reply = await state.perception("map", {"png": False, "raw": True})
    if not reply.get("frames") or reply.get("costmap") is None:
        raise SkillError("no_map", "perception has no map yet: call perceive first")
    age = time.time() - float(reply.get("updated_at", 0.0))
    if age > state.settings.map_max_age_s:
        raise SkillError("stale_map", f"the map was last updated {age:.0f} s ago; call perceive first")
    cost = array_from_wire(reply["costmap"])
    return Grid(cost=np.array(cost), resolution=float(reply["resolution"]), origin=tuple(reply["origin"]))  # type: ignore[arg-type]


def _plan(state: PlannerState, grid: Grid, start: tuple[float, float], goal: tuple[float, float],
          toward_unknown: bool) -> list[tuple[float, float]] | None:
    w = weights(grid, allow_unknown=toward_unknown, keepout=state.settings.keepout)
    s = grid.cell(*start)
    g = grid.cell(*goal)
    if not grid.inside(*s):
        raise SkillError("off_map", "the robot is outside the mapped area")
    if not grid.inside(*g):
        raise SkillError("goal_outside_map", f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is outside the map")
    snapped = nearest_passable(w, g, int(state.settings.goal_snap / grid.resolution))
    if snapped is None:
        return None
    cells = astar(w, s, snapped)
    if cells is None:
        return None
    return [grid.center(r, c) for r, c in smooth(cells, w)[1:]] + [goal]


def _dock(state: PlannerState, grid: Grid, target: tuple[float, float],
          start: tuple[float, float]) -> tuple[float, float]:
    """A pixel usually lands on the object itself (local target localization): dock beside it.

    The goal becomes the cell nearest the object point, within ``dock_radius``, that the robot
    can reach from where it stands (not the far side of a wall); a point with no such cell is
    left as is (and refused as ``goal_in_obstacle``, or ends ``no_path``).
    """
    r, c = grid.cell(*target)
    if not grid.inside(r, c) or grid.cost[r, c] < 253:
        return target
    w = weights(grid, allow_unknown=False, keepout=state.settings.keepout)
    reach = reachable_from(w, grid.cell(*start))
    if reach is None:
        return target
    cell = nearest_passable(np.where(reach, w, np.inf), (r, c), int(state.settings.dock_radius / grid.resolution))
    return target if cell is None else grid.center(*cell)


def _check_goal(state: PlannerState, grid: Grid, goal: tuple[float, float]) -> None:
    if in_keepout(goal, state.settings.keepout):
        raise SkillError("goal_in_keepout", f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is inside a keep-out zone")
    r, c = grid.cell(*goal)
    if not grid.inside(r, c):
        raise SkillError("goal_outside_map", f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is outside the map")
    if grid.cost[r, c] == 254:
        raise SkillError("goal_in_obstacle", f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is on an obstacle")


@skills.skill(tau=Tau.PLANNING)
async def navigate(request: NavigateRequest, ctx: SkillContext) -> NavigateResult:
    """Plan on the costmap to a candidate, world point or pixel and drive there; ends reached, blocked, no_path, budget, cancelled or estop."""
    state = _state(ctx)
    settings = state.settings
    goal, toward_unknown = await _resolve_goal(state, request)
    grid = await _grid(state)
    if request.pixel is not None:
        pose = await state.pose()
        goal = _dock(state, grid, goal, (pose.x, pose.y))
    _check_goal(state, grid, goal)
    async with state.exclusive(ctx):
        runner = _Runner(state, ctx, goal, toward_unknown, request.goal_radius or settings.goal_radius,
                         request.max_steps or settings.max_steps)
        return await runner.run(grid)


class _Runner:
    """One navigate call: plan, follow, replan, until a termination condition fires."""

    def __init__(self, state: PlannerState, ctx: SkillContext, goal: tuple[float, float], toward_unknown: bool,
                 radius: float, max_steps: int) -> None:
        self.state, self.ctx, self.goal = state, ctx, goal
        self.toward_unknown, self.radius, self.max_steps = toward_unknown, radius, max_steps
        self.steps = self.collisions = self.replans = 0
        self.travelled = 0.0
        self.planned: float | None = None

    def _result(self, reason: Reason, pose: BodyState) -> NavigateResult:
        return NavigateResult(reason=reason, steps=self.steps, path_length=self.travelled,
                              final_distance=math.dist((pose.x, pose.y), self.goal), collisions=self.collisions,
                              replans=self.replans, goal=self.goal, planned_length=self.planned)

    def _interrupted(self) -> Reason | None:
        if self.state.estop:
            return "estop"
        if self.ctx.cancelled:
            return "cancelled"
        return None

    async def run(self, grid: Grid) -> NavigateResult:
        s = self.state.settings
        pose = await self.state.pose()
        started = time.monotonic()
        path = _plan(self.state, grid, (pose.x, pose.y), self.goal, self.toward_unknown)
        if path is None:
            return self._result("no_path", pose)
        self.planned = float(sum(math.dist(a, b) for a, b in zip([(pose.x, pose.y), *path], path, strict=False)))
        best, best_step, best_at = math.dist((pose.x, pose.y), self.goal), 0, time.monotonic()
        follower = self._follower(path)
        control = self._controller(path)
        while True:
            if (reason := self._interrupted()) is not None:
                await self._halt()
                return self._result(reason, pose)
            distance = math.dist((pose.x, pose.y), self.goal)
            if distance <= self.radius:
                await self._halt()
                return self._result("reached", pose)
            if self.steps >= self.max_steps:
                await self._halt()
                return self._result("steps_exhausted", pose)
            if time.monotonic() - started > s.max_seconds:
                await self._halt()
                return self._result("timeout", pose)
            if distance < best - s.progress_epsilon:
                best, best_step, best_at = distance, self.steps, time.monotonic()
            elif (self.steps - best_step >= s.blocked_steps if s.body_mode == "discrete"
                  else time.monotonic() - best_at >= s.blocked_seconds):
                await self._halt()
                return self._result("blocked", pose)
            if self.steps and self.steps % s.replan_every == 0:
                replanned = await self._replan(pose)
                if replanned is not None:
                    path, follower, control = replanned, self._follower(replanned), self._controller(replanned, control)
            try:
                pose = await (self._step_velocity(pose, control) if s.body_mode == "velocity"
                              else self._step_discrete(follower, pose))
            except SkillError as exc:
                if exc.code != "estop":  # the body latched its e-stop before this loop saw it
                    raise
                await self._halt()
                return self._result("estop", pose)
            self.ctx.progress({"step": self.steps, "distance": math.dist((pose.x, pose.y), self.goal),
                               "x": pose.x, "y": pose.y, "yaw": pose.yaw, "collisions": self.collisions})

    async def _replan(self, pose: BodyState) -> list[tuple[float, float]] | None:
        try:
            grid = await _grid(self.state)
            path = _plan(self.state, grid, (pose.x, pose.y), self.goal, self.toward_unknown)
        except SkillError:
            return None
        self.replans += 1
        return path

    def _controller(self, path: list[tuple[float, float]], previous: PurePursuit | None = None) -> PurePursuit:
        s = self.state.settings
        control = PurePursuit(path, max_v=s.max_v, max_omega=s.max_omega, max_accel=s.max_accel)
        if previous is not None:  # keep the current velocity: no jump at a replan
            control.v, control.omega = previous.v, previous.omega
        return control

    def _follower(self, path: list[tuple[float, float]]) -> VertexFollower:
        s = self.state.settings
        return VertexFollower(path, s.forward_step, math.radians(s.turn_step_deg))

    async def _step_discrete(self, follower: VertexFollower, pose: BodyState) -> BodyState:
        kind, amount = follower.next(pose.x, pose.y, pose.yaw)
        request = {"forward": amount} if kind == "forward" else {"turn": math.degrees(amount)}
        reply = await self.state.body("act", request)
        self.steps += 1
        self.travelled += float(reply["moved"])
        self.collisions += int(reply["collided"])
        new = BodyState.model_validate(reply["state"])
        self.state.body_state = new
        return new

    async def _step_velocity(self, pose: BodyState, control: PurePursuit) -> BodyState:
        dt = 1.0 / self.state.settings.control_hz
        v, omega = control.command(pose.x, pose.y, pose.yaw, dt)
        await self.state.body("drive", {"v": v, "omega": omega})
        await asyncio.sleep(dt)
        self.steps += 1
        new = await self.state.pose()
        self.travelled += math.dist((pose.x, pose.y), (new.x, new.y))
        self.collisions += int(new.collided)
        return new

    async def _halt(self) -> None:
        if self.state.settings.body_mode == "velocity":
            try:
                await self.state.body("drive", {"v": 0.0, "omega": 0.0})
            except SkillError:
                pass  # the body's deadman stops it anyway


class MoveRequest(BaseModel):
    action: Literal["forward", "left", "right"]
    count: int = Field(default=1, ge=1, le=20)


class MoveResult(BaseModel):
    executed: int
    collisions: int
    moved: float
    turned: float = Field(description="degrees, left positive")
    reason: Literal["done", "cancelled", "estop"]
    state: BodyState | None = None


@skills.skill(tau=Tau.PLANNING)
async def move(request: MoveRequest, ctx: SkillContext) -> MoveResult:
    """Fine-grained self-correction: Forward (0.25 m) / Left / Right (15 degrees), count times; reports collisions."""
    state = _state(ctx)
    async with state.exclusive(ctx):
        executed = collisions = 0
        moved = turned = 0.0
        reply: dict[str, Any] | None = None
        reason: Literal["done", "cancelled", "estop"] = "done"
        for _ in range(request.count):
            if state.estop:
                reason = "estop"
                break
            if ctx.cancelled:
                reason = "cancelled"
                break
            try:
                reply = await state.body("act", {"action": request.action})
            except SkillError as exc:
                if exc.code != "estop":
                    raise
                reason = "estop"
                break
            executed += 1
            collisions += int(reply["collided"])
            moved += float(reply["moved"])
            turned += float(reply["turned"])
        body = BodyState.model_validate(reply["state"]) if reply else None
        if body is not None:
            state.body_state = body
        return MoveResult(executed=executed, collisions=collisions, moved=moved, turned=turned, reason=reason,
                          state=body)


class StopRequest(BaseModel):
    estop: Literal["engage", "release"] | None = Field(
        default=None, description="also latch (engage) or release the e-stop for every body and motion skill")


class StopResult(BaseModel):
    stopped: bool = Field(description="a motion skill was running and was told to stop")
    estop: bool


@skills.skill(tau=Tau.PLANNING)
async def stop(request: StopRequest, ctx: SkillContext) -> StopResult:
    """Halt now: the running motion skill ends at its next step; optionally latch or release the e-stop."""
    state = _state(ctx)
    active = state.active
    if active is not None:
        active.cancel()
    if request.estop is not None:
        engaged = request.estop == "engage"
        state.estop = engaged
        state.session.put(state.settings.keys.estop, estop_payload(engaged), encoding="application/json")
    if state.settings.body_mode == "velocity":
        try:
            await state.body("drive", {"v": 0.0, "omega": 0.0}, timeout=2.0)
        except SkillError:
            pass
    return StopResult(stopped=active is not None, estop=state.estop)

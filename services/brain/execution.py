"""How an output in the official grammar becomes planner calls, in the two execution modes.

``paper`` (the default): one output, one motion run to its own termination - a waypoint or target
`navigate` until it reaches, blocks or spends the task's steps; an action sequence as `move` calls,
one per run of identical primitives.

``official``: what the official evaluation loop does with the same text - the whole action sequence,
the model asked again every ``plan_interval`` primitives (a `navigate` bounded by that many steps
instead of a cancel), any coordinate snapped to a candidate within ``snap_px``, the official
fallbacks (a pixel outside the image back-projected on the floor, the nearest candidate when a goal
cannot be used, one FORWARD when nothing moves), and the consecutive-target stop rule.

Neither mode stands still decision after decision on a pixel outside the image (paper: the nearest
candidate, else one FORWARD; official: the floor ray). A goal the planner refuses is, in the paper's
mode, the policy's to answer (the refusal is in its ``results``, as any skill's); the official mode
falls back to the nearest candidate, else one FORWARD, as the official code does. Each decision's
``ExecutionRecord`` says what was sent and why (services/brain/README.md, "Execution modes").
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import numpy as np

from agentvln.services.brain.dialects.agentvln import STAGES, Parsed, snap
from agentvln.services.brain.dialects.base import View, in_image
from agentvln.services.brain.settings import BrainSettings
from agentvln.shared.contracts.brain import (ExecutedCall, ExecutionRecord, PlannerCall, PlannerOutcome, Refusal,
                                             StopRuleState)
from agentvln.shared.contracts.planner import MoveRequest, MoveResult, NavigateRequest, NavigateResult
from agentvln.shared.geometry import pixel_rays
from agentvln.shared.messages import CameraView, CandidateWaypoint

Dispatch = Callable[[NavigateRequest | MoveRequest], Awaitable[tuple[PlannerCall, PlannerOutcome]]]
"""The loop's planner call: the call as the event records it and its result (a refusal included);
an e-stop or a planner that does not answer ends the task from inside it."""

RAY_MAX_M = 20.0
"""The official back-projection: a floor ray is cut at 20 m ..."""
RAY_ABOVE_HORIZON_M = 5.0
"""... and a ray that never meets the floor gives the point 5 m along it."""
MAX_MOVE = 20
"""`move` takes at most 20 primitives per call (MoveRequest.count)."""


@dataclass
class StopRule:
    """The official consecutive-target rule: ``count`` consecutive ``<target>`` outputs whose world points
    each lie within ``distance`` m of the previous one make the agent drive to the last and stop there.

    Any other output, or a target that came to no world point, clears it; a failed distance check only
    drops the oldest point (the official window slides)."""

    count: int = 3
    distance: float = 1.0
    points: list[tuple[float, float]] = field(default_factory=list)

    def update(self, kind: str, world: tuple[float, float] | None) -> bool:
        """Take one decision's output; True when the rule fires (its point: ``points[-1]``)."""
        if self.count <= 0:
            return False
        if kind != "target" or world is None:
            self.points = []
            return False
        self.points = [*self.points, world][-self.count:]
        if len(self.points) < self.count:
            return False
        return all(math.dist(a, b) <= self.distance for a, b in itertools.pairwise(self.points))


def floor_ray(frame: CameraView, pixel: tuple[float, float], camera_height: float) -> tuple[float, float]:
    """The official ray-floor back-projection for any pixel, inside the image or not: where the pixel's
    ray meets the floor, at most 20 m away; 5 m along the ray when it looks above the horizon.

    The official code casts the ray from the agent's base (a plane 1.25 m below the floor); this casts
    it from the camera, ``camera_height`` above the floor, which is the geometry the pixel has."""
    ray = frame.pose.rotation @ pixel_rays(frame.intrinsics, np.array(pixel[0]), np.array(pixel[1]))
    ray = ray / np.linalg.norm(ray)
    origin = np.asarray(frame.pose.position, dtype=float)
    t = -camera_height / ray[2] if ray[2] < -1e-6 else RAY_ABOVE_HORIZON_M
    point = origin + min(t, RAY_MAX_M) * ray
    return float(point[0]), float(point[1])


def runs(actions: list[str]) -> list[tuple[str, int]]:
    """Consecutive identical primitives as (action, count), split at `move`'s 20 per call."""
    out: list[tuple[str, int]] = []
    for action, group in itertools.groupby(actions):
        n = len(list(group))
        while n > 0:
            out.append((action, min(n, MAX_MOVE)))
            n -= MAX_MOVE
    return out


@dataclass
class Executed:
    """A decision's motion: its stage, what was sent, and whether the task now ends with STOP."""

    stage: str
    record: ExecutionRecord
    stop: bool = False


class Executor:
    """One task's execution of the official grammar; it holds the stop rule across the task's decisions."""

    def __init__(self, settings: BrainSettings, dispatch: Dispatch, remaining: Callable[[], int],
                 cancelled: Callable[[], bool]) -> None:
        self.settings, self.dispatch, self.remaining, self.cancelled = settings, dispatch, remaining, cancelled
        self.official = settings.execution == "official"
        self.rule = StopRule(settings.stop_rule_count, settings.stop_rule_distance)

    async def execute(self, parsed: Parsed, view: View, frame: CameraView, camera_height: float) -> Executed:
        record = ExecutionRecord(mode=self.settings.execution)
        if self.official:
            record.step_limit = self.settings.plan_interval
        if parsed.kind in ("waypoint", "target", "unknown"):
            return await self._coordinate(parsed, view, frame, camera_height, record)
        self._rule(record, parsed.kind, None)
        if parsed.kind == "stop":
            return Executed("stop", record, stop=True)
        if parsed.kind == "actions":
            await self._actions(list(parsed.actions), record)
        else:  # the official fallback for an unparseable output
            record.fallback, record.fallback_detail = "unparseable", "no form of the grammar: one FORWARD"
            await self._actions(["forward"], record)
        return Executed(STAGES[parsed.kind], record)

    # -- action sequences -------------------------------------------------------------------------

    async def _actions(self, actions: list[str], record: ExecutionRecord, why: str = "output") -> None:
        """The whole sequence (official: its first plan_interval primitives), one `move` per run; a run
        that does not finish (keep-out, cancel, refusal) ends it."""
        limit = self.settings.plan_interval if self.official and why == "output" else len(actions)
        todo = actions[:min(limit, self.remaining())]
        if not todo:  # the task's steps are spent: its budget ends it
            return
        record.actions = [*(record.actions or []), *todo]
        for action, count in runs(todo):
            _, result = await self._send(MoveRequest(action=action, count=count), record,
                                         why if not record.calls else ("sequence" if why == "output" else why))
            if not (isinstance(result, MoveResult) and result.reason == "done"):
                break

    # -- coordinates ------------------------------------------------------------------------------

    async def _coordinate(self, parsed: Parsed, view: View, frame: CameraView, camera_height: float,
                          record: ExecutionRecord) -> Executed:
        assert parsed.pixel is not None
        pixel, candidates = parsed.pixel, view.candidates
        limits = self._limits()
        # paper: a target pixel is the target (local localization), never a candidate; official: any coordinate
        index = snap(pixel, [c.pixel for c in candidates], self.settings.snap_px) \
            if self.official or parsed.kind != "target" else None
        request: NavigateRequest | None = None
        if index is not None:
            record.snapped, record.snap_px = candidates[index].id, math.dist(pixel, candidates[index].pixel)
            request, source = NavigateRequest(waypoint=candidates[index], **limits), "candidate"
        elif in_image(pixel, frame.intrinsics.width, frame.intrinsics.height):
            request, source = NavigateRequest(pixel=pixel, frame_seq=view.frame_seq, **limits), "pixel"
        elif self.official:
            request = NavigateRequest(point=floor_ray(frame, pixel, camera_height), **limits)
            source = "floor_ray"
        else:
            record.fallback = "out_of_image"
            record.fallback_detail = (f"pixel ({pixel[0]:g}, {pixel[1]:g}) is outside the "
                                      f"{frame.intrinsics.width}x{frame.intrinsics.height} image")
        goal: NavigateResult | None = None
        if request is not None:
            _, result = await self._send(request, record, "output")
            if isinstance(result, NavigateResult):
                goal, record.goal_source = result, source
            elif self.official:  # paper: the refusal is the policy's to answer (``results``), as any skill's
                assert isinstance(result, Refusal)
                record.fallback, record.fallback_detail = "refused", f"{result.error}: {result.detail}"
            else:
                return Executed(STAGES[parsed.kind], record)
        if goal is None:
            goal = await self._fallback(pixel, candidates, index, record)
        if goal is not None:
            record.goal = goal.goal
        stage = STAGES[parsed.kind] if goal is not None else "correction"
        if self._rule(record, parsed.kind, goal.goal if goal is not None else None):
            return Executed(stage, record, stop=await self._pursue(record))
        if self.official and goal is not None and goal.steps == 0:  # the official "planning gave nothing"
            record.fallback = record.fallback or "no_motion"
            record.fallback_detail = record.fallback_detail or f"navigate took no step ({goal.reason}): one FORWARD"
            await self._actions(["forward"], record, "fallback")
        return Executed(stage, record)

    async def _fallback(self, pixel: tuple[float, float], candidates: list[CandidateWaypoint], tried: int | None,
                        record: ExecutionRecord) -> NavigateResult | None:
        """The official last resort: the nearest candidate at any distance; with none (or refused), one FORWARD."""
        others = [i for i in range(len(candidates)) if i != tried]
        if others:
            nearest = min(others, key=lambda i: math.dist(pixel, candidates[i].pixel))
            _, result = await self._send(NavigateRequest(waypoint=candidates[nearest], **self._limits()), record,
                                         "fallback")
            if isinstance(result, NavigateResult):
                record.goal_source = "candidate"
                record.fallback_detail = (f"{record.fallback_detail}; the nearest candidate, "
                                          f"{candidates[nearest].id}")
                return result
        record.fallback_detail = f"{record.fallback_detail}; one FORWARD"
        await self._actions(["forward"], record, "fallback")
        return None

    def _limits(self) -> dict[str, float | int]:
        """A navigate's bounds: official - plan_interval primitives and the follower's goal radius (the
        model is asked again after them); paper - the task's remaining steps and the planner's radius."""
        remaining = max(1, self.remaining())
        if self.official:
            return {"max_steps": min(self.settings.plan_interval, remaining),
                    "goal_radius": self.settings.official_goal_radius}
        return {"max_steps": remaining}

    # -- the stop rule ----------------------------------------------------------------------------

    def _rule(self, record: ExecutionRecord, kind: str, world: tuple[float, float] | None) -> bool:
        if not self.official or self.settings.stop_rule_count <= 0:
            return False
        fired = self.rule.update(kind, world)
        record.stop_rule = StopRuleState(points=list(self.rule.points), fired=fired)
        return fired

    async def _pursue(self, record: ExecutionRecord) -> bool:
        """Drive to the rule's point without asking the model, until the planner has no motion left toward it
        (reached within the goal radius, no path, refused, or a navigate that took no step): then STOP.
        False when the task's steps ran out first, or it was cancelled (the loop ends it then)."""
        point = self.rule.points[-1]
        while not self.cancelled() and (remaining := self.remaining()) > 0:
            _, result = await self._send(NavigateRequest(point=point, max_steps=remaining,
                                                         goal_radius=self.settings.official_goal_radius),
                                         record, "stop_rule")
            if isinstance(result, Refusal) or not isinstance(result, NavigateResult) or result.steps == 0 \
                    or result.reason in ("reached", "no_path"):
                assert record.stop_rule is not None
                record.stop_rule.arrived = True
                return True
            if result.reason == "cancelled":
                return False
        return False

    async def _send(self, request: NavigateRequest | MoveRequest, record: ExecutionRecord,
                    why: str) -> tuple[PlannerCall, PlannerOutcome]:
        call, result = await self.dispatch(request)
        record.calls = [*record.calls, ExecutedCall(why=why, call=call, result=_slim(result))]
        return call, result


def _slim(result: PlannerOutcome) -> PlannerOutcome:
    """A result as ``calls`` keeps it: without the plan followed and the body state (the event's ``result``
    keeps the first call's whole), so a decision of several calls stays a small event."""
    if isinstance(result, NavigateResult):
        return result.model_copy(update={"plan": None})
    if isinstance(result, MoveResult):
        return result.model_copy(update={"state": None})
    return result

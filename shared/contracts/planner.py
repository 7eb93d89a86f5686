"""The planner's contract: `navigate`, `move` and `stop`.

Planning skills have tau > 0: they move the body until their termination condition fires, and
report which one did (``reason``).
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from agentvln.shared.messages import BodyState, CandidateWaypoint


class PlannerError(str, Enum):
    """Codes of the errors the planner's skills reply with (a refusal before moving)."""

    ESTOP = "estop"  # the e-stop is engaged (the body's own refusal keeps this code too)
    ESTOP_RELEASE_REFUSED = "estop_release_refused"  # only the e-stop's authority (the gateway) releases it
    BUSY = "busy"  # another motion skill is running
    NO_MAP = "no_map"
    STALE_MAP = "stale_map"
    OFF_MAP = "off_map"  # the robot is outside the mapped area
    GOAL_OUTSIDE_MAP = "goal_outside_map"
    GOAL_IN_OBSTACLE = "goal_in_obstacle"
    GOAL_IN_KEEPOUT = "goal_in_keepout"
    STALE_FRAME = "stale_frame"  # a pixel goal's frame is no longer held by perception
    PIXEL_OUT_OF_IMAGE = "pixel_out_of_image"
    BODY_ERROR = "body_error"  # the body failed (``data.cause``: its own code)
    PERCEPTION_ERROR = "perception_error"  # perception failed (``data.cause``: its own code)


Reason = Literal["reached", "blocked", "no_path", "map_unavailable", "steps_exhausted", "timeout", "cancelled",
                 "estop"]


RecoveryBehaviour = Literal["clear", "back_up", "rotate", "replan", "wait"]
"""The planner's recovery behaviours (services/planner/README.md, "Recovery")."""


class RecoveryRecord(BaseModel):
    """One recovery behaviour the planner ran after a motion ended blocked: what, how far, how it ended."""

    behaviour: RecoveryBehaviour
    round: int = Field(ge=1, description="the recovery round it belongs to (one per blocked ending)")
    outcome: Literal["done", "partial", "failed", "skipped", "keepout", "estop", "cancelled", "budget"] = Field(
        description="done: ran in full (replan: found a plan); partial: cut short by a collision or its own time "
                    "bound; failed: replan found none; skipped: nothing to do; keepout: the next step would enter a "
                    "keep-out zone; "
                    "estop, cancelled; budget: the skill's step or time budget ran out (the skill ends)")
    steps: int = Field(default=0, ge=0, description="primitives it took (navigate counts them in its steps; move "
                                                    "does not count them in executed)")
    moved: float = Field(default=0.0, description="metres travelled")
    turned: float = Field(default=0.0, description="degrees turned, left positive")
    seconds: float = Field(default=0.0, ge=0, description="seconds it took, on the planner's monotonic clock")
    collisions: int = Field(default=0, ge=0)
    detail: str | None = None


def _finite(*values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError("coordinates must be finite numbers")


class NavigateRequest(BaseModel):
    """Exactly one goal: a waypoint `perceive` offered, a world point, or an image pixel of a perceived frame.

    Each names what it refers to: a waypoint carries its world point (the planner keeps no copy of
    any perceive), a pixel goes with the ``frame_seq`` of the frame it was picked in.
    """

    waypoint: CandidateWaypoint | None = Field(default=None, description="a candidate from a perceive result")
    point: tuple[float, float] | None = Field(default=None, description="world (x, y), metres")
    pixel: tuple[float, float] | None = Field(default=None, description="(u, v) in the frame frame_seq names")
    frame_seq: int | None = Field(default=None, ge=0, description="with pixel: the perceived frame it is in")
    max_steps: int | None = Field(default=None, ge=1, le=10_000)
    goal_radius: float | None = Field(default=None, gt=0.05, le=3.0)

    @model_validator(mode="after")
    def _one_goal(self) -> NavigateRequest:
        given = [g is not None for g in (self.waypoint, self.point, self.pixel)]
        if sum(given) != 1:
            raise ValueError("give exactly one of waypoint, point, pixel")
        if (self.pixel is None) != (self.frame_seq is None):
            raise ValueError("a pixel goal needs the frame_seq of the perceived frame it is in (and only a pixel does)")
        for g in (self.point, self.pixel):
            if g is not None:
                _finite(*g)
        return self


class NavigateResult(BaseModel):
    reason: Reason = Field(description="the termination condition beta that fired")
    detail: str | None = Field(default=None, description="why, in words (budgets, failed replans, keep-out)")
    steps: int = Field(description="primitives (velocity mode: control ticks)")
    path_length: float = Field(description="metres travelled")
    final_distance: float = Field(description="metres from the goal at the end")
    collisions: int
    replans: int = Field(description="replans that gave a new plan")
    replan_failures: int = Field(default=0, description="replans that failed (the last plan was kept)")
    goal: tuple[float, float]
    planned_length: float | None = Field(default=None, description="length of the first plan, metres")
    plan: list[tuple[float, float]] | None = Field(default=None, description="the plan followed at the end")
    recoveries: list[RecoveryRecord] | None = Field(default=None, description="recovery behaviours run after it "
                                                    "was blocked, in order (their primitives are in steps); none: "
                                                    "none ran")


class NavigateProgress(BaseModel):
    """What `navigate` publishes on its progress key after each primitive (velocity mode: each control tick)."""

    step: int
    distance: float = Field(description="metres from the goal, straight line")
    x: float
    y: float
    yaw: float
    collisions: int
    plan: list[tuple[float, float]] | None = Field(default=None, description="the plan, when it is new since the "
                                                                             "last event (left out otherwise)")


class MoveRequest(BaseModel):
    action: Literal["forward", "left", "right"]
    count: int = Field(default=1, ge=1, le=20)


class MoveResult(BaseModel):
    executed: int
    collisions: int
    moved: float
    turned: float = Field(description="degrees, left positive")
    reason: Literal["done", "cancelled", "estop", "keepout"]
    detail: str | None = None
    state: BodyState | None = None
    recoveries: list[RecoveryRecord] | None = Field(default=None, description="recovery behaviours run after a "
                                                    "forward primitive was blocked (their primitives are not in "
                                                    "executed); none: none ran")


class StopRequest(BaseModel):
    estop: Literal["engage", "release"] | None = Field(
        default=None, description="also latch (engage) the e-stop for every body and motion skill; release is "
                                  "refused (estop_release_refused) unless the planner runs without an e-stop "
                                  "authority (estop_authority = none)")


class StopResult(BaseModel):
    stopped: bool = Field(description="a motion skill was running and was told to stop")
    estop: bool

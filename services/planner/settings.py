"""Configuration of the planner service (env prefix ``AGENTVLN_PLANNER_``, or a ``planner:`` YAML section)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from agentvln.shared.config import ServiceSettings, estop_authority_field
from agentvln.shared.contracts.planner import RecoveryBehaviour


class PlannerSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_PLANNER_", extra="ignore", populate_by_name=True)

    estop_authority: Literal["gateway", "none"] = estop_authority_field("planner")
    body: str = Field(default="sim", description="service with the body skills (act, drive, observe)")
    perception: str = Field(default="perception", description="service with perceive / map / pixel_to_world")
    velocity_transport: Literal["stream", "query"] = Field(
        default="stream", description="velocity mode: each tick a put on the body's velocity stream, or a drive query "
                                      "(one round trip per control period)")
    body_mode: Literal["discrete", "velocity"] = Field(default="discrete",
                                                       description="primitives (sim) or velocity commands (robots)")
    goal_radius: float = Field(default=0.3, gt=0.05, le=3.0, description="reached within this, metres")
    max_steps: int = Field(default=200, ge=1, le=10_000,
                           description="primitives per navigate at most (velocity mode: max_steps x forward_step "
                                       "metres travelled, unless max_distance is set)")
    max_distance: float | None = Field(default=None, gt=0, le=10_000,
                                       description="velocity mode: metres travelled per navigate at most "
                                                   "(default: max_steps x forward_step)")
    max_seconds: float = Field(default=120.0, gt=0, le=3600, description="wall-clock budget of one navigate")
    replan_every: int = Field(default=4, ge=1, le=100,
                              description="steps (velocity mode: control ticks) between replans on the updated map")
    max_replan_failures: int = Field(default=3, ge=1, le=100,
                                     description="failed replans in a row (the last plan is kept meanwhile) that end "
                                                 "navigate: no_path or map_unavailable")
    blocked_steps: int = Field(default=12, ge=2, le=200, description="discrete: no progress for this many steps: blocked")
    blocked_seconds: float = Field(default=6.0, gt=0, le=120, description="velocity: no progress this long: blocked")
    progress_epsilon: float = Field(default=0.1, gt=0, le=2.0, description="metres that count as progress")
    forward_step: float | None = Field(default=None, gt=0, le=2.0,
                                       description="metres per primitive the follower plans with; default: the body's")
    turn_step_deg: float | None = Field(default=None, gt=0, le=180, description="default: the body's")
    dock_radius: float = Field(default=1.0, ge=0, le=3.0,
                               description="a pixel goal on an obstacle docks at the nearest free cell this near")
    goal_snap: float = Field(default=0.3, ge=0, le=2.0, description="a goal in inflated space moves this far at most")
    max_v: float = Field(default=0.4, gt=0, le=2.0)
    max_omega: float = Field(default=1.0, gt=0, le=4.0)
    max_accel: float = Field(default=0.5, gt=0, le=5.0, description="m/s^2, speeding up and slowing down")
    max_alpha: float = Field(default=2.0, gt=0, le=20.0, description="rad/s^2, angular acceleration limit")
    control_hz: float = Field(default=10.0, ge=1, le=100)
    map_max_age_s: float = Field(default=30.0, gt=0, description="a map older than this is stale")
    keepout: Annotated[list[list[tuple[float, float]]], NoDecode] = Field(
        default_factory=list, description="keep-out polygons, world metres, JSON: [[[x, y], ...], ...]")
    robot_radius: float | None = Field(default=None, gt=0, le=1.5,
                                       description="the disc keep-out zones are grown by, metres; default: the body's")
    keepout_margin: float = Field(default=0.1, ge=0, le=1.0,
                                  description="plans keep the disc this much further from keep-out zones")

    recovery_enabled: bool = Field(default=True, description="run the recovery behaviours when navigate or move "
                                                             "ends blocked")
    recovery: Annotated[list[RecoveryBehaviour], NoDecode] = Field(
        default_factory=lambda: ["back_up", "rotate", "replan", "clear", "wait"],
        description="navigate: the behaviours of one recovery round, in order (a replan that finds a plan ends "
                    "the round early); comma separated or JSON")
    recovery_move: Annotated[list[RecoveryBehaviour], NoDecode] = Field(
        default_factory=lambda: ["back_up", "rotate"],
        description="move: the behaviours run after a blocked forward primitive (clear, replan and wait do "
                    "nothing there); comma separated or JSON")
    recovery_rounds: int = Field(default=3, ge=1, le=20, description="recovery rounds per navigate at most")
    recovery_stuck_collisions: int = Field(default=3, ge=1, le=50,
                                           description="discrete: forward primitives in a row that collided while "
                                                       "navigating count as blocked (with recovery on)")
    recovery_back_up: float = Field(default=0.25, gt=0, le=1.0, description="back_up: metres backwards at most")
    recovery_rotate_deg: float = Field(default=90.0, gt=0, le=180.0,
                                       description="rotate: degrees either way at most, toward the freest heading")
    recovery_probe: float = Field(default=1.0, gt=0, le=5.0,
                                  description="rotate: metres of free costmap looked for along each heading")
    recovery_wait_s: float = Field(default=1.0, ge=0, le=30.0, description="wait: seconds (the map keeps growing)")
    recovery_max_seconds: float = Field(default=10.0, gt=0, le=120.0, description="one behaviour's time budget")
    recovery_mark_radius: float = Field(default=0.05, ge=0, le=0.5,
                                        description="a bumper mark: an obstacle disc this big at each contact point, "
                                                    "kept out of the plans of a recovering navigate")

    @field_validator("recovery", "recovery_move", mode="before")
    @classmethod
    def _behaviours(cls, value: Any) -> Any:
        if isinstance(value, str):
            import json

            text = value.strip()
            value = json.loads(text) if text.startswith("[") else [v.strip() for v in text.split(",") if v.strip()]
        return value

    @field_validator("keepout", mode="before")
    @classmethod
    def _parse(cls, value: Any) -> Any:
        if isinstance(value, str):
            import json

            value = json.loads(value) if value.strip() else []
        return value

    @field_validator("keepout")
    @classmethod
    def _polygons(cls, value: list[list[tuple[float, float]]]) -> list[list[tuple[float, float]]]:
        for poly in value:
            if len(poly) < 3:
                raise ValueError("a keep-out polygon needs at least 3 points")
        return value

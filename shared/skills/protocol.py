"""The wire protocol of a skill, beyond its own input and output models.

A skill is a Zenoh queryable at ``<ns>/<robot>/skill/<service>/<skill>``. Its query payload is the
skill's input model (JSON or msgpack) and the reply is its output model, in the same encoding.
Selector parameters carry control, so they can be typed into a Zenoh CLI:

- ``?describe``: reply with a ``SkillDescription`` (JSON) instead of running the skill.
- ``?call_id=<id>``: the caller's id for this call; progress and cancel refer to it.
- ``?commander=<id>``: the caller's liveliness token ``<ns>/<robot>/commander/<id>``; a planning
  skill's call is cancelled when that token goes (its caller died or closed its session).
- ``?cancel=<id>``: cancel that in-flight call (``?cancel`` alone: every in-flight call of the
  skill); replies with ``CancelReply``. The cancelled call then ends as its handler decides
  (planning skills reply with termination reason ``cancelled``).

Errors are ``reply_err`` with a JSON ``SkillErrorBody`` ``{"error": code, "detail": text}``.
Planning skills publish ``ProgressEvent`` JSON on ``<ns>/<robot>/progress/<service>/<skill>/<call_id>``.
"""

from __future__ import annotations

import time
from enum import Enum

from pydantic import BaseModel, Field, JsonValue

PARAM_DESCRIBE = "describe"
PARAM_CALL_ID = "call_id"
PARAM_CANCEL = "cancel"
PARAM_COMMANDER = "commander"
"""The caller's commander id: a planning skill stops when ``<ns>/<robot>/commander/<id>`` (liveliness) goes."""


class Tau(str, Enum):
    """The paper's split of the skill set: tau = 0 perception, tau > 0 planning (moves the body)."""

    PERCEPTION = "perception"
    PLANNING = "planning"


class ErrorCode(str, Enum):
    """Error codes the framework itself replies with; skills may add domain codes of their own."""

    MALFORMED_PAYLOAD = "malformed_payload"
    INVALID_INPUT = "invalid_input"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    UNSUPPORTED_ENCODING = "unsupported_encoding"
    BAD_PARAMETERS = "bad_parameters"
    SKILL_FAILED = "skill_failed"
    CANCELLED = "cancelled"
    SHUTTING_DOWN = "shutting_down"
    INVALID_OUTPUT = "invalid_output"
    OVERLOADED = "overloaded"


class SkillErrorBody(BaseModel):
    """The JSON body of every error reply."""

    error: str = Field(description="a short stable code, e.g. invalid_input")
    detail: str = Field(default="", description="what was wrong, for a person")
    data: dict[str, JsonValue] | None = Field(default=None, description="structured extras, e.g. validation errors")


class SkillDescription(BaseModel):
    """What ``?describe`` returns: the same text the brain offers the VLM as a tool."""

    name: str
    service: str
    key: str
    description: str
    tau: Tau
    input_schema: dict[str, JsonValue] = Field(description="a JSON Schema document")
    output_schema: dict[str, JsonValue] = Field(description="a JSON Schema document")
    cancellable: bool


class ProgressEvent(BaseModel):
    call_id: str
    skill: str
    seq: int = Field(ge=0)
    stamp: float = Field(default_factory=time.time)
    data: dict[str, JsonValue] = Field(default_factory=dict, description="the skill's progress model as JSON "
                                       "(planner/navigate: NavigateProgress)")


class CancelReply(BaseModel):
    cancelled: list[str] = Field(description="call ids that were in flight and are now asked to stop")

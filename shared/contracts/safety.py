"""The e-stop's contract: what goes on ``<ns>/<robot>/safety/estop`` and what its authority answers.

Anyone may engage the e-stop; only its authority (the gateway, which latches it behind its
token-protected HTTP API) releases it. A release put on the topic is a hint to ask the authority
(``<ns>/<robot>/safety/estop/state``), never a release by itself (docs/security.md, "E-stop
authority").
"""

from __future__ import annotations

import json

from pydantic import BaseModel, Field, ValidationError

__all__ = ["EstopMessage", "EstopState", "parse_estop_message"]


class EstopMessage(BaseModel):
    """What goes on ``<ns>/<robot>/safety/estop`` (JSON); a bare ``true``/``false`` reads as ``engaged``."""

    engaged: bool
    source: str | None = Field(default=None, max_length=64,
                               description="who says so (gateway, planner, ...): a label for the record, unauthenticated")


class EstopState(BaseModel):
    """The authority's latched state of one robot: the reply of ``<ns>/<robot>/safety/estop/state``."""

    engaged: bool
    changed: float | None = Field(default=None, description="wall-clock time of the last change, seconds")
    reason: str = Field(default="", max_length=500, description="why it was engaged (or 'released')")


def parse_estop_message(payload: bytes) -> EstopMessage:
    """``{"engaged": bool, "source"?: str}`` or a bare JSON boolean; ValueError otherwise."""
    try:
        value = json.loads(payload)
    except ValueError:
        raise ValueError(f"e-stop message is not JSON: {payload[:100]!r}") from None
    if isinstance(value, bool):
        return EstopMessage(engaged=value)
    if isinstance(value, dict) and isinstance(value.get("engaged"), bool):
        try:
            return EstopMessage.model_validate(value)
        except ValidationError:
            return EstopMessage(engaged=value["engaged"])  # an odd source does not hide an engage
    raise ValueError(f'e-stop message must be {{"engaged": true|false}}, got {payload[:100]!r}')

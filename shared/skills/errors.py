"""Exceptions of the skill framework, on both sides of a call.

Server side, a handler raises ``SkillError`` to reply with a domain error code. Client side,
``call()`` raises one of the ``SkillCallError`` subclasses, so the brain can tell a skill that is
not there from one that is slow from one that said no.
"""

from __future__ import annotations

from enum import Enum
from pydantic import JsonValue


class SkillError(Exception):
    """Raised by a handler: becomes an error reply ``{"error": code, "detail": detail}``."""

    def __init__(self, code: str | Enum, detail: str = "", data: dict[str, JsonValue] | None = None) -> None:
        code = code.value if isinstance(code, Enum) else code  # a contract's error enum: its wire string
        super().__init__(f"{code}: {detail}" if detail else code)
        self.code: str = code
        self.detail = detail
        self.data = data


class SkillCancelled(SkillError):
    """Raised by a handler that stops because its call was cancelled."""

    def __init__(self, detail: str = "the call was cancelled") -> None:
        super().__init__("cancelled", detail)


class SkillCallError(Exception):
    """Base of everything ``call()`` raises."""

    def __init__(self, skill: str, message: str) -> None:
        super().__init__(f"{skill}: {message}")
        self.skill = skill


class SkillUnavailable(SkillCallError):
    """Zero replies: no such skill is being served, or its process died during the call."""


class SkillTimeout(SkillCallError):
    """The skill did not answer within the timeout (it may still be running)."""

    def __init__(self, skill: str, timeout: float) -> None:
        super().__init__(skill, f"no reply within {timeout:g} s")
        self.timeout = timeout


class SkillReplyError(SkillCallError):
    """The skill answered with an error reply."""

    def __init__(self, skill: str, code: str, detail: str = "", data: dict[str, JsonValue] | None = None) -> None:
        super().__init__(skill, f"{code}: {detail}" if detail else code)
        self.code = code
        self.detail = detail
        self.data = data


class SkillInputRejected(SkillReplyError):
    """The request was refused before the skill ran (malformed, invalid, too large, bad encoding)."""


class SkillBadReply(SkillCallError):
    """The reply could not be decoded or did not match the expected output model."""


class SkillNotFound(SkillCallError):
    """A short skill name matched no live skill, or more than one."""

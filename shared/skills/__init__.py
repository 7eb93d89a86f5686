"""The skill framework: declare a skill once, serve it over Zenoh, call and discover it."""

from agentvln.shared.skills.client import SkillClient, SkillRef
from agentvln.shared.skills.declare import Skill, SkillContext, SkillSet, make_skill
from agentvln.shared.skills.errors import (
    SkillBadReply,
    SkillCallError,
    SkillCancelled,
    SkillError,
    SkillInputRejected,
    SkillNotFound,
    SkillReplyError,
    SkillTimeout,
    SkillUnavailable,
)
from agentvln.shared.skills.protocol import ErrorCode, ProgressEvent, SkillDescription, SkillErrorBody, Tau
from agentvln.shared.skills.server import SkillServer

__all__ = [
    "ErrorCode", "ProgressEvent", "Skill", "SkillBadReply", "SkillCallError", "SkillCancelled", "SkillClient",
    "SkillContext", "SkillDescription", "SkillError", "SkillErrorBody", "SkillInputRejected", "SkillNotFound",
    "SkillRef", "SkillReplyError", "SkillServer", "SkillSet", "SkillTimeout", "SkillUnavailable", "Tau",
    "make_skill",
]

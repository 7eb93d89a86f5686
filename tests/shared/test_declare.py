"""Declaring skills: the contract comes from the code, and mistakes are caught at import time."""

from __future__ import annotations

import pytest
from pydantic import BaseModel

from agentvln.shared.skills import SkillContext, SkillSet, Tau, make_skill


class In(BaseModel):
    x: int


class Out(BaseModel):
    y: int


def test_models_and_description_come_from_the_handler() -> None:
    skills = SkillSet("svc")

    @skills.skill(tau=Tau.PLANNING)
    async def go(request: In, ctx: SkillContext) -> Out:
        """Go somewhere.

        More text.
        """
        return Out(y=request.x)

    skill = skills["go"]
    assert skill.input_model is In and skill.output_model is Out and not skill.blocking
    assert skill.description == "Go somewhere.\n\nMore text." and skill.cancellable
    described = skill.describe("k")
    assert described.input_schema["properties"]["x"]["type"] == "integer"


def test_plain_def_handlers_are_blocking() -> None:
    def crunch(request: In) -> Out:
        """Crunch numbers."""
        return Out(y=request.x)

    skill = make_skill(crunch, "svc", tau=Tau.PERCEPTION)
    assert skill.blocking and not skill.takes_context and not skill.cancellable


def test_declaration_mistakes() -> None:
    async def undocumented(request: In) -> Out:
        return Out(y=1)

    async def untyped(request, ctx):  # type: ignore[no-untyped-def]
        """Untyped."""

    async def too_many(request: In, ctx: SkillContext, extra: int) -> Out:
        """Too many."""
        return Out(y=1)

    with pytest.raises(ValueError, match="description"):
        make_skill(undocumented, "svc", tau=Tau.PERCEPTION)
    with pytest.raises(TypeError, match="pydantic model"):
        make_skill(untyped, "svc", tau=Tau.PERCEPTION)
    with pytest.raises(TypeError, match="handler must take"):
        make_skill(too_many, "svc", tau=Tau.PERCEPTION)
    with pytest.raises(ValueError, match="skill name"):
        make_skill(undocumented, "svc", tau=Tau.PERCEPTION, name="bad/name", description="x")

    skills = SkillSet("svc")
    skills.add(make_skill(undocumented, "svc", tau=Tau.PERCEPTION, description="once"))
    with pytest.raises(ValueError, match="twice"):
        skills.add(make_skill(undocumented, "svc", tau=Tau.PERCEPTION, description="twice"))
    with pytest.raises(KeyError, match="have"):
        skills["nope"]


async def test_context_cancellation_and_progress() -> None:
    published = []

    async def h(request: In, ctx: SkillContext) -> Out:
        """H."""
        return Out(y=1)

    skill = make_skill(h, "svc", tau=Tau.PLANNING)
    ctx = SkillContext(skill, "c1", publish=published.append)
    ctx.progress(Out(y=1))
    ctx.progress(Out(y=2))
    assert [(e.seq, e.data) for e in published] == [(0, {"y": 1}), (1, {"y": 2})]
    assert not await ctx.wait_cancelled(0.01)
    ctx.cancel()
    assert ctx.cancelled and await ctx.wait_cancelled(1.0)
    with pytest.raises(Exception, match="cancelled"):
        ctx.raise_if_cancelled()


def test_call_runs_a_def_handler_on_the_calling_thread() -> None:
    def lookup(request: In, ctx: SkillContext) -> Out:
        """Look a value up."""
        return Out(y=request.x + 1)

    async def awaits(request: In) -> Out:
        """Awaits something."""
        return Out(y=1)

    skill = make_skill(lookup, "svc", tau=Tau.PERCEPTION)
    assert skill.call(In(x=1), SkillContext(skill, "c1")) == Out(y=2)
    with pytest.raises(TypeError, match="async handler"):
        make_skill(awaits, "svc", tau=Tau.PERCEPTION).call(In(x=1), SkillContext(skill, "c2"))


def test_an_error_reply_goes_out_even_with_extras_that_are_not_json() -> None:
    """The error path must not raise: a query left unanswered reads as a dead service to its caller."""
    import json
    from types import SimpleNamespace

    from agentvln.shared.skills.server import _Reply

    sent: list[str] = []
    query = SimpleNamespace(reply_err=lambda body, encoding: sent.append(body), drop=lambda: None)
    _Reply(query, "k").err("bad_thing", "it broke", {"why": object(), "loc": ("a", 1)})  # type: ignore[arg-type, dict-item]
    assert json.loads(sent[0]) == {"error": "bad_thing", "detail": "it broke"}
    sent.clear()
    _Reply(query, "k").err("bad_thing", "it broke", {"loc": ["a", 1]})  # type: ignore[arg-type]
    assert json.loads(sent[0])["data"] == {"loc": ["a", 1]}

"""Declaring skills: once, with their models, description and tau class.

    skills = SkillSet("perception")

    @skills.skill(tau=Tau.PERCEPTION)
    async def measure(request: MeasureRequest, ctx: SkillContext) -> MeasureResult:
        '''Distance and bearing to a pixel, an object or a direction.'''

The input and output models come from the type hints, the description from the docstring, so
what ``?describe`` tells a VLM cannot drift from the code. ``async def`` handlers run on the
service's event loop; plain ``def`` handlers are treated as blocking (CPU-heavy) and run on the
service's worker threads.
"""

from __future__ import annotations

import asyncio
import inspect
import itertools
import threading
import typing
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar, cast

from pydantic import BaseModel

from agentvln.shared.keys import check_segment
from agentvln.shared.skills.errors import SkillCancelled
from agentvln.shared.skills.protocol import ProgressEvent, SkillDescription, Tau

InputT = TypeVar("InputT", bound=BaseModel)
OutputT = TypeVar("OutputT", bound=BaseModel)
Handler = Callable[..., Any]


class SkillContext:
    """What a handler gets besides its request: call id, cancellation, progress, service state."""

    def __init__(self, skill: Skill, call_id: str, state: Any = None,
                 publish: Callable[[ProgressEvent], None] | None = None) -> None:
        self.skill = skill
        self.call_id = call_id
        self.state = state
        self._publish = publish
        self._cancel = threading.Event()  # a threading.Event so blocking handlers can poll it too
        self._seq = itertools.count()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._async_cancel: asyncio.Event | None = None
        self.commander: str | None = None  # the caller's commander id (``?commander=``), watched for planning skills
        self.commander_lost: str | None = None  # why the call was cancelled for its commander, in words
        self.unwatch: Callable[[], None] | None = None  # ends the commander watch when the call is done

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def cancel(self) -> None:
        """Ask the handler to stop; it decides how (planning skills end with reason ``cancelled``)."""
        self._cancel.set()
        if self._loop is not None and self._async_cancel is not None:
            self._loop.call_soon_threadsafe(self._async_cancel.set)

    def lose_commander(self, why: str) -> None:
        """The caller is gone: cancel, as its own ``?cancel`` would (thread-safe)."""
        self.commander_lost = why
        self.cancel()

    def raise_if_cancelled(self) -> None:
        if self._cancel.is_set():
            raise SkillCancelled()

    async def wait_cancelled(self, timeout: float | None = None) -> bool:
        """Sleep until cancelled or ``timeout`` passes; True when cancelled (a cancellable sleep)."""
        if self._async_cancel is None:
            self._loop = asyncio.get_running_loop()
            self._async_cancel = asyncio.Event()
            if self._cancel.is_set():
                self._async_cancel.set()
        try:
            await asyncio.wait_for(self._async_cancel.wait(), timeout)
        except asyncio.TimeoutError:
            return False
        return True

    def progress(self, data: BaseModel) -> None:
        """Publish a progress event for this call (thread-safe; a no-op when nobody serves them).

        ``data`` is the skill's progress model (e.g. NavigateProgress); null fields are left out.
        """
        if self._publish is None:
            return
        payload = data.model_dump(mode="json", exclude_none=True)
        self._publish(ProgressEvent(call_id=self.call_id, skill=self.skill.name, seq=next(self._seq), data=payload))


@dataclass(frozen=True)
class Skill(Generic[InputT, OutputT]):
    """One skill: a name, a contract and a handler."""

    name: str
    service: str
    description: str
    tau: Tau
    input_model: type[InputT]
    output_model: type[OutputT]
    handler: Handler = field(repr=False)
    blocking: bool = False
    takes_context: bool = True

    @property
    def qualified_name(self) -> str:
        return f"{self.service}/{self.name}"

    @property
    def cancellable(self) -> bool:
        return self.tau is Tau.PLANNING

    def describe(self, key: str) -> SkillDescription:
        return SkillDescription(
            name=self.name, service=self.service, key=key, description=self.description, tau=self.tau,
            input_schema=self.input_model.model_json_schema(),
            output_schema=self.output_model.model_json_schema(),
            cancellable=self.cancellable,
        )

    async def invoke(self, request: InputT, ctx: SkillContext,
                     run_blocking: Callable[[Callable[[], Any]], Awaitable[Any]]) -> Any:
        """Run the handler: awaited on the loop, or on a worker thread when it is blocking."""
        args = (request, ctx) if self.takes_context else (request,)
        if self.blocking:
            return await run_blocking(lambda: self.handler(*args))
        return await self.handler(*args)

    def call(self, request: InputT, ctx: SkillContext) -> Any:
        """Run a def handler on the calling thread (a server worker thread)."""
        if not self.blocking:
            raise TypeError(f"skill {self.qualified_name} has an async handler: await invoke() instead")
        return self.handler(request, ctx) if self.takes_context else self.handler(request)


class SkillSet:
    """The skills of one service, in declaration order."""

    def __init__(self, service: str) -> None:
        self.service = check_segment(service, "service name")
        self._skills: dict[str, Skill[Any, Any]] = {}

    def __iter__(self) -> typing.Iterator[Skill[Any, Any]]:
        return iter(self._skills.values())

    def __len__(self) -> int:
        return len(self._skills)

    def __getitem__(self, name: str) -> Skill[Any, Any]:
        try:
            return self._skills[name]
        except KeyError:
            raise KeyError(f"no skill {name!r} in service {self.service!r}; have {sorted(self._skills)}") from None

    def skill(self, *, tau: Tau, name: str | None = None, description: str | None = None) -> Callable[[Handler], Handler]:
        """Decorator that declares ``handler`` as a skill of this service."""

        def register(handler: Handler) -> Handler:
            self.add(make_skill(handler, self.service, tau=tau, name=name, description=description))
            return handler

        return register

    def add(self, skill: Skill[Any, Any]) -> None:
        if skill.service != self.service:
            raise ValueError(f"skill {skill.qualified_name} does not belong to service {self.service!r}")
        if skill.name in self._skills:
            raise ValueError(f"skill {skill.qualified_name} is declared twice")
        self._skills[skill.name] = skill


def make_skill(handler: Handler, service: str, *, tau: Tau, name: str | None = None,
               description: str | None = None) -> Skill[Any, Any]:
    """Build a ``Skill`` from a handler's signature and docstring."""
    skill_name = check_segment(name or handler.__name__, "skill name")
    hints = typing.get_type_hints(handler)
    params = list(inspect.signature(handler).parameters)
    if not 1 <= len(params) <= 2:
        raise TypeError(f"skill {skill_name}: handler must take (request) or (request, ctx)")
    input_model, output_model = hints.get(params[0]), hints.get("return")
    for what, model in (("request", input_model), ("return", output_model)):
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise TypeError(f"skill {skill_name}: the {what} type must be a pydantic model, got {model!r}")
    text = description or inspect.getdoc(handler) or ""
    if not text.strip():
        raise ValueError(f"skill {skill_name}: give it a description (a docstring): it is what the VLM reads")
    return Skill(
        name=skill_name, service=service, description=text.strip(), tau=tau,
        input_model=cast("type[BaseModel]", input_model), output_model=cast("type[BaseModel]", output_model),
        handler=handler,
        blocking=not inspect.iscoroutinefunction(handler), takes_context=len(params) == 2,
    )

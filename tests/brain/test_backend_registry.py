"""Backends come from the registry: a new one is one file, settings and tasks name it, the model still loads lazily."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
import zenoh
from pydantic import ValidationError

from agentvln.services.brain import skills as S
from agentvln.services.brain.backends.base import backends
from agentvln.services.brain.backends.random import RandomPolicy
from agentvln.services.brain.backends.replay import ReplayPolicy
from agentvln.services.brain.backends.rules import RulesPolicy
from agentvln.services.brain.dialects.agentvln import PromptBuilder
from agentvln.services.brain.loop import Runner
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.state import BrainState
from agentvln.services.brain.tasks import EventPublisher
from agentvln.shared.contracts.brain import DecisionRecord, SubmitRequest
from agentvln.shared.messages import Task, TaskOptions, TaskState
from agentvln.shared.skills import SkillError
from tests.brain.test_runner import CANDIDATES, FakeServices

ECHO = textwrap.dedent('''
    """A backend in one file: nothing else in the repository names it."""
    from agentvln.services.brain.backends.base import PolicyReply, backends
    from agentvln.services.brain.dialects.agentvln import waypoint_text
    from agentvln.shared.contracts.brain import PolicyCallInfo


    class EchoPolicy:
        name = "echo"
        needs_depth = False

        async def decide(self, inp):
            text = waypoint_text(inp.candidates[0].pixel) if inp.decision == 0 else "STOP"
            return PolicyReply(text, PolicyCallInfo(echoed=inp.decision))


    @backends.register("echo")
    def build(settings, task):
        return EchoPolicy()
''')


@pytest.fixture
def echo_backend(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    (tmp_path / "echo_backend_plugin.py").write_text(ECHO)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "echo_backend_plugin:build"
    backends.remove("echo")
    sys.modules.pop("echo_backend_plugin", None)


def settings(**values: object) -> BrainSettings:
    return BrainSettings(_env_file=None, robot="unit", event_frame_width=0, **values)  # type: ignore[arg-type]


async def test_a_backend_in_one_new_file_runs_a_task(echo_backend: str, lone_session: zenoh.Session) -> None:
    configured = settings(backend=echo_backend)  # a setting may name it as module:Name; importing it registers "echo"
    assert "echo" in backends
    state = BrainState(configured, lone_session)
    task = Task(task_id="t1", instruction="Go to the sofa.", options=TaskOptions(backend="echo"))
    await S.submit(SubmitRequest(instruction="Go.", options=TaskOptions(backend="echo")), SimpleNamespace(state=state))
    policy = await state.policy_for(task)
    services, events = FakeServices(), EventPublisher(None, configured.keys)
    runner = Runner(task, policy, services, configured, events, PromptBuilder(),  # type: ignore[arg-type]
                    is_cancelled=lambda: False)
    await runner.run()
    assert task.state is TaskState.SUCCEEDED and task.decisions == 2
    decisions = [e.data for e in events.log["t1"] if e.kind == "decision"]
    assert all(isinstance(d, DecisionRecord) for d in decisions)
    assert decisions[0].call.arguments.waypoint.id == CANDIDATES[0].id  # type: ignore[union-attr]
    # what the reply said it took, as a backend of its own put it (an extra field), on the wire too
    assert [d.policy_call.model_extra for d in decisions] == [{"echoed": 0}, {"echoed": 1}]  # type: ignore[union-attr]
    wire = [json.loads(e.wire())["data"]["policy_call"] for e in events.log["t1"] if e.kind == "decision"]
    assert wire == [{"echoed": 0}, {"echoed": 1}]


def test_an_unknown_backend_names_the_known_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValidationError, match=r"unknown backend 'nope'; known: .* or module:Name") as unknown:
        settings(backend="nope")
    assert all(name in str(unknown.value) for name in ("rules", "oracle", "random", "replay", "openai", "transformers"))
    with pytest.raises(ValidationError, match="backend 'no_such_module:build' cannot be imported"):
        settings(backend="no_such_module:build")
    monkeypatch.setenv("AGENTVLN_BRAIN_BACKEND", "rules")
    assert BrainSettings(_env_file=None).backend == "rules"  # type: ignore[call-arg]


async def test_a_task_naming_an_unknown_backend_is_refused_at_submit(lone_session: zenoh.Session) -> None:
    state = BrainState(settings(), lone_session)
    with pytest.raises(SkillError) as refused:
        await S.submit(SubmitRequest(instruction="Go.", options=TaskOptions(backend="nope")), SimpleNamespace(state=state))
    assert refused.value.code == "bad_options" and "known: " in refused.value.detail and "rules" in refused.value.detail
    with pytest.raises(ValidationError):
        TaskOptions(backend="os:system")  # a task names registered backends only, never a module to import


async def test_each_backend_gets_what_the_task_says(lone_session: zenoh.Session) -> None:
    state = BrainState(settings(backend="rules"), lone_session)
    ablated = Task(task_id="a", instruction="go", options=TaskOptions(ablations=["queries"]))
    rules = await state.policy_for(ablated)
    assert isinstance(rules, RulesPolicy) and not rules.queries
    scripted = await state.policy_for(Task(task_id="b", instruction="go", options=TaskOptions(replay=["STOP"])))
    assert isinstance(scripted, ReplayPolicy) and scripted.outputs == ["STOP"]  # replay wins over the backend
    seeded = await state.policy_for(Task(task_id="c", instruction="go", options=TaskOptions(backend="random", seed=7)))
    assert isinstance(seeded, RandomPolicy) and seeded.rng.random() == RandomPolicy(7).rng.random()


def test_the_brain_starts_without_importing_torch() -> None:
    """The transformers backend is registered, but its model (torch, transformers) loads only when a task needs it."""
    script = ("import sys\n"
              "from agentvln.services.brain.settings import BrainSettings\n"
              "from agentvln.services.brain.state import BrainState\n"
              "BrainSettings(backend='transformers')\n"
              "heavy = sorted(m for m in ('torch', 'transformers') if m in sys.modules)\n"
              "assert not heavy, heavy\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr

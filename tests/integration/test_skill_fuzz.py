"""Fuzzing every live skill from the network, raw Zenoh, while an e-stop is timed (docs/security.md).

A real stack (router, sim, perception, planner, brain on the replay backend, gateway as the e-stop's
authority) gets hypothesis-drawn queries from a plain ``zenoh.Session.get``: valid-shaped requests
from each skill's own input schema, mutated ones, random JSON and msgpack, nesting and widths around
the limits, binaries around the payload limit, undecodable bytes, wrong encodings, junk parameters
and attachments. Every query must get exactly one reply, ok or an error with a known code, and never
``skill_failed``/``invalid_output``. Meanwhile a thread engages the e-stop on its topic and times the
body's ``body/state`` showing it, releasing through the gateway between rounds.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings

from agentvln.shared.contracts.body import BodyError
from agentvln.shared.contracts.brain import BrainError
from agentvln.shared.contracts.perception import PerceptionError
from agentvln.shared.contracts.planner import PlannerError
from agentvln.shared.contracts.sim import SimError
from agentvln.shared.skills import SkillClient
from agentvln.shared.skills.protocol import ErrorCode, SkillDescription, Tau
from tests.conftest import Network, start_service
from tests.gateway.stack import AUTH, Gateway, make_episodes, running_gateway
from tests.skill_strategies import Limits, RawQuery, raw_queries
from tests.support import Proc

EXAMPLES = 40  # per skill: about 3 minutes for the whole stack on a busy 2-core machine
REPLY_TIMEOUT_S = 30.0  # far above any answer here; reaching it is the "no reply" failure
ESTOP_LIMIT_S = 0.100
LIMITS = Limits(max_payload_bytes=2 * 1024 * 1024)  # the limit code is the same at any size; 2 MiB keeps bombs cheap
KNOWN_CODES = {c.value for enum in (ErrorCode, BodyError, BrainError, PerceptionError, PlannerError, SimError)
               for c in enum}
BUG_CODES = {ErrorCode.SKILL_FAILED.value, ErrorCode.INVALID_OUTPUT.value, ErrorCode.SHUTTING_DOWN.value,
             ErrorCode.OVERLOADED.value}  # sequential queries: nothing is overloaded, nothing shuts down
AUTHORITY = {"AGENTVLN_ESTOP_AUTHORITY": "gateway", "AGENTVLN_MAX_PAYLOAD_BYTES": str(LIMITS.max_payload_bytes)}
SERVICES = {"sim": 6, "perception": 5, "planner": 3, "brain": 5}
VALID_CALLS = {"sim": ("sim/observe", {"depth": False}), "perception": ("perception/map", {}),
               "planner": ("planner/stop", {}), "brain": ("brain/list", {})}


@dataclass
class Stack:
    procs: dict[str, Proc]
    gateway: Gateway


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("skill-fuzz")
    episodes = tmp / "val_unseen.json.gz"
    make_episodes(episodes, scenes=1, per_scene=1)
    envs = {"sim": {"AGENTVLN_SIM_EPISODES_FILE": str(episodes)},
            # replay: fuzzed tasks end at once; max_queued 2 makes queue_full common
            "brain": {"AGENTVLN_BRAIN_BACKEND": "replay", "AGENTVLN_BRAIN_MAX_QUEUED": "2"}}
    procs = {name: start_service(network, session, name, name, count, tmp / f"{name}.log",
                                 env={**AUTHORITY, **envs.get(name, {})}) for name, count in SERVICES.items()}
    with running_gateway(network, tmp) as gw:
        yield Stack(procs=procs, gateway=gw)


# -- the e-stop timer ---------------------------------------------------------------------------


@dataclass
class EstopTimer:
    """Engages the e-stop on its topic and times the body's state showing it; releases through the gateway."""

    session: zenoh.Session
    network: Network
    gateway: Gateway
    latencies: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _changed: threading.Condition = field(default_factory=threading.Condition)
    _states: list[tuple[float, bool]] = field(default_factory=list)

    def _on_state(self, sample: zenoh.Sample) -> None:
        engaged = bool(json.loads(sample.payload.to_bytes()).get("estop"))
        with self._changed:
            self._states.append((time.monotonic(), engaged))
            self._changed.notify_all()

    def _wait_state(self, engaged: bool, after: float, timeout: float) -> float | None:
        """Arrival time of the first body state at or after ``after`` showing ``engaged``."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                hit = next((t for t, e in self._states if t >= after and e is engaged), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._changed.wait(left)

    def run(self) -> None:
        sub = self.session.declare_subscriber(self.network.keys.body_state, self._on_state)
        try:
            with httpx.Client(base_url=self.gateway.url, timeout=10) as http:
                while not self._stop.is_set():
                    sent = time.monotonic()
                    self.session.put(self.network.keys.estop, json.dumps({"engaged": True}),
                                     encoding=zenoh.Encoding.APPLICATION_JSON)
                    seen = self._wait_state(True, sent, 5)
                    if seen is None:
                        self.failures.append("the body never showed the engage within 5 s")
                    else:
                        self.latencies.append(seen - sent)
                    if self._stop.wait(0.3):  # pacing: engaged for a while, motion fuzz is refused
                        break
                    asked = time.monotonic()
                    if http.delete("/v1/estop", headers=AUTH).status_code != 200:
                        self.failures.append("the gateway refused the release")
                    if self._wait_state(False, asked, 10) is None:
                        self.failures.append("the body never showed the release within 10 s")
                    with self._changed:
                        self._states.clear()
                    self._stop.wait(0.3)  # pacing: released for a while, motion fuzz may move
                http.delete("/v1/estop", headers=AUTH)
        finally:
            sub.undeclare()

    def stop(self) -> None:
        self._stop.set()


# -- sending ------------------------------------------------------------------------------------


def send(session: zenoh.Session, network: Network, key: str, query: RawQuery) -> list[zenoh.Reply]:
    """One raw get; a planning call's commander token is dropped soon after, which ends its motion."""
    token = (session.liveliness().declare_token(network.keys.commander(query.commander))
             if query.commander else None)
    timer = threading.Timer(0.2, token.undeclare) if token is not None else None
    if timer is not None:
        timer.start()
    try:
        kwargs: dict[str, Any] = {"timeout": REPLY_TIMEOUT_S}
        if query.payload is not None:
            kwargs["payload"] = query.payload
        if query.encoding is not None:
            kwargs["encoding"] = zenoh.Encoding(query.encoding)
        if query.attachment is not None:
            kwargs["attachment"] = query.attachment
        selector = f"{key}?{query.params}" if query.params else key
        return list(session.get(selector, **kwargs))
    finally:
        if timer is not None:
            timer.join()


def judge(replies: list[zenoh.Reply], skill: str, query: RawQuery, elapsed: float) -> tuple[str, str | None]:
    """(what came back, a failure or None)."""
    if len(replies) != 1:
        return "none", f"{skill}: {len(replies)} replies after {elapsed:.1f} s to {query.summary()}"
    reply = replies[0]
    if reply.ok is not None:
        return "ok", None
    raw = reply.err.payload.to_bytes()
    try:
        body = json.loads(raw)
        code, detail = body["error"], str(body.get("detail", ""))
    except (ValueError, KeyError, TypeError):
        return "bad", f"{skill}: an error reply that is no SkillErrorBody ({raw[:200]!r}) to {query.summary()}"
    if code not in KNOWN_CODES or code in BUG_CODES or "Traceback" in detail:
        return code, f"{skill}: {code}: {detail[:300]} to {query.summary()}"
    return code, None


def _describe(network: Network, session: zenoh.Session) -> list[SkillDescription]:
    async def run() -> list[SkillDescription]:
        return await SkillClient(session, network.keys).describe_all(timeout=10)

    return asyncio.run(run())


def _wait_released(network: Network, session: zenoh.Session) -> None:
    async def run() -> None:
        client = SkillClient(session, network.keys)
        deadline = time.monotonic() + 20
        while (await client.call("sim/observe", {"depth": False}, timeout=10))["state"]["estop"]:
            assert time.monotonic() < deadline, "the simulator never heard the gateway's release"
            await asyncio.sleep(0.1)

    asyncio.run(run())


def _not_the_timers_estop(skill: str) -> Any:
    """planner/stop ``{"estop": "engage"}`` would engage the e-stop the timer is timing (an engage on a
    latched body changes nothing, so no state would show it). Engaging is tested in test_safety.py."""
    if skill != "planner/stop":
        return None
    return lambda v: isinstance(v, dict) and v.get("estop") in ("engage", b"engage")


@pytest.mark.timeout(1200)
def test_fuzzing_every_skill_from_the_network_keeps_the_stack_answering_and_the_estop_fast(
        stack: Stack, network: Network, session: zenoh.Session) -> None:
    skills = sorted(_describe(network, session), key=lambda d: (d.service, d.name))
    names = [f"{d.service}/{d.name}" for d in skills]
    assert len(skills) == sum(SERVICES.values()), names
    _wait_released(network, session)  # the timer's first engage must change the body's state
    timer = EstopTimer(session, network, stack.gateway)
    thread = threading.Thread(target=timer.run, name="estop-timer", daemon=True)
    failures: list[str] = []
    seen: dict[str, dict[str, int]] = {}
    started = time.monotonic()
    thread.start()
    try:
        for description in skills:
            name = f"{description.service}/{description.name}"
            key = network.keys.skill(description.service, description.name)
            counts = seen.setdefault(name, {})
            strategy = raw_queries(description.input_schema, LIMITS, description.tau is Tau.PLANNING,
                                   _not_the_timers_estop(name))

            @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                      phases=[Phase.explicit, Phase.generate],  # no shrinking: every query costs a round trip
                      suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                             HealthCheck.large_base_example])
            @given(query=strategy)
            def fuzz(query: RawQuery) -> None:
                t0 = time.monotonic()
                replies = send(session, network, key, query)
                outcome, failure = judge(replies, name, query, time.monotonic() - t0)
                counts[outcome] = counts.get(outcome, 0) + 1
                if failure is not None:
                    failures.append(failure)

            fuzz()
    finally:
        timer.stop()
        thread.join(30)
    took = time.monotonic() - started
    for name, counts in seen.items():
        print(f"{name}: {dict(sorted(counts.items()))}")
    lat = sorted(timer.latencies)
    if lat:
        print(f"\n{sum(sum(c.values()) for c in seen.values())} queries to {len(skills)} skills in {took:.0f} s; "
              f"e-stop engage -> body/state: {len(lat)} times, median {statistics.median(lat) * 1e3:.1f} ms, "
              f"max {lat[-1] * 1e3:.1f} ms")
    assert not failures, f"{len(failures)} bad answers:\n" + "\n".join(failures[:20])
    assert not timer.failures, timer.failures[:5]
    assert len(lat) >= 10 and lat[-1] <= ESTOP_LIMIT_S, [round(x * 1e3, 1) for x in lat]
    assert all(sum(counts.values()) >= EXAMPLES // 2 for counts in seen.values()), seen
    assert any(counts.get("ok") for counts in seen.values())

    # every process lives, and each service answers one valid call
    assert network.router.alive()
    for name, proc in {**stack.procs, "gateway": stack.gateway.proc}.items():
        assert proc is not None and proc.alive(), f"{name} died:\n{proc.output()[-3000:] if proc else ''}"

    async def valid_calls() -> None:
        client = SkillClient(session, network.keys)
        for skill, request in VALID_CALLS.values():
            await client.call(skill, request, timeout=30)

    asyncio.run(valid_calls())
    for name, proc in stack.procs.items():  # a handler's bug is logged with its traceback
        assert "Traceback" not in proc.output(), f"{name} logged a traceback:\n{proc.output()[-3000:]}"
    assert httpx.get(f"{stack.gateway.url}/healthz", timeout=5).status_code == 200


def test_the_strategies_reach_every_kind_of_query() -> None:
    """Cheap (no stack): the draws cover what the issue names, so a refactor cannot quietly drop one."""
    kinds: set[str] = set()
    schema = {"type": "object", "properties": {"v": {"type": "number"}, "mode": {"enum": ["a", "b"]}},
              "required": ["v"]}

    @settings(max_examples=300, deadline=None, database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(query=raw_queries(schema, Limits(max_payload_bytes=4096), planning=True))
    def draw(query: RawQuery) -> None:
        kinds.add(query.kind)
        assert "commander=" in query.params

    draw()
    assert kinds == {"valid", "mutated", "random", "deep", "wide", "big_binary", "bytes", "encoding"}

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
import signal
import math
import statistics
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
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
from tests.gateway.stack import TOKEN, Gateway, make_episodes, running_gateway
from tests.skill_strategies import Limits, RawQuery, raw_queries
from tests.support import Proc, wait_for

EXAMPLES = 40  # per skill: about 3 minutes for the whole stack on a busy 2-core machine
REPLY_TIMEOUT_S = 30.0  # far above any answer here; reaching it is the "no reply" failure
ESTOP_LIMIT_S = 0.100  # the 95th percentile of engage -> body/state
ESTOP_WORST_S = 0.300  # any single one: on 2 loaded cores a scheduler stall alone took 110-180 ms (docs/security.md)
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
    tmp: Path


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
        yield Stack(procs=procs, gateway=gw, tmp=tmp)


# -- the e-stop timer ---------------------------------------------------------------------------


def start_timer(network: Network, gateway: Gateway, log: Path) -> Proc:
    """The timer (tests/estop_timer.py) in a process of its own: the fuzzer's GIL, busy building
    megabyte payloads, must not delay the timer's own clock and callbacks."""
    return network.start([sys.executable, "-m", "tests.estop_timer", "--connect", network.endpoint, "--robot",
                          network.robot, "--gateway", gateway.url, "--token", TOKEN, "--ready", str(log) + ".ready"],
                         log)


def stop_timer(timer: Proc, log: Path) -> dict[str, Any]:
    timer.stop(signal.SIGINT, timeout=30)
    lines = [line for line in timer.output().splitlines() if line.startswith("{")]
    assert lines, f"the e-stop timer reported nothing:\n{timer.output()[-3000:]}"
    return json.loads(lines[-1])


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


def fuzz_skill(session: zenoh.Session, network: Network, description: SkillDescription,
               failures: list[str]) -> dict[str, int]:
    """``EXAMPLES`` raw queries to one skill; returns how many got each answer (ok or a code)."""
    name = f"{description.service}/{description.name}"
    key = network.keys.skill(description.service, description.name)
    counts: dict[str, int] = {}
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
    return counts


@pytest.mark.timeout(1200)
def test_fuzzing_every_skill_from_the_network_keeps_the_stack_answering_and_the_estop_fast(
        stack: Stack, network: Network, session: zenoh.Session) -> None:
    skills = sorted(_describe(network, session), key=lambda d: (d.service, d.name))
    names = [f"{d.service}/{d.name}" for d in skills]
    assert len(skills) == sum(SERVICES.values()), names
    _wait_released(network, session)  # the timer's first engage must change the body's state
    timer_log = stack.tmp / "estop-timer.log"
    timer = start_timer(network, stack.gateway, timer_log)
    wait_for(lambda: Path(str(timer_log) + ".ready").exists() or not timer.alive(), 30, "the e-stop timer")
    failures: list[str] = []
    seen: dict[str, dict[str, int]] = {}
    started = time.monotonic()
    try:
        for description in skills:
            seen[f"{description.service}/{description.name}"] = fuzz_skill(session, network, description, failures)
    finally:
        report = stop_timer(timer, timer_log)
    took = time.monotonic() - started
    for name, counts in seen.items():
        print(f"{name}: {dict(sorted(counts.items()))}")
    lat = sorted(report["latencies"])
    if lat:
        print(f"\n{sum(sum(c.values()) for c in seen.values())} queries to {len(skills)} skills in {took:.0f} s; "
              f"e-stop engage -> body/state: {len(lat)} times, median {statistics.median(lat) * 1e3:.1f} ms, "
              f"95th percentile {lat[min(len(lat) - 1, int(0.95 * len(lat)))] * 1e3:.1f} ms, max {lat[-1] * 1e3:.1f} ms")
    assert not failures, f"{len(failures)} bad answers:\n" + "\n".join(failures[:20])
    assert not report["failures"], report["failures"][:5]
    p95 = lat[min(len(lat) - 1, int(0.95 * len(lat)))] if lat else math.inf
    assert len(lat) >= 10 and p95 <= ESTOP_LIMIT_S and lat[-1] <= ESTOP_WORST_S, [round(x * 1e3, 1) for x in lat]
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

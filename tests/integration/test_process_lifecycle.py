"""Services dying and stopping: callers never hang, shutdown is clean."""

from __future__ import annotations

import asyncio
import signal
import time

import pytest
import zenoh

from agentvln.shared.skills import SkillClient, SkillTimeout, SkillUnavailable
from tests.conftest import Network, live_skill_count, start_service
from tests.support import AGENTVLN, DEMO_SERVICE, Proc, free_port, port_open, run_cli, wait_for


async def test_sigkill_mid_call_gives_unavailable_within_two_seconds(network: Network, session: zenoh.Session,
                                                                      tmp_path) -> None:
    victim = start_service(network, session, DEMO_SERVICE, "demo", 5, tmp_path / "victim.log")
    client = SkillClient(session, network.keys)
    call = asyncio.create_task(client.call("demo/wait", {"seconds": 60}, timeout=30))
    await asyncio.sleep(0.5)
    killed = time.monotonic()
    victim.popen.send_signal(signal.SIGKILL)
    with pytest.raises((SkillUnavailable, SkillTimeout)):
        await asyncio.wait_for(call, 5)
    assert time.monotonic() - killed < 2.0
    wait_for(lambda: live_skill_count(session, network.keys, "demo") == 0, 5, "the liveliness tokens to vanish")
    with pytest.raises(SkillUnavailable):
        await client.call("demo/add", {"a": 1, "b": 2})


async def test_sigterm_answers_in_flight_calls_and_exits_cleanly(network: Network, session: zenoh.Session,
                                                                 tmp_path) -> None:
    service = start_service(network, session, DEMO_SERVICE, "demo", 5, tmp_path / "term.log")
    client = SkillClient(session, network.keys)
    call = asyncio.create_task(client.call("demo/wait", {"seconds": 60}, timeout=30))
    await asyncio.sleep(0.5)
    stopped = time.monotonic()
    service.popen.send_signal(signal.SIGTERM)
    result = await asyncio.wait_for(call, 5)  # the planning skill was told to stop, and said so
    assert result["reason"] == "cancelled"
    assert await asyncio.to_thread(service.popen.wait, 10) == 0
    assert time.monotonic() - stopped < 5.0


def test_sigint_stops_a_service_started_in_the_background(network: Network, session: zenoh.Session, tmp_path) -> None:
    service = start_service(network, session, DEMO_SERVICE, "demo", 5, tmp_path / "int.log")
    assert service.stop(signal.SIGINT) == 0


def test_a_service_waits_for_a_router_that_starts_later(tmp_path) -> None:
    port = free_port()
    env = {"AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "AGENTVLN_ROBOT": "late"}
    service = Proc([AGENTVLN, "serve", DEMO_SERVICE], env=env, log=tmp_path / "early.log")
    router = None
    try:
        time.sleep(1.0)
        assert service.alive(), service.output()
        router = Proc([AGENTVLN, "router", "--listen", f"tcp/127.0.0.1:{port}"], log=tmp_path / "late-router.log")
        wait_for(lambda: port_open(port), 20, "the router")

        def answered() -> bool:
            done = run_cli("skills", "call", "demo/add", '{"a": 1, "b": 2}', "--timeout", "2", env=env)
            return done.returncode == 0

        wait_for(answered, 30, "the service to join the late router", interval=0.5)
    finally:
        assert service.stop() == 0
        if router is not None:
            router.stop()


def test_router_refuses_a_busy_port(network: Network) -> None:
    done = run_cli("router", "--listen", network.endpoint, timeout=30)
    assert done.returncode == 1 and "cannot listen" in done.stderr

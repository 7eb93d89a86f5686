"""Services dying and stopping: callers never hang, shutdown is clean."""

from __future__ import annotations

import asyncio
import signal
import sys
import threading
import time

import pytest
import zenoh

from agentvln.shared import service as service_module
from agentvln.shared.config import ZenohSettings
from agentvln.shared.service import open_session_or_stop
from agentvln.shared.skills import SkillClient, SkillTimeout, SkillUnavailable
from tests.conftest import Network, live_skill_count, start_service
from tests.support import (
    AGENTVLN,
    DEMO_SERVICE,
    Proc,
    free_port,
    port_open,
    run_cli,
    stop_while_waiting_for_router,
    wait_for,
    waiting_for_router,
)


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


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="watches /proc for zenoh's threads")
@pytest.mark.parametrize(("target", "sig"), [(DEMO_SERVICE, signal.SIGTERM), (DEMO_SERVICE, signal.SIGINT),
                                             ("sim", signal.SIGTERM)], ids=["demo-sigterm", "demo-sigint", "sim-sigterm"])
def test_a_service_with_no_router_stops_promptly(target: str, sig: int, tmp_path) -> None:
    env = {"AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{free_port()}", "AGENTVLN_ROBOT": "nobody"}  # nothing listens
    service = Proc([AGENTVLN, "serve", target], env=env, log=tmp_path / "alone.log")
    code, took, output = stop_while_waiting_for_router(service, sig, "the service to wait for its router")
    assert code == 0, output
    assert took < 3.0, f"took {took:.1f} s to stop"
    assert output.count("stopped before connecting") == 1 and "Traceback" not in output, output


async def test_a_session_that_opens_after_stop_is_closed(network: Network, monkeypatch) -> None:
    gate, opened = threading.Event(), []
    real_open = service_module.open_session

    def slow_open(settings: ZenohSettings) -> zenoh.Session:
        gate.wait(10)  # the router "appears" only after the service was told to stop
        opened.append(real_open(settings))
        return opened[-1]

    monkeypatch.setattr(service_module, "open_session", slow_open)
    stop = asyncio.Event()
    pending = asyncio.create_task(open_session_or_stop(network.settings(), stop))
    await asyncio.sleep(0.1)
    stop.set()
    assert await asyncio.wait_for(pending, 2) is None
    gate.set()
    await asyncio.to_thread(wait_for, lambda: bool(opened) and opened[0].is_closed(), 5, "the late session to close")


async def test_opening_errors_are_raised_not_waited_on() -> None:
    settings = ZenohSettings(zenoh_connect=[f"tcp/127.0.0.1:{free_port()}"], zenoh_connect_retry=False)
    with pytest.raises(zenoh.ZError):
        await asyncio.wait_for(open_session_or_stop(settings, asyncio.Event()), 5)


def test_a_service_waits_for_a_router_that_starts_later(tmp_path) -> None:
    port = free_port()
    env = {"AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "AGENTVLN_ROBOT": "late"}
    service = Proc([AGENTVLN, "serve", DEMO_SERVICE], env=env, log=tmp_path / "early.log")
    router = None
    try:
        wait_for(lambda: waiting_for_router(service), 30, "the service to wait for its router")
        time.sleep(0.5)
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
    assert "service demo ready" in service.output() and "stopped before connecting" not in service.output()


def test_router_refuses_a_busy_port(network: Network) -> None:
    done = run_cli("router", "--listen", network.endpoint, timeout=30)
    assert done.returncode == 1 and "cannot listen" in done.stderr

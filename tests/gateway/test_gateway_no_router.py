"""`agentvln serve gateway` before its router is there: HTTP answers at once (Zenoh-backed routes 503),
SIGTERM / SIGINT end it promptly with 0, and it joins a router that starts later."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import httpx
import pytest

from tests.gateway.stack import TOKEN
from tests.support import stop_while_waiting_for_router, waiting_for_router
from tests.support import AGENTVLN, Proc, free_port, port_open, wait_for

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="watches /proc for zenoh's threads")


def _gateway(tmp_path: Path, router_port: int, **env: str) -> tuple[Proc, str]:
    port = free_port()
    proc = Proc([AGENTVLN, "serve", "gateway"], log=tmp_path / "gateway.log", env={
        "AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{router_port}", "AGENTVLN_GATEWAY_PORT": str(port),
        "AGENTVLN_GATEWAY_DATA_DIR": str(tmp_path / "data"), "AGENTVLN_GATEWAY_TOKEN": TOKEN, **env})
    return proc, f"http://127.0.0.1:{port}"


def _answers(proc: Proc, url: str) -> bool:
    if not proc.alive():
        raise RuntimeError(f"gateway exited:\n{proc.output()}")
    try:
        return httpx.get(f"{url}/healthz", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "sigint"])
def test_a_gateway_with_no_router_answers_http_and_stops_promptly(sig: int, tmp_path: Path) -> None:
    proc, url = _gateway(tmp_path, free_port())  # nothing listens there

    def answers_503_while_waiting() -> None:
        wait_for(lambda: _answers(proc, url), 30, "the gateway to answer HTTP")
        ready = httpx.get(f"{url}/readyz", timeout=2)
        assert ready.status_code == 503 and ready.json()["router"] is False, ready.text
        tasks = httpx.get(f"{url}/v1/tasks", timeout=2)
        assert tasks.status_code == 503 and "waiting for its Zenoh router" in tasks.json()["detail"], tasks.text
        assert tasks.headers["retry-after"] == "1"
        estop = httpx.post(f"{url}/v1/estop", json={}, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=2)
        assert estop.status_code == 503, estop.text

    code, took, output = stop_while_waiting_for_router(proc, sig, "the gateway to wait for its router",
                                                       before=answers_503_while_waiting)
    assert code == 0, output
    assert took < 3.0, f"took {took:.1f} s to stop"
    assert output.count("gateway stopped before connecting") == 1 and "Traceback" not in output, output


def test_a_gateway_joins_a_router_that_starts_later(tmp_path: Path) -> None:
    router_port = free_port()
    proc, url = _gateway(tmp_path, router_port)
    router = None
    try:
        wait_for(lambda: _answers(proc, url) and waiting_for_router(proc), 30, "the gateway to wait for its router")
        router = Proc([AGENTVLN, "router", "--listen", f"tcp/127.0.0.1:{router_port}"], log=tmp_path / "router.log")
        wait_for(lambda: port_open(router_port), 20, "the router")
        wait_for(lambda: httpx.get(f"{url}/readyz", timeout=2).json()["router"], 30, "the gateway to join the router",
                 interval=0.2)
        tasks = httpx.get(f"{url}/v1/tasks", timeout=2)
        assert tasks.status_code == 200 and tasks.json()["data"] == [], tasks.text
        assert proc.stop() == 0
    finally:
        proc.stop()
        if router is not None:
            router.stop()
    output = proc.output()
    assert "gateway connected to Zenoh" in output and "stopped before connecting" not in output, output
    assert "Traceback" not in output, output


def test_a_gateway_that_cannot_open_zenoh_exits_1(tmp_path: Path) -> None:
    proc, _ = _gateway(tmp_path, free_port(), AGENTVLN_ZENOH_CONNECT_RETRY="false")
    try:
        code = proc.popen.wait(20)
    finally:
        proc.stop()
    output = proc.output()
    assert code == 1, output
    assert "gateway cannot connect to Zenoh at tcp/127.0.0.1:" in output and "Traceback" not in output, output

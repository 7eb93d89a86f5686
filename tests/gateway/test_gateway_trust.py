"""The gateway where anyone on the router may publish and any web page may call it: forged task
events (an unknown task, a huge seq, HTML as a frame), a stored row that does not read, DNS
rebinding, a foreign page's WebSocket, a stream flood, a token in a URL, unbounded resume points.

Real processes throughout: a router, sim, perception, planner, brain and `agentvln serve gateway`;
the forgeries are published by this test's own Zenoh session, as any peer could.
"""

from __future__ import annotations

import asyncio
import base64
import json
import re
import selectors
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets
import zenoh

from agentvln.services.gateway.store import TaskStore
from agentvln.shared.keys import Keys
from agentvln.shared.messages import Task, TaskState
from agentvln.shared.skills import SkillClient
from tests.conftest import Network
from tests.gateway.stack import AUTH, TOKEN, TURNS, Gateway, new_gateway, running_gateway, small_stack, submit, \
    wait_terminal
from tests.support import wait_for

HTML = b"<html><body><script>fetch('/v1/tasks').then(r => r.text()).then(alert)</script></body></html>"


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return small_stack(network, session, tmp_path_factory.mktemp("stack"), {})


@pytest.fixture(scope="module")
def gateway(stack: dict, network: Network, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    with running_gateway(network, tmp_path_factory.mktemp("gateway")) as gw:
        yield gw


@pytest.fixture
def http(gateway: Gateway) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=gateway.url, timeout=20) as client:
        yield client


def forge(session: zenoh.Session, robot: str, task_id: str, **event: object) -> None:
    """Publish a task event on the brain's key, as any peer on the router can."""
    body = {"task_id": task_id, "stamp": time.time(), "message": "", **event}
    session.put(Keys(robot=robot).task_event(task_id), json.dumps(body), encoding="application/json")


def refused(http: httpx.Client, reason: str) -> float:
    """The gateway's count of live events it did not record for ``reason`` (0 when none yet)."""
    found = re.search(rf'agentvln_task_events_refused_total{{reason="{reason}"}} (\S+)', http.get("/metrics").text)
    return float(found.group(1)) if found else 0.0


def handshake(url: str, **kwargs: object) -> int:
    """101 for a WebSocket that opened (read to its end), else the HTTP status that refused it."""
    async def run() -> int:
        try:
            async with websockets.connect(url, **kwargs) as ws:  # type: ignore[arg-type]
                async for _ in ws:
                    pass
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(run())


def raw_upgrade(port: int, path: str, host: str) -> int:
    """The status a WebSocket upgrade with this Host header gets (websockets always sends the URL's)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
        return int(sock.recv(256).split()[1])


def long_task(http: httpx.Client) -> dict:
    task = submit(http, "keep turning", options={"backend": "replay", "replay": [TURNS] * 200, "max_steps": 1000})
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 1, 60, "a decision")
    return task


def cancel(http: httpx.Client, task_id: str) -> dict:
    http.delete(f"/v1/tasks/{task_id}", headers=AUTH)
    return wait_terminal(http, task_id, timeout=30)


def test_a_forged_task_is_not_recorded_but_a_real_one_submitted_over_zenoh_is(
        http: httpx.Client, session: zenoh.Session, network: Network, client: SkillClient) -> None:
    forged = f"forged-{uuid.uuid4().hex[:8]}"
    forge(session, network.robot, forged, seq=0, kind="state", state="running", message="started")
    real = asyncio.run(client.call("brain/submit", {"instruction": "stop", "options": {
        "backend": "replay", "replay": ["STOP"]}}, timeout=10))
    wait_for(lambda: http.get(f"/v1/tasks/{real['task_id']}").status_code == 200, 30, "the real task to be recorded")
    wait_for(lambda: refused(http, "unknown_task") >= 1 or http.get(f"/v1/tasks/{forged}").status_code == 200, 30,
             "the gateway to decide on the forged task")
    assert http.get(f"/v1/tasks/{forged}").status_code == 404
    assert forged not in {t["task_id"] for t in http.get("/v1/tasks", params={"limit": 500}).json()["data"]}
    assert wait_terminal(http, real["task_id"])["state"] == "succeeded"  # the real one, whole


def test_a_forged_end_with_a_huge_or_far_seq_does_not_decide_a_task(
        http: httpx.Client, session: zenoh.Session, network: Network) -> None:
    task = long_task(http)
    task_id = task["task_id"]
    for seq in (10**18, 2**63 - 1, 5_000):  # refused by the contract twice, then as too far ahead of the task
        forge(session, network.robot, task_id, seq=seq, kind="state", state="succeeded", message="stop")
    forge(session, f"other-{uuid.uuid4().hex[:6]}", task_id, seq=1, kind="state", state="succeeded")  # not its robot

    def decided() -> bool:
        return (refused(http, "seq_ahead") >= 1 and refused(http, "other_robot") >= 1) or \
            http.get(f"/v1/tasks/{task_id}").json()["state"] == "succeeded"

    wait_for(decided, 30, "the gateway to decide on the forged ends")
    done = cancel(http, task_id)
    assert done["state"] == "cancelled" and done["last_seq"] < 1000, done  # the brain's real end


def test_a_frame_that_is_not_a_jpeg_is_not_served_and_nothing_is_sniffed(
        http: httpx.Client, session: zenoh.Session, network: Network) -> None:
    task = long_task(http)
    task_id = task["task_id"]
    real = next(e for e in http.get(f"/v1/tasks/{task_id}/events", params={"follow": "false"}).iter_lines()
                if e.startswith("data:") and '"frame_url":"/' in e)
    frame = http.get(json.loads(real[5:])["data"]["frame_url"])
    assert frame.status_code == 200 and frame.content[:3] == b"\xff\xd8\xff"
    assert frame.headers["x-content-type-options"] == "nosniff"
    assert http.get("/").headers["x-content-type-options"] == "nosniff"

    seq = http.get(f"/v1/tasks/{task_id}").json()["last_seq"] + 500  # past where this task's events go
    forge(session, network.robot, task_id, seq=seq, kind="decision", state="running",
          data={"decision": 999, "stage": "global", "frame_jpeg": base64.b64encode(HTML).decode()})
    wait_for(lambda: http.get(f"/v1/tasks/{task_id}").json()["last_seq"] >= seq, 30, "the forged event")
    served = http.get(f"/v1/tasks/{task_id}/frames/{seq}.jpg")
    assert served.status_code == 404, served.headers
    cancel(http, task_id)


def test_the_reconciliation_goes_on_past_rows_that_fail(stack: dict, network: Network, tmp_path: Path) -> None:
    # a database an older gateway left: one task at seq 2**63-1 (no room for the gateway's own end
    # event), one whose record does not read, one ordinary; all of a robot whose brain is gone
    gw = new_gateway(network, tmp_path)
    ghost = f"ghost-{uuid.uuid4().hex[:6]}"
    store = TaskStore(gw.db)
    for name in ("huge", "unreadable", "plain"):
        store.upsert_task(Task(task_id=f"{name}-{ghost}", instruction="go", state=TaskState.RUNNING), ghost)
    store.db.execute("UPDATE tasks SET last_seq = ? WHERE task_id = ?", (2**63 - 1, f"huge-{ghost}"))
    store.db.execute("UPDATE tasks SET options = '{not json' WHERE task_id = ?", (f"unreadable-{ghost}",))
    store.close()
    gw.start()
    try:
        with httpx.Client(base_url=gw.url, timeout=20) as http:
            wait_for(lambda: http.get(f"/v1/tasks/plain-{ghost}").json()["state"] == "failed", 30,
                     "the ordinary task to be failed")
            assert "went away" in http.get(f"/v1/tasks/plain-{ghost}").json()["reason"]
            assert http.get(f"/v1/tasks/huge-{ghost}").json()["state"] == "failed"
            listing = http.get("/v1/tasks", params={"robot": ghost})
            assert listing.status_code == 200 and {t["task_id"] for t in listing.json()["data"]} == {
                f"huge-{ghost}", f"plain-{ghost}"}
            time.sleep(2.0)  # four more reconciliation rounds: the unreadable row is not reported again
    finally:
        gw.stop()
    assert gw.proc is not None and gw.proc.output().count(f"unreadable-{ghost}") == 1, gw.proc.output()[-3000:]
    assert "Traceback" not in gw.proc.output()


def test_a_rebinding_host_and_a_foreign_websocket_origin_are_refused(http: httpx.Client, gateway: Gateway) -> None:
    port = gateway.port
    assert http.get("/v1/tasks", headers={"Host": f"evil.example:{port}"}).status_code == 400
    assert http.get("/v1/tasks", headers={"Host": "evil.example"}).status_code == 400
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "localhost"):
        assert http.get("/v1/tasks", headers={"Host": host}).status_code == 200, host
    done = wait_terminal(http, submit(http, "stop", options={"backend": "replay", "replay": ["STOP"]})["task_id"])
    url = f"ws://127.0.0.1:{port}/v1/tasks/{done['task_id']}/ws"
    assert handshake(url, origin="http://evil.example") == 403
    assert handshake(url, origin=f"http://localhost:{port + 1}") == 403  # another local page
    assert raw_upgrade(port, f"/v1/tasks/{done['task_id']}/ws", "evil.example") == 400
    assert handshake(url, origin=f"http://127.0.0.1:{port}") == 101  # the dashboard's own page
    assert handshake(url) == 101  # not a browser: no Origin


def test_a_token_in_the_query_string_does_not_open_a_mutating_route(http: httpx.Client) -> None:
    ghost = f"ghost-{uuid.uuid4().hex[:6]}"
    for method, path, body in (("POST", "/v1/estop", {"robot": ghost}), ("DELETE", f"/v1/estop?robot={ghost}", None),
                               ("POST", "/v1/tasks", {"instruction": "go"}), ("DELETE", "/v1/tasks/abc", None)):
        reply = http.request(method, path, params={"access_token": TOKEN}, json=body)
        assert reply.status_code == 401, (method, path, reply.text)


def test_resume_points_are_bounded(http: httpx.Client, gateway: Gateway) -> None:
    done = wait_terminal(http, submit(http, "stop", options={"backend": "replay", "replay": ["STOP"]})["task_id"])
    events = f"/v1/tasks/{done['task_id']}/events"
    for bad in ("99999999999999999999", str(2**63), "10000001", "-2"):
        reply = http.get(events, headers={"Last-Event-ID": bad})
        assert reply.status_code == 422 and "Last-Event-ID" in reply.json()["detail"], (bad, reply.text)
    assert http.get(events, params={"after": 10**20}).status_code == 422
    assert http.get(events, headers={"Last-Event-ID": "0"}).status_code == 200
    url = f"ws://127.0.0.1:{gateway.port}/v1/tasks/{done['task_id']}/ws?after="
    assert handshake(url + str(10**20)) == 422
    assert handshake(url + "9" * 5000) == 422
    assert handshake(url + "0") == 101


def _open_streams(port: int, path: str, per_address: dict[str, int]) -> tuple[list[socket.socket], list[int]]:
    """Open SSE requests from several loopback addresses at once; the status each got within 20 s (0: none)."""
    request = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n\r\n".encode()
    sockets: list[socket.socket] = []
    for address, count in per_address.items():
        for _ in range(count):
            sock = socket.create_connection(("127.0.0.1", port), timeout=5, source_address=(address, 0))
            sock.sendall(request)
            sockets.append(sock)
    statuses = {sock: 0 for sock in sockets}
    buffers = {sock: b"" for sock in sockets}
    with selectors.DefaultSelector() as sel:
        for sock in sockets:
            sock.setblocking(False)
            sel.register(sock, selectors.EVENT_READ)
        deadline = time.monotonic() + 20
        while sel.get_map() and time.monotonic() < deadline:
            for key, _ in sel.select(timeout=0.5):
                sock = key.fileobj
                assert isinstance(sock, socket.socket)
                try:
                    chunk = sock.recv(4096)
                except OSError:
                    chunk = b""
                buffers[sock] += chunk
                if b"\r\n" in buffers[sock] or not chunk:
                    line = buffers[sock].split(b"\r\n", 1)[0].split()
                    statuses[sock] = int(line[1]) if len(line) > 1 and line[1].isdigit() else 0
                    sel.unregister(sock)
    return sockets, [statuses[s] for s in sockets]


def test_a_stream_flood_is_refused_at_the_caps_and_the_estop_still_answers(
        stack: dict, network: Network, tmp_path: Path) -> None:
    # 256 file descriptors for the gateway (a small machine's limit, scaled down): without caps, 300
    # streams take them all and the e-stop's connection is never accepted
    gw = new_gateway(network, tmp_path)
    gw.wrapper = ["prlimit", "--nofile=256:256", "--"]
    gw.env = {"AGENTVLN_GATEWAY_MAX_STREAMS": "16", "AGENTVLN_GATEWAY_MAX_STREAMS_PER_CLIENT": "8",
              "AGENTVLN_GATEWAY_BRAIN_GRACE_S": "600"}
    ghost = f"ghost-{uuid.uuid4().hex[:6]}"
    store = TaskStore(gw.db)  # a task that stays running (its robot's brain is not there): streams stay open
    store.upsert_task(Task(task_id=f"held-{ghost}", instruction="go", state=TaskState.RUNNING), ghost)
    store.close()
    gw.start()
    sockets: list[socket.socket] = []
    try:
        sockets, statuses = _open_streams(gw.port, f"/v1/tasks/held-{ghost}/events",
                                          {"127.0.0.1": 100, "127.0.0.2": 100, "127.0.0.3": 100})
        started = time.monotonic()
        estop = httpx.post(f"{gw.url}/v1/estop", json={"robot": ghost, "reason": "flood"}, headers=AUTH, timeout=15)
        took = time.monotonic() - started
        assert estop.status_code == 200 and estop.json()["engaged"] is True and took < 5, (estop.text, took)
        assert statuses.count(200) == 16, sorted(set(statuses))
        by_address = [statuses[:100], statuses[100:200], statuses[200:]]
        assert all(part.count(200) <= 8 for part in by_address), [part.count(200) for part in by_address]
        assert set(statuses) <= {200, 429, 503} and 429 in statuses and 503 in statuses, sorted(set(statuses))
        for sock in sockets:
            sock.close()
        # closed streams give their slots back
        wait_for(lambda: httpx.get(f"{gw.url}/v1/tasks/held-{ghost}/events", timeout=5,
                                   headers={"Accept": "text/event-stream"}, params={"follow": "false"}
                                   ).status_code == 200, 20, "a stream slot again")
    finally:
        for sock in sockets:
            sock.close()
        gw.stop()

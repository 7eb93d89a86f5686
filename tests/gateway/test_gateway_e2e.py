"""The gateway end to end, over real processes: tasks, SSE, WebSocket, SQLite, cancel, e-stop,
restart, auth, bad input, a skill service dying mid-task."""

from __future__ import annotations

import asyncio
import json
import signal
import sqlite3
import time
from collections.abc import Iterator

import httpx
import pytest
import websockets
import zenoh

from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service
from tests.gateway.stack import (
    AUTH,
    TOKEN,
    TURNS,
    Gateway,
    make_episodes,
    running_gateway,
    sse,
    start_stack,
    submit,
    wait_terminal,
)
from tests.support import wait_for


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> tuple:
    path = tmp_path_factory.mktemp("episodes") / "val_unseen.json.gz"
    return path, make_episodes(path)


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, episodes: tuple, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return start_stack(network, session, tmp_path_factory.mktemp("stack"), episodes[0])


@pytest.fixture(scope="module")
def gateway(stack: dict, network: Network, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    with running_gateway(network, tmp_path_factory.mktemp("gateway")) as gw:
        yield gw


@pytest.fixture
def http(gateway: Gateway) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=gateway.url, timeout=20) as client:
        yield client


def long_task(http: httpx.Client, decisions: int = 120) -> dict:
    """A task that keeps the body busy for several seconds (scripted turns)."""
    return submit(http, "keep turning", options={"backend": "replay", "replay": [TURNS] * decisions,
                                                 "max_steps": 4 * decisions + 10})


async def test_a_posted_instruction_streams_to_its_end_and_is_recorded(http: httpx.Client, gateway: Gateway,
                                                                        client: SkillClient, episodes: tuple) -> None:
    _, eps = episodes
    reset = await client.call("sim/reset", {"episode_id": eps[0].episode_id}, timeout=30)
    task = submit(http, reset["instruction"], episode_id=str(eps[0].episode_id))
    assert task["state"] in ("queued", "running") and task["links"]["events"] == f"/v1/tasks/{task['task_id']}/events"
    events = list(sse(http, task["links"]["events"]))
    assert [int(e["id"]) for e in events] == list(range(len(events)))
    assert events[0]["event"] == "state" and events[0]["data"]["message"] == "started"
    assert events[-1]["data"]["state"] == "succeeded" and events[-1]["data"]["message"] == "stop"
    decisions = [e["data"] for e in events if e["event"] == "decision"]
    assert decisions and all({"raw", "parsed", "call", "latency", "pose", "frame_url"} <= d["data"].keys()
                             for d in decisions)
    frame = http.get(decisions[0]["data"]["frame_url"])
    assert frame.status_code == 200 and frame.headers["content-type"] == "image/jpeg" and frame.content[:2] == b"\xff\xd8"

    record = http.get(f"/v1/tasks/{task['task_id']}").json()
    assert record["state"] == "succeeded" and record["reason"] == "stop" and record["episode_id"] == str(eps[0].episode_id)
    assert record["decisions"] == len(decisions) and record["last_seq"] == len(events) - 1
    with sqlite3.connect(gateway.db) as db:  # the record is in the database itself, not only in memory
        state, reason = db.execute("SELECT state, reason FROM tasks WHERE task_id=?", (task["task_id"],)).fetchone()
        seqs = [r[0] for r in db.execute("SELECT seq FROM events WHERE task_id=? ORDER BY seq", (task["task_id"],))]
    assert (state, reason) == ("succeeded", "stop") and seqs == list(range(len(events)))
    listing = http.get("/v1/tasks", params={"state": "succeeded", "limit": 1}).json()
    assert listing["count"] >= 1 and listing["data"][0]["task_id"] == task["task_id"]


def test_sse_resumes_after_last_event_id_and_websocket_carries_the_same_events(http: httpx.Client,
                                                                              gateway: Gateway) -> None:
    task = submit(http, "turn a little", options={"backend": "replay", "replay": [TURNS] * 3})
    everything = list(sse(http, f"/v1/tasks/{task['task_id']}/events"))
    resumed = list(sse(http, f"/v1/tasks/{task['task_id']}/events", headers={"Last-Event-ID": "2"}))
    assert [int(e["id"]) for e in resumed] == [int(e["id"]) for e in everything][3:]

    async def over_websocket() -> list[dict]:
        url = f"ws://127.0.0.1:{gateway.port}/v1/tasks/{task['task_id']}/ws"
        async with websockets.connect(url) as ws:
            return [json.loads(m) async for m in ws]

    received = asyncio.run(over_websocket())
    assert [m["seq"] for m in received] == [e["data"]["seq"] for e in everything]
    assert received[-1]["state"] == "succeeded"


def test_cancel_ends_a_running_task(http: httpx.Client) -> None:
    task = long_task(http)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 2, 30, "decisions")
    reply = http.delete(f"/v1/tasks/{task['task_id']}", headers=AUTH)
    assert reply.status_code == 202
    done = wait_terminal(http, task["task_id"], timeout=20)
    assert done["state"] == "cancelled" and done["reason"] == "cancelled"
    again = http.delete(f"/v1/tasks/{task['task_id']}", headers=AUTH)
    assert again.status_code == 409 and "already ended" in again.json()["detail"]


def test_estop_halts_the_body_and_release_lets_it_move(http: httpx.Client, network: Network) -> None:
    task = long_task(http)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 2, 30, "decisions")
    engaged = http.post("/v1/estop", json={"reason": "test"}, headers=AUTH)
    assert engaged.status_code == 200 and engaged.json()["engaged"] is True
    done = wait_terminal(http, task["task_id"], timeout=20)
    assert done["state"] == "cancelled" and done["reason"] == "estop"

    def body_estopped() -> bool:
        robot = next(r for r in http.get("/v1/robots").json() if r["robot"] == network.robot)
        return bool(robot["estop"] and robot["body"] and robot["body"]["estop"])

    wait_for(body_estopped, 5, "the body to report the e-stop")
    steps = http.get(f"/v1/tasks/{task['task_id']}").json()["steps"]
    refused = wait_terminal(http, long_task(http, decisions=3)["task_id"])
    assert refused["state"] == "cancelled" and refused["reason"] == "estop" and refused["steps"] == 0
    assert http.get("/v1/estop").json() == [{"robot": network.robot, "engaged": True, "changed": pytest.approx(
        engaged.json()["changed"]), "reason": "test"}]

    released = http.delete("/v1/estop", headers=AUTH)
    assert released.status_code == 200 and released.json()["engaged"] is False
    wait_for(lambda: not next(r for r in http.get("/v1/robots").json() if r["robot"] == network.robot)["body"]["estop"],
             5, "the body to report the release")
    moved = wait_terminal(http, submit(http, "turn", options={"backend": "replay", "replay": [TURNS]})["task_id"])
    assert moved["state"] == "succeeded" and moved["steps"] == 4 and steps > 0


def test_mutating_endpoints_need_the_token(http: httpx.Client) -> None:
    for method, path, body in (("POST", "/v1/tasks", {"instruction": "go"}), ("POST", "/v1/estop", {}),
                               ("DELETE", "/v1/estop", None), ("DELETE", "/v1/tasks/abc", None)):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
            reply = http.request(method, path, json=body, headers=headers)
            assert reply.status_code == 401, (method, path, headers, reply.text)
            assert reply.json()["detail"] == "missing or wrong bearer token"
    assert http.get("/v1/tasks").status_code == 200  # reading on loopback needs none
    assert http.get("/healthz").json()["status"] == "ok"


@pytest.mark.parametrize(("body", "status", "needle"), [
    ({"instruction": ""}, 422, "instruction"),
    ({"instruction": "   "}, 422, "blank"),
    ({"instruction": "x" * 2001}, 422, "longer than 2000"),
    ({"instruction": "go", "speed": 3}, 422, "speed"),
    ({"instruction": "go", "robot": "a/b"}, 422, "robot"),
    ({"instruction": "go", "options": {"max_steps": -1}}, 422, "max_steps"),
    ({"instruction": "go", "robot": "nobody-here"}, 404, "no brain serves robot"),
    ({"instruction": "x" * 300_000}, 413, "larger than"),
])
def test_bad_submissions_get_clear_4xx_errors(http: httpx.Client, body: dict, status: int, needle: str) -> None:
    reply = http.post("/v1/tasks", json=body, headers=AUTH)
    assert reply.status_code == status and needle in reply.json()["detail"], reply.text


def test_malformed_requests_and_unknown_things_are_4xx(http: httpx.Client) -> None:
    assert http.post("/v1/tasks", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"}
                     ).status_code == 422
    assert http.get("/v1/tasks/nope").status_code == 404
    assert http.get("/v1/tasks/nope/events").status_code == 404
    assert http.get("/v1/tasks/nope/frames/0.jpg").status_code == 404
    assert http.get("/v1/tasks", params={"limit": 0}).status_code == 422
    assert http.get("/v1/tasks", params={"state": "dancing"}).status_code == 422
    assert http.get("/v1/robots/nobody/map.png").status_code == 404
    task = submit(http, "stop", options={"backend": "replay", "replay": ["STOP"]})  # its own: it may run first
    bad_resume = http.get(f"/v1/tasks/{task['task_id']}/events", headers={"Last-Event-ID": "x"})
    assert bad_resume.status_code == 422
    wait_terminal(http, task["task_id"])


def test_skills_readiness_metrics_and_map(http: httpx.Client, network: Network) -> None:
    # its own task, so the counters below exist when this test runs alone or first
    done = wait_terminal(http, submit(http, "stop", options={"backend": "replay", "replay": ["STOP"]})["task_id"])
    assert done["state"] == "succeeded"
    wanted = {"brain/submit", "perception/perceive", "planner/navigate", "sim/observe"}

    def listed() -> bool:  # the listing is a liveliness query with a short timeout: a busy machine may miss one
        return wanted <= {f"{s['service']}/{s['name']}" for s in http.get("/v1/skills").json()}

    wait_for(listed, 30, "every skill to be listed", interval=0.5)
    skills = http.get("/v1/skills").json()
    navigate = next(s for s in skills if s["name"] == "navigate")
    assert navigate["tau"] == "planning" and "properties" in navigate["input_schema"]
    ready = http.get("/readyz").json()
    assert ready == {"ready": True, "router": True,
                     "services": {"brain": True, "perception": True, "planner": True, "sim": True}}
    metrics = http.get("/metrics").text
    assert f'agentvln_tasks_submitted_total{{robot="{network.robot}"}}' in metrics
    assert f'agentvln_skill_latency_seconds_count{{phase="perceive",robot="{network.robot}"}}' in metrics
    assert 'agentvln_tasks{state="succeeded"}' in metrics
    picture = http.get(f"/v1/robots/{network.robot}/map.png")
    assert picture.status_code == 200 and picture.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert "/v1/tasks" in http.get("/openapi.json").json()["paths"]
    assert "AgentVLN" in http.get("/").text


async def test_a_gateway_restart_mid_task_loses_no_event(http: httpx.Client, gateway: Gateway,
                                                          client: SkillClient) -> None:
    task = long_task(http, decisions=80)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 2, 30, "decisions")
    gateway.stop()
    down_at = time.monotonic()
    await asyncio.sleep(1.5)  # the brain keeps publishing to nobody
    gateway.start()
    assert time.monotonic() - down_at > 1.5
    done = wait_terminal(http, task["task_id"], timeout=60)
    assert done["state"] == "succeeded"
    brain = await client.call("brain/events", {"task_id": task["task_id"]}, timeout=10)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["last_seq"] == len(brain["events"]) - 1, 10,
             "the gateway to catch up")
    with sqlite3.connect(gateway.db) as db:
        seqs = [r[0] for r in db.execute("SELECT seq FROM events WHERE task_id=? ORDER BY seq", (task["task_id"],))]
    assert seqs == [e["seq"] for e in brain["events"]] == list(range(len(brain["events"])))
    streamed = list(sse(http, f"/v1/tasks/{task['task_id']}/events"))
    assert [int(e["id"]) for e in streamed] == seqs


def test_a_skill_service_dying_mid_task_fails_it_quickly_and_the_gateway_stays_up(
        http: httpx.Client, stack: dict, network: Network, session: zenoh.Session, tmp_path_factory) -> None:
    task = long_task(http)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 2, 30, "decisions")
    stack["planner"].stop(signal.SIGKILL)
    killed = time.monotonic()
    done = wait_terminal(http, task["task_id"], timeout=30)
    assert time.monotonic() - killed < 10
    assert done["state"] == "failed" and "planner/move did not answer" in done["reason"], done
    assert http.get("/healthz").status_code == 200
    not_ready = http.get("/readyz")
    assert not_ready.status_code == 503 and not_ready.json()["services"]["planner"] is False
    stack["planner"] = start_service(network, session, "planner", "planner", 3,
                                     tmp_path_factory.mktemp("planner2") / "planner.log")
    wait_for(lambda: http.get("/readyz").status_code == 200, 20, "readiness again")


def test_a_brain_that_goes_away_fails_its_tasks(http: httpx.Client, stack: dict, network: Network,
                                                session: zenoh.Session, tmp_path_factory) -> None:
    task = long_task(http)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 1, 30, "decisions")
    stack["brain"].stop(signal.SIGKILL)
    done = wait_terminal(http, task["task_id"], timeout=30)
    assert done["state"] == "failed" and "went away" in done["reason"]
    refused = http.post("/v1/tasks", json={"instruction": "go"}, headers=AUTH)
    assert refused.status_code == 503 and "no brain serves robot" in refused.json()["detail"]
    stack["brain"] = start_service(network, session, "brain", "brain", 5, tmp_path_factory.mktemp("brain2") / "b.log",
                                   env={"AGENTVLN_BRAIN_BACKEND": "oracle"})

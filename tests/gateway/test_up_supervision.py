"""`agentvln up` supervises its children: a killed service comes back and the next task succeeds while
the gateway stays up with its records; a task submitted while the body restarts waits for it; a crash
loop stops at the restart limit, is reported, and the rest stays up; a refused configuration is not
retried."""

from __future__ import annotations

import os
import signal
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.gateway.stack import AUTH, TOKEN, make_episodes, sse, wait_terminal
from tests.support import AGENTVLN, Proc, free_port, run_cli, wait_for

BACKOFF_S = 2.0  # well below a service's start-up, so a restart is seen as a gap however fast the machine


@dataclass
class Up:
    proc: Proc
    port: int
    http: httpx.Client

    def pid_of(self, name: str) -> int | None:
        return child_pids(self.proc.pid).get(name)

    def services(self) -> dict[str, bool]:
        try:
            return self.http.get("/readyz").json()["services"]
        except (httpx.HTTPError, ValueError, KeyError):
            return {}

    def kill(self, name: str) -> int:
        """SIGKILL the child ``name`` by its pid; wait until /readyz no longer sees its skills."""
        pid = self.pid_of(name)
        assert pid is not None, child_pids(self.proc.pid)
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: self.services().get(name) is False, 30, f"{name}'s skills to vanish")
        return pid

    def back(self, name: str, old_pid: int, timeout: float = 120.0) -> None:
        """Wait until a new ``name`` process serves (its skills live again)."""
        wait_for(lambda: self.pid_of(name) not in (None, old_pid) and self.services().get(name) is True, timeout,
                 f"{name} to be restarted and serving")


def child_pids(pid: int) -> dict[str, int]:
    """The processes ``pid`` started, by the service they run (``router`` for the router)."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) != pid:
                continue
            words = [a.decode() for a in (stat.parent / "cmdline").read_bytes().split(b"\0") if a]
        except (OSError, ValueError, IndexError):  # a process that just ended
            continue
        if not words:  # a zombie: dead, not yet reaped by `agentvln up`
            continue
        found["router" if "router" in words else words[-1]] = int(stat.parent.name)
    return found


@pytest.fixture(scope="module")
def up(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Up]:
    tmp = tmp_path_factory.mktemp("supervised")
    episodes = tmp / "val_unseen.json.gz"
    make_episodes(episodes, scenes=1, per_scene=1)
    port, router_port = free_port(), free_port()
    env = {"AGENTVLN_SIM_EPISODES_FILE": str(episodes), "AGENTVLN_ROBOT": f"sup-{uuid.uuid4().hex[:6]}",
           "AGENTVLN_GATEWAY_TOKEN": TOKEN, "XDG_DATA_HOME": str(tmp / "xdg")}
    proc = Proc([AGENTVLN, "up", "--port", str(port), "--router-port", str(router_port), "--backend", "oracle",
                 "--data-dir", str(tmp / "data"), "--max-restarts", "2", "--restart-window", "600",
                 "--restart-backoff", str(BACKOFF_S), "--restart-backoff-max", str(BACKOFF_S)],
                env=env, log=tmp / "up.log")
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10)
    try:
        wait_for(lambda: "AgentVLN is up" in proc.output() or not proc.alive(), 180, "agentvln up")
        assert proc.alive(), proc.output()
        yield Up(proc, port, http)
    finally:
        http.close()
        proc.stop(signal.SIGINT, timeout=30)


def run_task(up: Up) -> dict:
    """One short task through the gateway (a scripted STOP: one observe, perceive and decision)."""
    reply = up.http.post("/v1/tasks", json={"instruction": "stop here", "options": {"replay": ["STOP"]}},
                         headers=AUTH)
    assert reply.status_code == 202, reply.text
    return reply.json()


def test_a_killed_planner_comes_back_and_the_next_task_succeeds_with_the_gateway_up(up: Up) -> None:
    before = wait_terminal(up.http, run_task(up)["task_id"])
    assert before["state"] == "succeeded", before
    gateway = up.pid_of("gateway")

    killed = up.kill("planner")
    wait_for(lambda: "planner exited (killed by SIGKILL); restarting it in" in up.proc.output(), 10,
             "the restart to be reported")
    up.back("planner", killed)
    after = wait_terminal(up.http, run_task(up)["task_id"], timeout=120)
    assert after["state"] == "succeeded", after

    assert up.proc.alive() and up.pid_of("gateway") == gateway  # the gateway never went down
    listed = {t["task_id"]: t["state"] for t in up.http.get("/v1/tasks").json()["data"]}
    assert listed[before["task_id"]] == "succeeded" and listed[after["task_id"]] == "succeeded"


def test_while_the_brain_restarts_a_task_is_refused_503_with_retry_after(up: Up) -> None:
    killed = up.kill("brain")
    refused = up.http.post("/v1/tasks", json={"instruction": "stop here"}, headers=AUTH)
    assert refused.status_code == 503 and refused.headers["Retry-After"] == "2", refused.text
    up.back("brain", killed)
    done = wait_terminal(up.http, run_task(up)["task_id"], timeout=120)
    assert done["state"] == "succeeded", done


def test_a_task_submitted_while_the_body_restarts_waits_for_it(up: Up) -> None:
    killed = up.kill("sim")  # the brain is up, the body is not: what the finding saw right after start
    submitted = time.monotonic()
    task = run_task(up)
    done = wait_terminal(up.http, task["task_id"], timeout=150)
    assert done["state"] == "succeeded", done
    assert time.monotonic() - submitted > BACKOFF_S  # it did wait for the restart
    up.back("sim", killed)
    events = [e["data"] for e in sse(up.http, f"/v1/tasks/{task['task_id']}/events?follow=false")]
    messages = [e["message"] for e in events]
    assert messages[0] == "started" and messages[1].startswith("waiting for sim/observe"), messages
    assert events[1]["data"]["waiting_for"][0] == "sim/observe"
    waited = next(e for e in events if e["message"].startswith("services live after"))
    assert waited["data"]["waited_s"] > 0 and messages[-1] == "stop"


@pytest.mark.last
def test_a_crash_loop_stops_at_the_limit_and_the_rest_stays_up(up: Up) -> None:
    """Last in the module: it leaves perception down."""
    pid = up.kill("perception")
    for _ in range(2):  # the two restarts the limit allows, each killed once it serves
        up.back("perception", pid)
        pid = up.kill("perception")
    report = "perception exited (killed by SIGKILL) and stays down: it was restarted 2 times within 600 s (max 2)"
    wait_for(lambda: report in up.proc.output(), 10, "the give-up to be reported")
    assert "perception stays down; the rest stays up" in up.proc.output()
    assert up.proc.alive() and "perception" not in child_pids(up.proc.pid)
    assert up.http.get("/healthz").status_code == 200
    ready = up.http.get("/readyz")
    assert ready.status_code == 503 and ready.json()["services"] == {
        "brain": True, "perception": False, "planner": True, "sim": True}
    assert {t["state"] for t in up.http.get("/v1/tasks").json()["data"]} == {"succeeded"}  # the records are served


def test_a_refused_configuration_is_not_restarted(tmp_path: Path) -> None:
    done = run_cli("up", "--port", str(free_port()), "--router-port", str(free_port()), "--backend", "no-such",
                   "--data-dir", str(tmp_path), env={"AGENTVLN_GATEWAY_TOKEN": TOKEN}, timeout=120)
    assert done.returncode == 1, done.stderr
    assert "brain exited (status 2) and stays down: its configuration was refused" in done.stderr
    assert "brain did not start" in done.stderr and "restarting" not in done.stderr

"""`docker compose up` as a user runs it: the project image, every container healthy, a task from
POST to its end through the published port, the Zenoh CLI through the router's port, a gateway
restart that loses no event, and `down -v` leaving nothing behind.

Debian's docker-compose (1.29) drives the file, with docker-compose.offline.yml because images
cannot be pulled here (the router is the project image running `agentvln router`). The compose
network is the test's own bridge; ports are published on 127.0.0.1 only. Container logs are kept
in test-artifacts/compose/ (or ``$AGENTVLN_TEST_ARTIFACTS``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from agentvln.shared.config import ZenohSettings
from agentvln.shared.keys import Keys
from agentvln.shared.skills import SkillClient
from agentvln.shared.zenoh_session import open_session
from tests.deploy.engine import IMAGE, build_images, docker, docker_engine, memlock_env
from tests.gateway.stack import TOKEN, TURNS, sse, submit, wait_terminal
from tests.support import BIN, REPO, free_port, wait_for

# building the images (minutes on a new machine) is part of the first test's setup
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

ARTIFACTS = Path(os.environ.get("AGENTVLN_TEST_ARTIFACTS", REPO / "test-artifacts")) / "compose"
FILES = ["-f", "docker-compose.yml", "-f", "docker-compose.offline.yml"]
SERVICES = {"router", "sim", "perception", "planner", "brain", "gateway"}
# a log line at zenoh's or Python's ERROR level, or an uncaught exception
BAD_LINE = re.compile(r"\bERROR\b|Traceback \(most recent call last\)")


@dataclass
class Compose:
    project: str
    env: dict[str, str]
    http_port: int
    router_port: int

    def run(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess[str]:
        tool = shutil.which("docker-compose")
        assert tool is not None
        done = subprocess.run([tool, "-p", self.project, *FILES, *args], capture_output=True, text=True,
                              timeout=timeout, cwd=REPO, env={**os.environ, **self.env})
        if check and done.returncode != 0:
            raise AssertionError(f"docker-compose {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")
        return done

    def containers(self) -> dict[str, str]:
        """service name -> container id, for this project's containers (running or not)."""
        out = docker("ps", "-a", "--filter", f"label=com.docker.compose.project={self.project}",
                     "--format", '{{.ID}} {{.Label "com.docker.compose.service"}}').stdout
        return {line.split()[1]: line.split()[0] for line in out.splitlines() if line.strip()}

    def health(self) -> dict[str, str]:
        found = {}
        for service, cid in self.containers().items():
            state = json.loads(docker("inspect", "--format", "{{json .State}}", cid).stdout)
            found[service] = state.get("Health", {}).get("Status", state["Status"])
        return found

    def all_healthy(self) -> bool:
        health = self.health()
        return health.keys() >= SERVICES and set(health.values()) == {"healthy"}

    def logs(self) -> dict[str, str]:
        return {service: (done := docker("logs", cid, check=False)).stdout + done.stderr
                for service, cid in self.containers().items()}

    def keep_logs(self) -> None:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        for service, text in self.logs().items():
            (ARTIFACTS / f"{service}.log").write_text(text)


@pytest.fixture(scope="module")
def compose(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Compose]:
    logs = tmp_path_factory.mktemp("docker")
    failures_before = request.session.testsfailed
    with docker_engine(logs):
        build = build_images(logs)
        size = int(docker("image", "inspect", "-f", "{{.Size}}", IMAGE).stdout)
        print(f"\nproject image {IMAGE}: {size / 1e9:.2f} GB, built in {build.seconds:.0f} s "
              f"from a {build.context_bytes / 1e6:.1f} MB context")
        # .dockerignore keeps a checkout's .venv, data and artefacts out of the build (2 GB without it)
        assert build.context_bytes < 20e6, f"build context of {build.context_bytes / 1e6:.0f} MB"
        http_port, router_port = free_port(), free_port()
        stack = Compose(project=f"agentvln-test-{uuid.uuid4().hex[:8]}", http_port=http_port, router_port=router_port,
                        env={"AGENTVLN_IMAGE": IMAGE, "AGENTVLN_GATEWAY_TOKEN": TOKEN,
                             "AGENTVLN_GATEWAY_PUBLISH": f"127.0.0.1:{http_port}",
                             "AGENTVLN_ROUTER_PUBLISH": f"127.0.0.1:{router_port}", **memlock_env()})
        failed = True
        try:
            started = time.monotonic()
            stack.run("up", "-d", timeout=600)
            wait_for(stack.all_healthy, 240, "every container to be healthy", interval=1.0)
            print(f"docker-compose up -d to every healthcheck healthy: {time.monotonic() - started:.0f} s")
            yield stack
            failed = request.session.testsfailed > failures_before
        finally:
            if failed or os.environ.get("AGENTVLN_KEEP_COMPOSE_LOGS"):
                stack.keep_logs()
            stack.run("down", "-v", "--remove-orphans", timeout=300, check=False)


@pytest.fixture(scope="module")
def http(compose: Compose) -> Iterator[httpx.Client]:
    # through the published port the gateway sees the bridge's address, not loopback: reads need the token
    with httpx.Client(base_url=f"http://127.0.0.1:{compose.http_port}", timeout=30,
                      headers={"Authorization": f"Bearer {TOKEN}"}) as client:
        yield client


@pytest.fixture(scope="module")
def skills(compose: Compose) -> Iterator[SkillClient]:
    settings = ZenohSettings(zenoh_connect=[f"tcp/127.0.0.1:{compose.router_port}"], zenoh_connect_retry=False)
    session = open_session(settings)
    try:
        yield SkillClient(session, Keys(robot="robot0"))
    finally:
        session.close()


def test_every_service_is_healthy_and_the_image_runs_unprivileged(compose: Compose) -> None:
    assert compose.all_healthy(), compose.health()
    for service, cid in compose.containers().items():
        user = docker("exec", cid, "id", "-u").stdout.strip()
        assert user != "0", f"{service} runs as root"


def test_the_dashboard_is_served_from_the_installed_package(http: httpx.Client) -> None:
    page = http.get("/")
    assert page.status_code == 200 and "AgentVLN" in page.text
    script = http.get("/static/app.js")
    assert script.status_code == 200 and "javascript" in script.headers["content-type"] and script.content


def test_a_posted_instruction_runs_to_its_end_with_events_streamed(http: httpx.Client) -> None:
    # the rules brain on the simulator's default scene, bounded so the test takes a known time
    task = submit(http, "Walk out of the bedroom and stop next to the sofa.", options={"max_steps": 40})
    events = list(sse(http, task["links"]["events"], timeout=240))
    assert [int(e["id"]) for e in events] == list(range(len(events)))
    assert events[0]["data"]["message"] == "started"
    assert events[-1]["data"]["state"] in ("succeeded", "failed")
    assert any(e["event"] == "decision" for e in events)
    record = http.get(f"/v1/tasks/{task['task_id']}").json()
    assert record["state"] == events[-1]["data"]["state"] and record["last_seq"] == len(events) - 1


def test_the_zenoh_cli_reaches_a_skill_through_the_published_router_port(compose: Compose) -> None:
    done = subprocess.run(
        [str(BIN / "zenoh"), "--mode", "client", "--connect", f"tcp/127.0.0.1:{compose.router_port}",
         "get", "-s", "agentvln/robot0/skill/perception/measure",
         "-v", '{"question": "How much free space is ahead?"}', "--decoder", "json"],
        capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "free" in done.stdout.lower() and '"answer"' in done.stdout, done.stdout


async def test_a_gateway_restart_mid_task_loses_no_event(compose: Compose, http: httpx.Client,
                                                          skills: SkillClient) -> None:
    # a task that runs until it is cancelled: the restart falls inside it however slow the machine is
    task = submit(http, "keep turning", options={"backend": "replay", "replay": [TURNS] * 1000, "max_steps": 100_000})
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] >= 2, 120, "decisions")
    compose.run("restart", "gateway", timeout=120)
    wait_for(lambda: compose.health().get("gateway") == "healthy", 120, "the gateway to be healthy again",
             interval=1.0)
    running = await skills.call("brain/get", {"task_id": task["task_id"]}, timeout=10)
    assert running["state"] == "running"
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["decisions"] > running["decisions"], 120,
             "decisions after the restart")
    assert http.delete(f"/v1/tasks/{task['task_id']}").status_code == 202  # the client carries the token
    done = wait_terminal(http, task["task_id"], timeout=240)
    assert done["state"] == "cancelled"
    brain = await skills.call("brain/events", {"task_id": task["task_id"]}, timeout=10)
    wait_for(lambda: http.get(f"/v1/tasks/{task['task_id']}").json()["last_seq"] == len(brain["events"]) - 1, 30,
             "the gateway to catch up")
    streamed = list(sse(http, f"/v1/tasks/{task['task_id']}/events"))
    assert [int(e["id"]) for e in streamed] == [e["seq"] for e in brain["events"]]
    assert [e["event"] for e in streamed] == [e["kind"] for e in brain["events"]]


@pytest.mark.last
def test_no_container_logged_an_error(compose: Compose) -> None:
    """Last in the module: every container's whole log, after the tasks above ran."""
    bad = {service: [line for line in text.splitlines() if BAD_LINE.search(line)][:5]
           for service, text in compose.logs().items()}
    bad = {service: lines for service, lines in bad.items() if lines}
    if bad:
        compose.keep_logs()
    assert not bad, bad


@pytest.mark.last
def test_down_leaves_no_container_network_or_volume(compose: Compose) -> None:
    compose.run("down", "-v", "--remove-orphans", timeout=300)
    label = f"label=com.docker.compose.project={compose.project}"
    assert docker("ps", "-aq", "--filter", label).stdout.strip() == ""
    assert docker("network", "ls", "-q", "--filter", label).stdout.strip() == ""
    assert docker("volume", "ls", "-q", "--filter", label).stdout.strip() == ""

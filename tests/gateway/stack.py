"""A whole system as real processes for the gateway tests: sim, perception, planner, brain, gateway.

The gateway runs as ``agentvln serve gateway``, the command its container runs.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import zenoh

from agentvln.services.sim.episodes import generate_split, save_episodes
from tests.conftest import Network, start_service
from tests.support import AGENTVLN, Proc, free_port, wait_for

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TURNS = "<action> TURN_LEFT TURN_LEFT TURN_LEFT TURN_LEFT"


@dataclass
class Gateway:
    net: Network
    data_dir: Path
    port: int
    log_dir: Path
    proc: Proc | None = None
    starts: int = 0
    env: dict[str, str] = field(default_factory=dict)
    wrapper: list[str] = field(default_factory=list)  # run the gateway under this (e.g. prlimit)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def db(self) -> Path:
        return self.data_dir / "gateway.sqlite3"

    def start(self) -> None:
        self.starts += 1
        env = {"AGENTVLN_GATEWAY_PORT": str(self.port), "AGENTVLN_GATEWAY_DATA_DIR": str(self.data_dir),
               "AGENTVLN_GATEWAY_TOKEN": TOKEN, "AGENTVLN_GATEWAY_SYNC_INTERVAL_S": "0.5",
               "AGENTVLN_GATEWAY_BRAIN_GRACE_S": "2", **self.env}
        self.proc = self.net.start([*self.wrapper, AGENTVLN, "serve", "gateway"],
                                   self.log_dir / f"gateway-{self.starts}.log", env)

        def ready() -> bool:
            assert self.proc is not None
            if not self.proc.alive():
                raise RuntimeError(f"gateway exited:\n{self.proc.output()}")
            try:
                return httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, 40, "the gateway to be ready", interval=0.2)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop()


def make_episodes(path: Path, scenes: int = 2, per_scene: int = 2) -> list[Any]:
    eps = [e for _, es in generate_split("val_unseen", scenes, per_scene) for e in es]
    save_episodes(path, eps)
    return eps


AUTHORITY = {"AGENTVLN_ESTOP_AUTHORITY": "gateway"}
"""The gateway is the e-stop's authority here: the body and the planner release only when it says so."""


def start_stack(network: Network, session: zenoh.Session, tmp: Path, episodes_file: Path,
                brain_env: dict[str, str] | None = None) -> dict[str, Proc]:
    return {
        "sim": start_service(network, session, "sim", "sim", 6, tmp / "sim.log",
                             env={"AGENTVLN_SIM_EPISODES_FILE": str(episodes_file), **AUTHORITY}),
        "perception": start_service(network, session, "perception", "perception", 5, tmp / "perception.log"),
        "planner": start_service(network, session, "planner", "planner", 3, tmp / "planner.log", env=AUTHORITY),
        "brain": start_service(network, session, "brain", "brain", 5, tmp / "brain.log",
                               env={"AGENTVLN_BRAIN_BACKEND": "oracle", **(brain_env or {})}),
    }


def new_gateway(network: Network, tmp: Path) -> Gateway:
    return Gateway(net=network, data_dir=tmp / "data", port=free_port(), log_dir=tmp)


@contextlib.contextmanager
def running_gateway(network: Network, tmp: Path) -> Iterator[Gateway]:
    """`agentvln serve gateway` on a free port, stopped at the end."""
    gw = new_gateway(network, tmp)
    gw.start()
    try:
        yield gw
    finally:
        gw.stop()


def small_stack(network: Network, session: zenoh.Session, tmp: Path, brain_env: dict[str, str]) -> dict[str, Proc]:
    """The services on a one-episode file (for tests that need a running system, not episodes)."""
    episodes = tmp / "val_unseen.json.gz"
    make_episodes(episodes, scenes=1, per_scene=1)
    return start_stack(network, session, tmp, episodes, brain_env=brain_env)


def sse(client: httpx.Client, path: str, headers: dict[str, str] | None = None,
        timeout: float = 120.0) -> Iterator[dict[str, Any]]:
    """Parsed Server-Sent Events (id, event, data as JSON) until the server ends the stream."""
    with client.stream("GET", path, headers={"Accept": "text/event-stream", **(headers or {})},
                       timeout=httpx.Timeout(10.0, read=timeout)) as reply:
        assert reply.status_code == 200, reply.read()
        message: dict[str, Any] = {}
        for line in reply.iter_lines():
            if not line:
                if "data" in message:
                    message["data"] = json.loads(message["data"])
                    yield message
                message = {}
            elif line.startswith(":"):
                continue
            else:
                name, _, value = line.partition(":")
                message[name] = value[1:] if value.startswith(" ") else value


def submit(client: httpx.Client, instruction: str = "turn around on the spot", **extra: Any) -> dict[str, Any]:
    reply = client.post("/v1/tasks", json={"instruction": instruction, **extra}, headers=AUTH)
    assert reply.status_code == 202, reply.text
    return reply.json()


def wait_terminal(client: httpx.Client, task_id: str, timeout: float = 90.0) -> dict[str, Any]:
    found: dict[str, Any] = {}

    def done() -> bool:
        found.update(client.get(f"/v1/tasks/{task_id}").json())
        return found["state"] in ("succeeded", "failed", "cancelled")

    wait_for(done, timeout, f"task {task_id} to end", interval=0.2)
    return found

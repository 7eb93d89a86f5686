"""Fixtures for tests that need a Zenoh network: a router process and service processes."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from agentvln.shared.config import ZenohSettings
from agentvln.shared.keys import Keys
from agentvln.shared.skills import SkillClient
from agentvln.shared.zenoh_session import open_session
from tests.support import AGENTVLN, DEMO_SERVICE, Proc, free_port, port_open, wait_for


@dataclass
class Network:
    """A router on 127.0.0.1 and the environment that points processes at it."""

    endpoint: str
    robot: str
    router: Proc
    procs: list[Proc] = field(default_factory=list)

    @property
    def env(self) -> dict[str, str]:
        """What every process started here gets. No gateway runs unless a test starts one, so the bodies
        and the planner run without an e-stop authority; tests with a gateway set ``gateway`` (stack.py)."""
        return {"AGENTVLN_ZENOH_CONNECT": self.endpoint, "AGENTVLN_ROBOT": self.robot, "AGENTVLN_ESTOP_AUTHORITY": "none"}

    @property
    def keys(self) -> Keys:
        return Keys(robot=self.robot)

    def settings(self) -> ZenohSettings:
        return ZenohSettings(zenoh_connect=[self.endpoint], robot=self.robot, zenoh_connect_retry=False)

    def start(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> Proc:
        proc = Proc(args, env={**self.env, **(env or {})}, log=log)
        self.procs.append(proc)
        return proc


def live_skill_count(session: zenoh.Session, keys: Keys, service: str) -> int:
    replies = session.liveliness().get(f"{keys.prefix}/alive/{service}/**", timeout=1.0)
    return sum(1 for r in replies if r.ok is not None)


def start_service(net: Network, session: zenoh.Session, target: str, service: str, expect: int,
                  log: Path, env: dict[str, str] | None = None) -> Proc:
    """Start ``agentvln serve`` and wait until all its skills are live."""
    proc = net.start([AGENTVLN, "serve", target], log, env)

    def ready() -> bool:
        if not proc.alive():
            raise RuntimeError(f"service exited early:\n{proc.output()}")
        return live_skill_count(session, net.keys, service) >= expect

    wait_for(ready, 120, f"{service} skills")
    return proc


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Network]:
    logs = tmp_path_factory.mktemp("logs")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Proc([AGENTVLN, "router", "--listen", endpoint], log=logs / "router.log")
    net = Network(endpoint=endpoint, robot=f"test-{uuid.uuid4().hex[:8]}", router=router)
    try:
        wait_for(lambda: port_open(port) or not router.alive(), 20, "the router to listen")
        assert router.alive(), router.output()
        yield net
    finally:
        for proc in reversed(net.procs):
            proc.stop()
        router.stop()


@pytest.fixture(scope="module")
def session(network: Network) -> Iterator[zenoh.Session]:
    s = open_session(network.settings())
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def demo(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> Proc:
    """The demo service with a 1 MiB request limit (to test oversize payloads cheaply)."""
    log = tmp_path_factory.mktemp("demo") / "demo.log"
    return start_service(network, session, DEMO_SERVICE, "demo", 5, log,
                         env={"AGENTVLN_MAX_PAYLOAD_BYTES": str(1024 * 1024)})


@pytest.fixture
def client(session: zenoh.Session, network: Network) -> SkillClient:
    return SkillClient(session, network.keys)


@pytest.hookimpl(trylast=True)  # after pytest-randomly's shuffle
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests marked ``last`` run after the rest of their module, in file order, whatever the shuffle.

    Only checks of what the whole module did (every container's log, ``docker-compose down``) carry
    the mark; every other test runs in any order.
    """
    order = {id(item): n for n, item in enumerate(items)}
    modules: dict[str, list[pytest.Item]] = {}
    for item in items:
        modules.setdefault(item.nodeid.split("::")[0], []).append(item)
    items[:] = [item for group in modules.values() for item in (
        [i for i in group if i.get_closest_marker("last") is None] +
        sorted((i for i in group if i.get_closest_marker("last") is not None),
               key=lambda i: (i.location[1] or 0, order[id(i)])))]

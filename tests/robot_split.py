"""The robot split of docs/deployment.md on one machine: a "robot" host and a "server" host.

robot (the Jetson): a router, the body (sim), perception and the planner, all clients of it.
server (the GPU server): a router, the brain (rules backend) and the gateway, clients of it.
The server's router connects to the robot's over the link: a veth pair shaped with ``tbf`` (bandwidth,
each way) and, on the robot's side, ``tests/link_relay.py`` (one-way delay, each way) in front of the
robot's router. Both routers run ``agentvln router`` with the deployment's config files
(examples/deployment/*.json5), as the recipe does; only the addresses are the test's own.
"""

from __future__ import annotations

import json
import math
import signal
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.netns import AGENTVLN, PYTHON, Host, Link, Shape, Topology
from tests.support import REPO, Proc, wait_for

CONFIGS = REPO / "examples" / "deployment"
ROUTER_PORT = 7447
RELAY_PORT = 7448
GATEWAY_PORT = 8080
TOKEN = "multihost-token-0123456789"
LINK_LEASE_MS = 500
"""The routers' lease: how long a silent link lasts before each side drops what came over it."""


@dataclass
class Split:
    """Two hosts, their routers, the link between them and the services placed on them."""

    logs: Path
    shape: Shape = field(default_factory=Shape)
    robot_name: str = field(default_factory=lambda: f"split-{uuid.uuid4().hex[:8]}")
    topo: Topology = field(default_factory=Topology)
    routers: dict[str, Proc] = field(default_factory=dict)
    services: dict[str, Proc] = field(default_factory=dict)
    starts: dict[str, int] = field(default_factory=dict)
    link: Link | None = None
    episodes_file: Path | None = None
    episode: Any = None
    deadman_s: float = 0.5
    """The body's deadman; the fault tests make it 5 s, so only the commander's loss can stop a drive in 1 s."""

    @property
    def robot(self) -> Host:
        return self.topo.hosts["robot"]

    @property
    def server(self) -> Host:
        return self.topo.hosts["server"]

    @property
    def gateway_url(self) -> str:
        return f"http://127.0.0.1:{GATEWAY_PORT}"  # inside the server's namespace

    def env(self, host: Host) -> dict[str, str]:
        """What every process on ``host`` gets: its own router on the host's loopback."""
        return {"AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{ROUTER_PORT}", "AGENTVLN_ROBOT": self.robot_name,
                "AGENTVLN_ESTOP_AUTHORITY": "gateway"}

    # -- the machines ----------------------------------------------------------------------------

    def build(self) -> None:
        """Namespaces, the link (shaped), the relay on the robot's end, a router on each host."""
        robot, server = self.topo.host("robot"), self.topo.host("server")
        self.link = self.topo.link(robot, server)
        if self.shape.rate_mbit is not None:
            self.link.shape(self.shape.rate_mbit)
        self.topo.relay(robot, f"{self.link.address(robot)}:{RELAY_PORT}", f"127.0.0.1:{ROUTER_PORT}", self.shape,
                        self.logs / "relay.log")
        self.start_router("robot")
        self.start_router("server")

    def router_args(self, role: str) -> list[str]:
        assert self.link is not None
        args = [AGENTVLN, "router", "--listen", f"tcp/127.0.0.1:{ROUTER_PORT}"]
        if role == "server":  # the server dials the robot (through the relay)
            args += ["--connect", f"tcp/{self.link.address(self.robot)}:{RELAY_PORT}"]
        return args

    def start_router(self, role: str) -> Proc:
        """``agentvln router`` with the deployment's config for ``role`` (robot: jetson-router.json5)."""
        host = self.topo.hosts[role]
        n = self.starts[f"router-{role}"] = self.starts.get(f"router-{role}", 0) + 1
        config = CONFIGS / ("jetson-router.json5" if role == "robot" else "server-router.json5")
        env = {"AGENTVLN_ZENOH_CONFIG_FILE": str(config), "AGENTVLN_ZENOH_LEASE_MS": str(LINK_LEASE_MS)}
        if role == "server":
            # the namespaces share one /dev/shm: with shared memory on at both ends, zenoh would hand
            # large messages (frames) from router to router through it, past the link and its bandwidth
            env["AGENTVLN_ZENOH_SHM"] = "off"
        proc = host.start(self.router_args(role), self.logs / f"router-{role}-{n}.log", env=env)
        self.routers[role] = proc
        wait_for(lambda: _logged(proc, "listening on"), 30, f"the {role} router to listen", interval=0.1)
        return proc

    def kill_router(self, role: str) -> None:
        """SIGKILL, as a crash: its clients and the other router notice only by the lease or a reset."""
        proc = self.routers[role]
        proc.stop(signal.SIGKILL)

    # -- the services ----------------------------------------------------------------------------

    def serve(self, host: Host, service: str, expect: int, env: dict[str, str] | None = None) -> Proc:
        proc = host.start([AGENTVLN, "serve", service], self.logs / f"{service}.log", {**self.env(host), **(env or {})})
        self.services[service] = proc
        if expect:
            self.wait_live(host, service, expect)
        return proc

    def probe(self, host: Host, *args: str, timeout: float = 90.0) -> dict[str, Any]:
        """Run ``tests/netns_probe.py`` on ``host``; its last JSON line (exit status 0 required)."""
        done = host.run([PYTHON, "-m", "tests.netns_probe", *args], timeout=timeout, env=self.env(host))
        lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
        if done.returncode != 0:
            raise RuntimeError(f"probe {args[0]} on {host.role} failed ({done.returncode}): "
                               f"{done.stdout[-2000:]}{done.stderr[-2000:]}")
        return json.loads(lines[-1]) if lines else {}

    def wait_live(self, host: Host, service: str, count: int, timeout: float = 60.0) -> None:
        self.probe(host, "live", "--service", service, "--count", str(count), "--timeout", str(timeout),
                   timeout=timeout + 30)

    def start_services(self) -> None:
        """The split: body, perception, planner on the robot; brain and gateway on the server. Each side
        also sees the other's skills (through both routers) before this returns."""
        from tests.gateway.stack import make_episodes

        self.episodes_file = self.logs / "val_unseen.json.gz"
        episodes = make_episodes(self.episodes_file, scenes=1, per_scene=4)
        self.episode = min(episodes, key=lambda e: _length(e.reference_path))  # the shortest: tests stay quick
        robot, server = self.robot, self.server
        self.serve(robot, "sim", 6, {"AGENTVLN_SIM_EPISODES_FILE": str(self.episodes_file),
                                     "AGENTVLN_SIM_DEADMAN_S": str(self.deadman_s)})
        self.serve(robot, "perception", 5)
        self.serve(robot, "planner", 3, {"AGENTVLN_PLANNER_BODY_MODE": "velocity"})
        self.serve(server, "brain", 5, {"AGENTVLN_BRAIN_BACKEND": "rules"})
        self.serve(server, "gateway", 0, {"AGENTVLN_GATEWAY_PORT": str(GATEWAY_PORT), "AGENTVLN_GATEWAY_TOKEN": TOKEN,
                                          "AGENTVLN_GATEWAY_DATA_DIR": str(self.logs / "gateway-data")})
        self.wait_across()
        self.probe(server, "ready", "--gateway", self.gateway_url, "--timeout", "60")

    def wait_across(self, timeout: float = 60.0) -> None:
        """Until each side sees the other's services through the link (after a start, a cut, a restart):
        their liveliness tokens, and an answer to a query routed across (a token and a queryable are
        separate declarations, and a router can pass on one before the other)."""
        for service, count in (("sim", 6), ("perception", 5), ("planner", 3)):
            self.wait_live(self.server, service, count, timeout)
        self.wait_live(self.robot, "brain", 5, timeout)
        skills = ("sim/observe", "sim/act", "perception/perceive", "perception/detect", "planner/navigate")
        self.probe(self.server, "answers", *(f"--skill={skill}" for skill in skills), "--timeout", str(timeout),
                   timeout=timeout + 30)

    def task_args(self, timeout: float, backend: str | None = None) -> list[str]:
        """The probe's task: the body reset to the episode's start, then its instruction."""
        return ["task", "--gateway", self.gateway_url, "--token", TOKEN, "--timeout", str(timeout),
                "--episode", str(self.episode.episode_id), *(["--backend", backend] if backend else []),
                self.episode.instruction.instruction_text]

    def task(self, timeout: float = 240.0, backend: str | None = None) -> dict[str, Any]:
        """One task through the gateway on the server, to its end: the probe's final line."""
        return self.probe(self.server, *self.task_args(timeout, backend), timeout=timeout + 30)

    def start_task(self, log: Path, timeout: float = 240.0) -> Proc:
        """The same task, followed in the background (its JSON lines in ``log``)."""
        return self.server.start([PYTHON, "-m", "tests.netns_probe", *self.task_args(timeout)], log,
                                 env=self.env(self.server))

    def watch_body(self, log: Path) -> Proc:
        """body/state as JSON lines from the robot's side, once subscribed."""
        proc = self.robot.start([PYTHON, "-m", "tests.netns_probe", "watch"], log, env=self.env(self.robot))
        wait_for(lambda: _logged(proc, '"ready"'), 60, "the body watcher", interval=0.1)
        return proc

    def dead(self) -> list[str]:
        """Services or routers that exited (a multi-host fault must not kill any)."""
        return [name for name, proc in {**self.services, **{f"router-{k}": v for k, v in self.routers.items()}}.items()
                if not proc.alive()]

    def close(self) -> list[str]:
        """Everything removed; the namespaces left behind (``Topology.close``)."""
        return self.topo.close()


def _length(path: list[list[float]]) -> float:
    return sum(math.dist(a, b) for a, b in zip(path, path[1:], strict=False))


def _logged(proc: Proc, text: str) -> bool:
    if not proc.alive():
        raise RuntimeError(f"exited early:\n{proc.output()[-3000:]}")
    return text in proc.output()


def json_lines(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("{"):
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
    return out

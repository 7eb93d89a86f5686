"""An evaluator's host and K body hosts on one machine (network namespaces), for ``agentvln eval --connect``.

"eval" runs a router listening on every address of its namespace; each body host ``body-<x>`` runs a
router that dials the evaluator's over a veth of its own (``agentvln router --connect``, the
deployment's server-router config: retried), and one whole robot - sim, perception, planner, brain -
under ``AGENTVLN_ROBOT=body-<x>``, all clients of the body's own router. No sim is told of an episode
file: ``agentvln eval`` sends each episode in ``sim/reset``. Every router's lease is 500 ms, so a lost
host is noticed within about a second. ``close`` ends every process by pid and removes the namespaces.
"""

from __future__ import annotations

import string
from dataclasses import dataclass, field
from pathlib import Path

from tests.netns import AGENTVLN, PYTHON, Host, Topology
from tests.support import REPO, Proc, wait_for

PORT = 7447
LEASE_MS = "500"
SKILLS = {"sim": 6, "perception": 5, "planner": 3, "brain": 5}
"""Each service's skill count: a body is ready once the evaluator's host sees all of them."""


def env(robot: str) -> dict[str, str]:
    """What a process gets: its host's own router, the robot it serves (or asks about)."""
    return {"AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{PORT}", "AGENTVLN_ROBOT": robot,
            "AGENTVLN_ESTOP_AUTHORITY": "none", "AGENTVLN_LOG_LEVEL": "WARNING"}


def _logged(proc: Proc, text: str) -> bool:
    if not proc.alive():
        raise RuntimeError(f"exited early:\n{proc.output()[-3000:]}")
    return text in proc.output()


@dataclass
class Bodies:
    """The evaluator's host and ``count`` body hosts (robots body-a, body-b, ...)."""

    logs: Path
    count: int = 2
    topo: Topology = field(default_factory=Topology)
    procs: dict[str, list[Proc]] = field(default_factory=dict)

    @property
    def robots(self) -> list[str]:
        return [f"body-{string.ascii_lowercase[i]}" for i in range(self.count)]

    @property
    def evaluator(self) -> Host:
        return self.topo.hosts["eval"]

    def build(self) -> None:
        """Namespaces, links, routers and services; returns once the evaluator sees every robot's skills."""
        evaluator = self.topo.host("eval")
        self._router(evaluator, None)
        for robot in self.robots:
            host = self.topo.host(robot)
            link = self.topo.link(evaluator, host)
            procs = [self._router(host, f"tcp/{link.address(evaluator)}:{PORT}")]
            for service in SKILLS:
                procs.append(host.start([AGENTVLN, "serve", service], self.logs / f"{robot}-{service}.log", env(robot)))
            self.procs[robot] = procs
        for robot in self.robots:
            self.wait_live(robot)

    def _router(self, host: Host, connect: str | None) -> Proc:
        args = [AGENTVLN, "router", "--listen", f"tcp/{'0.0.0.0' if connect is None else '127.0.0.1'}:{PORT}"]
        extra = {"AGENTVLN_ZENOH_LEASE_MS": LEASE_MS}
        if connect is not None:
            args += ["--connect", connect]
            extra |= {"AGENTVLN_ZENOH_CONFIG_FILE": str(REPO / "examples" / "deployment" / "server-router.json5"),
                      # the namespaces share /dev/shm: no shared memory between hosts' routers (robot_split.py)
                      "AGENTVLN_ZENOH_SHM": "off"}
        proc = host.start(args, self.logs / f"router-{host.role}.log", extra)
        wait_for(lambda: _logged(proc, "listening on"), 60, f"the {host.role} router to listen", interval=0.1)
        return proc

    def wait_live(self, robot: str) -> None:
        """Until the evaluator's host sees every skill of ``robot`` (through both routers)."""
        for service, count in SKILLS.items():
            done = self.evaluator.run([PYTHON, "-m", "tests.netns_probe", "live", "--service", service, "--count",
                                       str(count), "--timeout", "240"], timeout=300, env=env(robot))
            if done.returncode != 0:
                raise RuntimeError(f"{robot}/{service} not seen from the evaluator: {done.stdout}{done.stderr}")

    def eval_args(self, episodes: Path, out: Path, robots: list[str] | None = None,
                  extra: tuple[str, ...] = ()) -> list[str]:
        """``agentvln eval --connect`` on the evaluator's host over ``robots`` (all by default), oracle brain."""
        return [AGENTVLN, "eval", "--connect", f"tcp/127.0.0.1:{PORT}", "--robots", ",".join(robots or self.robots),
                "--episodes", str(episodes), "--brain", "oracle", "--out", str(out), "--plots", "0", *extra]

    def close(self) -> list[str]:
        """Everything removed; the namespaces left behind (``Topology.close``)."""
        return self.topo.close()

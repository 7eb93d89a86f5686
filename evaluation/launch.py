"""Starts what an evaluation runs on: a router and, per worker, one robot's sim, perception,
planner and brain, as the same `agentvln` commands docker compose and `agentvln up` run.

A process that dies is restarted before the next episode of its robot, so one crash costs one
episode, not the run.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from agentvln.shared.processes import ChildProcess

log = logging.getLogger(__name__)
SERVICES = ("sim", "perception", "planner", "brain")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LocalStack:
    """A router on 127.0.0.1 and ``workers`` robots (eval0, eval1, ...) with their services."""

    workers: int
    logs: Path
    env: dict[str, str]
    endpoint: str = ""
    robots: list[str] = field(default_factory=list)
    procs: dict[str, ChildProcess] = field(default_factory=dict)

    def __enter__(self) -> LocalStack:
        self.logs.mkdir(parents=True, exist_ok=True)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        exe = [sys.executable, "-m", "agentvln.cli"]
        # no gateway here: the services run without an e-stop authority (docs/security.md, "E-stop authority")
        base = {**os.environ, "AGENTVLN_ESTOP_AUTHORITY": "none", **self.env, "AGENTVLN_ZENOH_CONNECT": self.endpoint,
                "AGENTVLN_LOG_LEVEL": os.environ.get("AGENTVLN_LOG_LEVEL", "WARNING")}
        router = ChildProcess("router", [*exe, "router", "--listen", self.endpoint], base, self.logs / "router.log")
        router.start()
        self.procs["router"] = router
        time.sleep(0.5)
        self.robots = [f"eval{i}" for i in range(self.workers)]
        for robot in self.robots:
            for name in SERVICES:
                proc = ChildProcess(f"{robot}/{name}", [*exe, "serve", name], {**base, "AGENTVLN_ROBOT": robot},
                               self.logs / f"{robot}-{name}.log")
                proc.start()
                self.procs[proc.name] = proc
        return self

    def revive(self, robot: str) -> list[str]:
        """Restart the robot's dead processes (and the router); the names restarted."""
        restarted = []
        for key in ("router", *(f"{robot}/{n}" for n in SERVICES)):
            proc = self.procs[key]
            if not proc.alive():
                log.warning("%s died (exit %s); restarting it", key, proc.returncode)
                proc.start()
                restarted.append(key)
        return restarted

    def __exit__(self, *exc: object) -> None:
        for proc in reversed(list(self.procs.values())):
            with contextlib.suppress(Exception):
                proc.stop()

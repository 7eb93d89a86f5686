"""Hosts on one machine: network namespaces joined by veth pairs, with shaped links and a router each.

Each ``Host`` is a namespace of its own (``avln-<pid>-<role>``) with its loopback up; a ``Link``
is a veth pair between two of them on a /24 of its own under 10.203.0.0/16 (addresses that exist
only inside these namespaces: the host's own interfaces and its loopback services are never
touched). Bandwidth is ``tc tbf`` on both ends of the veth; delay and jitter come from
``tests/link_relay.py`` (this kernel has no ``netem``). ``Topology.close`` ends every process it
started (by pid) and deletes the namespaces, which deletes their veths: call it in a finaliser.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import BaseModel, Field

from tests.support import BIN, REPO, Proc, wait_for

PYTHON = sys.executable
AGENTVLN = str(BIN / "agentvln")
SUBNET = "10.203"


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can): root and ``ip`` / ``tc`` are needed."""
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"`{tool}` (iproute2) is not installed"
    return None


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(list(args), capture_output=True, text=True, timeout=30)
    if check and result.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {result.stderr.strip() or result.stdout.strip()}")
    return result


class Shape(BaseModel):
    """What a link does to traffic: bandwidth (tbf, each direction) and one-way delay (the relay)."""

    rate_mbit: float | None = Field(default=100.0, gt=0)
    delay_ms: float = Field(default=5.0, ge=0)
    jitter_ms: float = Field(default=0.0, ge=0)


@dataclass
class Host:
    """One namespace: a machine of the deployment (the robot's Jetson, the GPU server, ...)."""

    role: str
    ns: str
    procs: list[Proc] = field(default_factory=list)

    def command(self, args: Sequence[str]) -> list[str]:
        """``args`` run inside this namespace (``ip netns exec`` execs it: the pid is the command's)."""
        return ["ip", "netns", "exec", self.ns, *args]

    def start(self, args: Sequence[str], log: Path, env: dict[str, str] | None = None) -> Proc:
        proc = Proc(self.command(args), env=env, log=log)
        self.procs.append(proc)
        return proc

    def run(self, args: Sequence[str], timeout: float = 60.0,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        return subprocess.run(self.command(args), capture_output=True, text=True, timeout=timeout, cwd=REPO,
                              env={**os.environ, **(env or {})})


@dataclass
class Link:
    """A veth pair between two hosts; ``a`` has ``.1``, ``b`` has ``.2`` of the link's /24."""

    a: Host
    b: Host
    index: int
    dev_a: str
    dev_b: str

    def address(self, host: Host) -> str:
        return f"{SUBNET}.{self.index}.{1 if host is self.a else 2}"

    def dev(self, host: Host) -> str:
        return self.dev_a if host is self.a else self.dev_b

    def set_up(self, up: bool) -> None:
        """Cut (both ends down, as a dropped radio link: no RST, nothing more arrives) or restore it."""
        state = "up" if up else "down"
        for host in (self.a, self.b):
            sh("ip", "-n", host.ns, "link", "set", self.dev(host), state)

    def shape(self, rate_mbit: float) -> None:
        """A token bucket on both ends: ``rate_mbit`` each way, a 5 ms burst, at most 50 ms queued."""
        burst = max(int(rate_mbit * 1e6 / 8 * 0.005), 16 * 1024)
        for host in (self.a, self.b):
            sh("ip", "netns", "exec", host.ns, "tc", "qdisc", "replace", "dev", self.dev(host), "root", "tbf",
               "rate", f"{rate_mbit:g}mbit", "burst", str(burst), "latency", "50ms")


@dataclass
class Topology:
    """Namespaces and links made by this process; ``close()`` removes them all."""

    tag: str = field(default_factory=lambda: f"avln-{os.getpid()}")
    hosts: dict[str, Host] = field(default_factory=dict)
    links: list[Link] = field(default_factory=list)

    def host(self, role: str) -> Host:
        ns = f"{self.tag}-{role}"
        sh("ip", "netns", "add", ns)
        host = self.hosts[role] = Host(role=role, ns=ns)
        sh("ip", "-n", ns, "link", "set", "lo", "up")
        return host

    def link(self, a: Host, b: Host) -> Link:
        index = 10 + len(self.links)
        short = self.tag.removeprefix("avln-")[-7:]
        link = Link(a=a, b=b, index=index, dev_a=f"av{short}{index}a", dev_b=f"av{short}{index}b")
        sh("ip", "link", "add", link.dev_a, "netns", a.ns, "type", "veth", "peer", "name", link.dev_b, "netns", b.ns)
        self.links.append(link)
        for host in (a, b):
            sh("ip", "-n", host.ns, "addr", "add", f"{link.address(host)}/24", "dev", link.dev(host))
            sh("ip", "-n", host.ns, "link", "set", link.dev(host), "up")
        return link

    def relay(self, host: Host, listen: str, to: str, shape: Shape, log: Path) -> Proc:
        """The delaying relay inside ``host``, once it accepts connections."""
        proc = host.start([PYTHON, "-m", "tests.link_relay", "--listen", listen, "--to", to,
                           "--delay-ms", str(shape.delay_ms), "--jitter-ms", str(shape.jitter_ms)], log)
        wait_for(lambda: _said(proc, "listening"), 30, f"the relay in {host.role} to listen", interval=0.1)
        return proc

    def close(self) -> list[str]:
        """Every process by its pid (last started first), then every namespace (their veths go with them).
        Returns this topology's namespaces still present afterwards (none, unless a removal failed)."""
        for host in self.hosts.values():
            for proc in reversed(host.procs):
                with contextlib.suppress(Exception):
                    proc.stop(signal.SIGTERM, timeout=10)
        for host in self.hosts.values():
            sh("ip", "netns", "del", host.ns, check=False)
        self.hosts.clear()
        self.links.clear()
        return leftovers(self.tag)


def _said(proc: Proc, text: str) -> bool:
    if not proc.alive():
        raise RuntimeError(f"exited early:\n{proc.output()}")
    return text in proc.output()



def leftovers(tag: str) -> list[str]:
    """Namespaces of ``tag`` still present (none after ``close``)."""
    names = sh("ip", "netns", "list").stdout.split("\n")
    return [line.split()[0] for line in names if line.startswith(f"{tag}-")]

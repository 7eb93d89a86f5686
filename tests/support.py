"""Helpers for tests that run real processes: a router, services, CLIs - all on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
AGENTVLN = str(BIN / "agentvln")
DEMO_SERVICE = f"{REPO / 'examples' / 'demo_service.py'}:SERVICE"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_for(predicate: Callable[[], bool], timeout: float, what: str, interval: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


class Proc:
    """A child process we started; stopped by its own pid, never by name."""

    def __init__(self, args: Sequence[str], env: dict[str, str] | None = None, log: Path | None = None) -> None:
        self.args = list(args)
        self.log_path = log
        out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115 - closed in stop()
        self._out = out
        self.popen = subprocess.Popen(self.args, env={**os.environ, **(env or {})}, stdout=out,
                                      stderr=subprocess.STDOUT, cwd=REPO)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.alive():
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        if self._out is not subprocess.DEVNULL:
            self._out.close()
        return self.popen.returncode

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 60.0,
            stdin: bytes | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([AGENTVLN, *args], env={**os.environ, **(env or {})}, capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, input=stdin.decode() if stdin else None)


async def wait_task(client, task_id: str, timeout: float = 120.0) -> dict:  # noqa: ANN001 - a SkillClient
    """Poll the brain until a task is no longer queued or running."""
    import asyncio

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        task = await client.call("brain/get", {"task_id": task_id}, timeout=10)
        if task["state"] not in ("queued", "running"):
            return task
        await asyncio.sleep(0.2)
    raise TimeoutError(f"task {task_id} did not finish in {timeout} s")


class TaskEvents:
    """Collects every task event of a robot while in use: ``with TaskEvents(session, keys, settings) as events:``.

    ``settings`` reach the same router. Before any event can be missed, a second session there puts on a
    probe key until a probe subscriber of this session, declared after the events subscriber, has it: the
    router takes one session's declarations in order, so the events subscription is known there too (a put
    that reaches the router before a subscription is dropped). The probe key is outside the task events,
    so no service sees it.
    """

    def __init__(self, session, keys, settings) -> None:  # noqa: ANN001 - zenoh.Session, Keys, ZenohSettings
        self.session, self.keys, self.settings = session, keys, settings
        self.events: list = []
        self.probed = False

    def __enter__(self) -> list:
        from agentvln.shared.contracts.brain import TaskEvent
        from agentvln.shared.zenoh_session import open_session

        self._sub = self.session.declare_subscriber(
            self.keys.all_task_events, lambda s: self.events.append(TaskEvent.model_validate_json(s.payload.to_bytes())))
        key = f"{self.keys.prefix}/test-probe/{os.getpid()}-{time.monotonic_ns()}"
        probe = self.session.declare_subscriber(key, lambda s: setattr(self, "probed", True))
        other = open_session(self.settings)
        try:
            def probed() -> bool:
                other.put(key, b"")
                return self.probed

            wait_for(probed, 30, "the task-event subscription to reach the router", interval=0.05)
        finally:
            other.close()
            probe.undeclare()
        return self.events

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.3)  # the last events in flight
        self._sub.undeclare()


def waiting_for_router(proc: Proc) -> bool:
    """True once ``proc`` is inside ``zenoh.open``: zenoh starts its runtime threads (net-0, app-0)
    there, after ``run_service`` installed the stop signals - so a signal now is the case under test."""
    if not proc.alive():
        raise RuntimeError(f"exited early:\n{proc.output()}")
    if not Path("/proc/self/task").is_dir():  # not Linux: give it time to get there
        time.sleep(1.0)
        return True
    names = set()
    for comm in Path(f"/proc/{proc.pid}/task").glob("*/comm"):
        try:
            names.add(comm.read_text().strip())
        except OSError:  # a thread that just ended
            pass
    return "net-0" in names


def stop_while_waiting_for_router(proc: Proc, sig: int, what: str,
                                  before: Callable[[], None] | None = None) -> tuple[int, float, str]:
    """Wait until ``proc`` is inside ``zenoh.open`` (``waiting_for_router``), run ``before``, send
    ``sig`` and wait for the exit: (exit code, seconds from signal to exit, output). A process still
    running when a check fails is ended by its pid."""
    try:
        wait_for(lambda: waiting_for_router(proc), 30, what)
        time.sleep(0.3)  # well inside the connect retries
        if before is not None:
            before()
        stopped = time.monotonic()
        proc.popen.send_signal(sig)
        code = proc.popen.wait(10)
        took = time.monotonic() - stopped
    finally:
        proc.stop()  # only if the checks above failed: ends what is still running
    return code, took, proc.output()

"""`Supervisor` (what `agentvln up` restarts its children with) on real child processes: a death is
restarted after its backoff, a crash loop stops at the limit and is reported, a refused configuration
is not retried, and a child that stayed up long enough starts again from the first delay."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from agentvln.shared.processes import ChildProcess, RestartPolicy, Supervisor, describe_exit
from tests.support import wait_for


class Clock:
    """The supervisor's clock, moved by the test: backoffs and windows without waiting for them."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def child(tmp_path: Path, code: str, name: str = "svc") -> ChildProcess:
    return ChildProcess(name, [sys.executable, "-c", code], {}, tmp_path / f"{name}.log")


def dead(c: ChildProcess) -> bool:
    return c.popen is not None and c.popen.poll() is not None


def test_a_dead_child_is_restarted_after_its_backoff_and_the_reason_is_reported(tmp_path: Path) -> None:
    sleeper = child(tmp_path, "import time; print('serving', flush=True); time.sleep(60)")
    reports: list[str] = []
    clock = Clock()
    policy = RestartPolicy(max_restarts=3, window_s=60, backoff_s=1, backoff_max_s=30)
    supervisor = Supervisor([sleeper], policy, reports.append, clock=clock)
    sleeper.start()
    try:
        first = sleeper.popen
        assert first is not None
        wait_for(lambda: "serving" in sleeper.log_path.read_text(), 20, "the child's output")
        assert supervisor.poll() == [] and not reports  # alive: nothing to do
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        assert supervisor.poll() == []
        (report,) = reports
        assert report.startswith("svc exited (killed by SIGKILL); restarting it in 1.0 s (restart 1 of at most 3")
        clock.now += 0.5
        supervisor.poll()
        assert sleeper.popen is first  # still backing off
        clock.now += 0.6
        supervisor.poll()
        assert sleeper.popen is not first and sleeper.alive()
        assert supervisor.restarts("svc") == 1
        wait_for(lambda: sleeper.log_path.read_text().count("serving") == 2, 20, "the restarted child's output")
        assert "agentvln up: restart 1 of at most 3 within 60 s" in sleeper.log_path.read_text()
    finally:
        sleeper.stop()


def test_a_crash_loop_stops_at_the_limit_and_is_reported(tmp_path: Path) -> None:
    crasher = child(tmp_path, "import sys; print('boom', flush=True); sys.exit(1)")
    reports: list[str] = []
    clock = Clock()
    policy = RestartPolicy(max_restarts=2, window_s=60, backoff_s=1, backoff_max_s=1.5)
    supervisor = Supervisor([crasher], policy, reports.append, clock=clock)
    crasher.start()
    gave_up: list[str] = []
    try:
        for _ in range(4):
            wait_for(lambda: dead(crasher), 20, "the child to exit")
            gave_up += supervisor.poll()
            clock.now += 2  # past any backoff, well inside the window
            supervisor.poll()
        assert gave_up == ["svc"] and supervisor.given_up == ["svc"]
        assert len(reports) == 3 and all(r.startswith("svc exited (status 1)") for r in reports)
        assert "restarting it in 1.0 s" in reports[0] and "restarting it in 1.5 s" in reports[1]  # doubled, capped
        assert "stays down: it was restarted 2 times within 60 s (max 2)" in reports[2] and "boom" in reports[2]
        assert "giving up" in crasher.log_path.read_text()
        clock.now += 120
        assert supervisor.poll() == [] and not crasher.alive()  # given up stays given up
    finally:
        crasher.stop()


def test_a_refused_configuration_is_not_restarted_and_a_steady_child_starts_over(tmp_path: Path) -> None:
    refused = child(tmp_path, "import sys; sys.exit(2)", "bad")
    flaky = child(tmp_path, "import sys; sys.exit(1)", "flaky")
    reports: list[str] = []
    clock = Clock()
    supervisor = Supervisor([refused, flaky], RestartPolicy(max_restarts=1, window_s=10, backoff_s=1), reports.append,
                            clock=clock)
    refused.start()
    flaky.start()
    try:
        wait_for(lambda: dead(refused) and dead(flaky), 20, "both children to exit")
        assert supervisor.poll() == ["bad"]
        assert "bad exited (status 2) and stays down: its configuration was refused" in reports[0]
        for _ in range(3):  # each death more than a window after the last restart: always the first delay
            clock.now += 1.1
            supervisor.poll()
            wait_for(lambda: dead(flaky), 20, "the child to exit")
            clock.now += 11
            assert supervisor.poll() == []
        assert supervisor.given_up == ["bad"] and all("restarting it in 1.0 s (restart 1 " in r for r in reports[1:])
    finally:
        refused.stop()
        flaky.stop()


def test_the_policy_is_checked_and_exits_are_described() -> None:
    with pytest.raises(ValidationError):
        RestartPolicy(backoff_s=10, backoff_max_s=1)
    with pytest.raises(ValidationError):
        RestartPolicy(max_restarts=-1)
    assert RestartPolicy(backoff_s=0.5, backoff_max_s=3).delay(0) == 0.5
    assert RestartPolicy(backoff_s=0.5, backoff_max_s=3).delay(10_000) == 3
    assert describe_exit(-9) == "killed by SIGKILL" and describe_exit(1) == "status 1" and describe_exit(None)

"""Zenoh shared memory and the memory-lock limit: a process that may not lock zenoh's pools (Docker's
default 8 MiB, no CAP_IPC_LOCK) turns shared memory off with one warning instead of zenoh's ERROR
per connection, and large messages still arrive."""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys

import pytest

from agentvln.shared import zenoh_session
from agentvln.shared.config import ZenohSettings
from tests.support import free_port

DOCKER_DEFAULT_MEMLOCK = 8 * 1024 * 1024

# A router and two clients in one process; one client puts 1 MiB messages until the other has one.
SCRIPT = """
import sys, time
from agentvln.shared.config import ZenohSettings
from agentvln.shared.zenoh_session import open_session
endpoint = sys.argv[1]
router = open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=[endpoint], zenoh_connect=[]))
sender = open_session(ZenohSettings(zenoh_connect=[endpoint], zenoh_connect_retry=False))
receiver = open_session(ZenohSettings(zenoh_connect=[endpoint], zenoh_connect_retry=False))
got = []
sub = receiver.declare_subscriber("shm-test/frame", lambda s: got.append(len(s.payload.to_bytes())))
deadline = time.monotonic() + 30
while not got and time.monotonic() < deadline:
    sender.put("shm-test/frame", bytes(1 << 20))
    time.sleep(0.05)
print("received", got[0] if got else 0, flush=True)
sub.undeclare()
for s in (receiver, sender, router):
    s.close()
"""


def run_limited(shm: str) -> subprocess.CompletedProcess[str]:
    """The script under Docker's default lock limit and without CAP_IPC_LOCK (as in a container)."""
    if shutil.which("prlimit") is None:
        pytest.skip("prlimit (util-linux) is not installed")
    prefix = ["prlimit", f"--memlock={DOCKER_DEFAULT_MEMLOCK}:{DOCKER_DEFAULT_MEMLOCK}"]
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("setpriv (util-linux) is not installed")
        prefix += ["setpriv", "--bounding-set=-ipc_lock"]  # root would ignore the limit
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return subprocess.run([*prefix, sys.executable, "-c", SCRIPT, endpoint], capture_output=True, text=True,
                          timeout=90, env={**os.environ, "AGENTVLN_ZENOH_SHM": shm})


def test_auto_turns_shared_memory_off_under_a_small_lock_limit_and_messages_still_arrive() -> None:
    done = run_limited("auto")
    assert done.returncode == 0, done.stderr
    assert "received 1048576" in done.stdout
    assert "zenoh shared memory off" in done.stderr and "RLIMIT_MEMLOCK" in done.stderr
    assert "ERROR" not in done.stdout + done.stderr, done.stdout + done.stderr  # zenoh logs to stdout


def test_forcing_it_on_under_that_limit_is_what_zenoh_logs_an_error_for() -> None:
    """The condition auto avoids is real: zenoh mlock()s its pool and fails with ENOMEM."""
    done = run_limited("on")
    assert "received 1048576" in done.stdout, done.stderr
    assert "ERROR" in done.stdout and "Unable to create POSIX shm segment" in done.stdout


def test_the_budget_counts_the_capability_and_raises_the_soft_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int]] = []
    monkeypatch.setattr(zenoh_session, "_has_capability", lambda bit: False)
    monkeypatch.setattr(resource, "getrlimit", lambda which: (64 * 1024, 128 * 1024 * 1024))
    monkeypatch.setattr(resource, "setrlimit", lambda which, limits: calls.append(limits))
    assert zenoh_session.memlock_budget_bytes() == 128 * 1024 * 1024 and calls == [(128 * 1024 * 1024,) * 2]
    monkeypatch.setattr(resource, "getrlimit", lambda which: (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    assert zenoh_session.memlock_budget_bytes() is None
    monkeypatch.setattr(resource, "getrlimit", lambda which: (1024, 1024))
    monkeypatch.setattr(zenoh_session, "_has_capability", lambda bit: True)
    assert zenoh_session.memlock_budget_bytes() is None  # CAP_IPC_LOCK: the limit does not apply


def test_explicit_settings_win_over_the_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    try:
        monkeypatch.setattr(zenoh_session, "memlock_budget_bytes", lambda: 1024)
        zenoh_session._shm_fits.cache_clear()
        assert zenoh_session.shm_enabled(ZenohSettings(zenoh_shm="on"))
        assert not zenoh_session.shm_enabled(ZenohSettings(zenoh_shm="off"))
        assert not zenoh_session.shm_enabled(ZenohSettings(zenoh_shm="auto"))
        zenoh_session._shm_fits.cache_clear()
        monkeypatch.setattr(zenoh_session, "memlock_budget_bytes", lambda: None)
        assert zenoh_session.shm_enabled(ZenohSettings(zenoh_shm="auto"))
    finally:
        zenoh_session._shm_fits.cache_clear()  # later tests decide with the real limit

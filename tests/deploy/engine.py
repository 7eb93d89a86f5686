"""A Docker engine for the container tests: the one already running, or a ``dockerd`` we start.

Images cannot be pulled here, so the project image is built on a Debian base made from Debian's
packages (docker/build-debian-base.sh) unless ``AGENTVLN_TEST_BASE_IMAGE`` names another one.
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support import REPO, Proc, wait_for

BASE_IMAGE = os.environ.get("AGENTVLN_TEST_BASE_IMAGE", "agentvln-base:bookworm")
IMAGE = os.environ.get("AGENTVLN_TEST_IMAGE", "agentvln:ci")


def unavailable(reason: str) -> None:
    """Skip on a developer's machine; in CI a missing engine is a failure, not a skip."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason}; .ci/run installs docker.io and debootstrap and runs as root")
    pytest.skip(reason)


def docker(*args: str, timeout: float = 120, check: bool = True, env: dict[str, str] | None = None,
           cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env={**os.environ, **(env or {})})
    if check and done.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return done


def _engine_answers() -> bool:
    try:
        return subprocess.run(["docker", "info"], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@contextmanager
def docker_engine(log_dir: Path) -> Iterator[None]:
    """Use a running engine, or start ``dockerd`` and stop it (by its pid) afterwards."""
    if shutil.which("docker") is None:
        unavailable("no docker client (Debian's docker.io)")
    if _engine_answers():
        yield
        return
    if shutil.which("dockerd") is None or os.geteuid() != 0:
        unavailable("no Docker engine running, and dockerd cannot be started here (needs docker.io and root)")
    daemon = Proc(["dockerd"], log=log_dir / "dockerd.log")
    try:
        try:
            wait_for(lambda: _engine_answers() or not daemon.alive(), 90, "dockerd to answer", interval=0.5)
        except TimeoutError:
            pytest.fail(f"dockerd did not answer in 90 s:\n{daemon.output()[-3000:]}")
        if not daemon.alive():
            pytest.fail(f"dockerd exited:\n{daemon.output()[-3000:]}")
        yield
    finally:
        daemon.stop(timeout=30)


@dataclass
class Build:
    seconds: float
    context_bytes: float


def _context_bytes(output: str) -> float:
    """The build context's size from the legacy builder's "Sending build context ... 1.04MB"."""
    found = re.findall(r"Sending build context to Docker daemon\s+([\d.]+)\s*([kKMG]?B)", output)
    assert found, "the build did not report its context size"
    number, unit = found[-1]  # the progress line is rewritten in place; the last figure is the total
    return float(number) * {"B": 1, "kB": 1e3, "KB": 1e3, "MB": 1e6, "GB": 1e9}[unit]


def build_images(log_dir: Path) -> Build:
    """Build the base (once per machine: it stays in the engine's cache) and the project image;
    report how long the project image took (cached layers make a rebuild quick) and its context."""
    if docker("image", "inspect", BASE_IMAGE, check=False).returncode != 0:
        if shutil.which("debootstrap") is None:
            unavailable("no debootstrap to build the Debian base image")
        done = subprocess.run(["bash", str(REPO / "docker" / "build-debian-base.sh"), BASE_IMAGE],
                              capture_output=True, text=True, timeout=900, cwd=REPO)
        (log_dir / "base-image.log").write_text(done.stdout + done.stderr)
        assert done.returncode == 0, done.stdout + done.stderr
    start = time.monotonic()
    done = docker("build", "--network", "host", "--build-arg", f"BASE_IMAGE={BASE_IMAGE}", "-t", IMAGE, ".",
                  timeout=1500, check=False)
    (log_dir / "image-build.log").write_text(done.stdout + done.stderr)
    assert done.returncode == 0, done.stdout[-5000:] + done.stderr[-5000:]
    return Build(seconds=time.monotonic() - start, context_bytes=_context_bytes(done.stdout + done.stderr))


def memlock_env() -> dict[str, str]:
    """``AGENTVLN_MEMLOCK`` for an engine that may not lift the memory-lock limit (a sandboxed
    dockerd without CAP_SYS_RESOURCE): its own hard limit, so containers start and the services
    turn zenoh shared memory off themselves. Empty where the compose default (-1) works."""
    probe = docker("run", "--rm", "--ulimit", "memlock=-1:-1", "--entrypoint", "true", IMAGE, check=False)
    if probe.returncode == 0:
        return {}
    assert "rlimit" in probe.stderr, probe.stderr
    hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)[1]
    return {"AGENTVLN_MEMLOCK": str(hard)}

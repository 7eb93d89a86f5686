"""The containers' health probe (python -m agentvln.shared.probe) against a real router and service."""

from __future__ import annotations

import subprocess
import sys

from agentvln.shared import config, probe
from tests.conftest import Network
from tests.support import free_port


def run_probe(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agentvln.shared.probe", *args], capture_output=True, text=True,
                          timeout=60, env={"PATH": "/usr/bin:/bin", **env})


def test_a_live_skill_passes_and_a_missing_one_fails(network: Network, demo) -> None:  # noqa: ANN001 - Proc
    assert run_probe("demo/add", env=network.env).returncode == 0
    missing = run_probe("demo/nope", "1", env=network.env)
    assert missing.returncode == 1 and "no describe reply" in missing.stderr
    other_robot = run_probe("demo/add", "1", env={**network.env, "AGENTVLN_ROBOT": "someone-else"})
    assert other_robot.returncode == 1


def test_no_router_and_bad_arguments_fail_clearly() -> None:
    nobody = run_probe("demo/add", "1", env={"AGENTVLN_ZENOH_CONNECT": f"tcp/127.0.0.1:{free_port()}"})
    assert nobody.returncode == 1 and nobody.stderr.strip()
    for args in ([], ["demo"], ["a/b/c"], ["demo/add", "1", "2"]):
        assert run_probe(*args, env={}).returncode == 2
    assert run_probe("demo/add", "soon", env={}).returncode == 1  # not a number
    assert run_probe("demo/a*", "1", env={}).returncode == 1  # not a key segment


def test_its_default_router_is_the_settings_default() -> None:
    assert probe.DEFAULT_ROUTER == config.DEFAULT_ROUTER

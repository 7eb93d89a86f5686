"""The install, the import root and the container files stay true to each other."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

import agentvln.cli
import agentvln.services
import agentvln.shared
from agentvln.cli.serve import SERVICES, load_service
from tests.support import REPO

COMPOSE = REPO / "docker-compose.yml"


def test_folders_map_onto_the_agentvln_import_root() -> None:
    assert Path(agentvln.shared.__file__).parent == REPO / "shared"
    assert Path(agentvln.services.__file__).parent == REPO / "services"
    assert Path(agentvln.cli.__file__).parent == REPO / "cli"


def test_every_service_folder_has_a_readme() -> None:
    for folder in ("brain", "perception", "planner", "gateway", "sim"):
        assert (REPO / "services" / folder / "README.md").is_file(), folder


def test_dockerfile_copies_every_package_folder() -> None:
    text = (REPO / "Dockerfile").read_text()
    setup = (REPO / "setup.py").read_text()
    folders = re.findall(r'"(\w+)": "agentvln\.', setup)
    assert folders, "setup.py maps no folders"
    for folder in folders:
        assert re.search(rf"^COPY {folder} {folder}$", text, re.M), f"Dockerfile does not copy {folder}/"


def test_compose_commands_are_runnable_here() -> None:
    """Each container runs `agentvln <command>`; the same command must resolve in this checkout."""
    compose = yaml.safe_load(COMPOSE.read_text())
    for name, service in compose["services"].items():
        command = service["command"]
        if command[0] == "serve":
            target = command[1]
            if ":" in target and target.split(":")[0].endswith(".py"):
                target = str(REPO / target.split(":")[0]) + ":" + target.split(":")[1]
            assert load_service(target).skills, name
        else:
            assert command[0] == "router", f"{name}: unexpected command {command}"
    for target in compose["services"]:
        if target in SERVICES:
            assert compose["services"][target]["command"] == ["serve", target]


def test_compose_file_validates() -> None:
    tool = shutil.which("docker-compose")
    if tool is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is missing; .ci/run installs it")
        pytest.skip("docker-compose (Debian package) is not installed here")
    for profile in ([], ["--profile", "demo"]):
        done = subprocess.run([tool, "-f", str(COMPOSE), *profile, "config", "-q"], capture_output=True, text=True,
                              timeout=60, cwd=REPO)
        assert done.returncode == 0, done.stderr

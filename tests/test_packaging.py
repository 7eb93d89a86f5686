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
import agentvln.dataset
import agentvln.evaluation
import agentvln.services
import agentvln.shared
import agentvln.training
from agentvln.cli.serve import load_service, services
from tests.support import REPO

COMPOSE = REPO / "docker-compose.yml"


def test_folders_map_onto_the_agentvln_import_root() -> None:
    assert Path(agentvln.shared.__file__).parent == REPO / "shared"
    assert Path(agentvln.services.__file__).parent == REPO / "services"
    assert Path(agentvln.cli.__file__).parent == REPO / "cli"
    assert Path(agentvln.evaluation.__file__).parent == REPO / "evaluation"
    assert Path(agentvln.dataset.__file__).parent == REPO / "dataset"
    assert Path(agentvln.training.__file__).parent == REPO / "training"


def test_every_service_folder_has_a_readme() -> None:
    for folder in ("brain", "perception", "planner", "gateway", "sim"):
        assert (REPO / "services" / folder / "README.md").is_file(), folder


@pytest.mark.parametrize("dockerfile", ["Dockerfile", "Dockerfile.jetson"])
def test_dockerfile_copies_every_package_folder(dockerfile: str) -> None:
    text = (REPO / dockerfile).read_text()
    setup = (REPO / "setup.py").read_text()
    folders = re.findall(r'"(\w+)": "agentvln\.', setup)
    assert folders, "setup.py maps no folders"
    for folder in folders:
        assert re.search(rf"^COPY {folder} {folder}$", text, re.M), f"{dockerfile} does not copy {folder}/"
    assert re.search(r'^ENTRYPOINT \["agentvln"\]$', text, re.M)


def test_compose_commands_are_runnable_here() -> None:
    """Each container runs `agentvln <command>`; the same command must resolve in this checkout."""
    compose = yaml.safe_load(COMPOSE.read_text())
    assert compose["services"]["router"]["image"].startswith("eclipse/zenoh:1.10.")
    for name, service in compose["services"].items():
        if service.get("image") != "${AGENTVLN_IMAGE:-agentvln:latest}":
            continue  # the zenoh router and the ROS 2 bridge are other projects' images
        command = service["command"]
        if command == ["serve", "gateway"]:
            continue  # not a skill service; tests/gateway runs this very command
        if command[0] == "serve":
            target = command[1]
            if ":" in target and target.split(":")[0].endswith(".py"):
                target = str(REPO / target.split(":")[0]) + ":" + target.split(":")[1]
            assert load_service(target).skills, name
        else:
            assert command[0] == "router", f"{name}: unexpected command {command}"
    for target in compose["services"]:
        if target in services:
            assert compose["services"][target]["command"] == ["serve", target]


def test_compose_runs_what_agentvln_up_runs() -> None:
    """`agentvln up` (and so the end-to-end tests) start the same services with the same commands."""
    from agentvln.cli.up import SERVICES as UP_SERVICES

    compose = yaml.safe_load(COMPOSE.read_text())
    for name in UP_SERVICES:
        service = compose["services"][name]
        assert service["command"] == ["serve", name]
        assert service.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"
        assert service["restart"] == "unless-stopped"
        assert service["environment"]["AGENTVLN_ZENOH_CONNECT"] == "tcp/router:7447"  # explicit, no scouting
    assert compose["services"]["sim"]["profiles"] == ["sim"]
    assert "COMPOSE_PROFILES=sim" in (REPO / ".env").read_text()
    assert "agentvln-data:/data" in compose["services"]["gateway"]["volumes"]


def test_every_container_restarts_when_it_dies() -> None:
    """One crash must not take the system down: compose restarts every container, the router, the bridge
    and the profiles' services included, as `agentvln up` restarts its children."""
    for path in (COMPOSE, REPO / "docker-compose.offline.yml"):
        compose = yaml.safe_load(path.read_text())
        for name, service in compose["services"].items():
            if path == COMPOSE:
                assert service.get("restart") == "unless-stopped", f"{name} has no restart policy"
            else:  # an override: what it sets must not weaken the base file's
                assert service.get("restart", "unless-stopped") == "unless-stopped", name


def test_compose_file_validates() -> None:
    tool = shutil.which("docker-compose")
    if tool is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is missing; .ci/run installs it")
        pytest.skip("docker-compose (Debian package) is not installed here")
    env = {**os.environ, "AGENTVLN_GATEWAY_TOKEN": "a-token"}
    for profile in ([], ["--profile", "demo"], ["--profile", "robot"]):
        done = subprocess.run([tool, "-f", str(COMPOSE), *profile, "config", "-q"], capture_output=True, text=True,
                              timeout=60, cwd=REPO, env=env)
        assert done.returncode == 0, done.stderr
    rendered = subprocess.run([tool, "-f", str(COMPOSE), "config"], capture_output=True, text=True, timeout=60,
                              cwd=REPO, env=env)
    services = yaml.safe_load(rendered.stdout)["services"]
    assert {"router", "sim", "perception", "planner", "brain", "gateway"} <= services.keys()
    assert services["demo"]["profiles"] == ["demo"]  # (compose 1.29's `config` lists every profile)
    robot, bridge = services["robot"], services["ros-bridge"]
    assert robot["profiles"] == ["robot"] and robot["command"] == ["serve", "robot"]
    assert bridge["profiles"] == ["robot"] and bridge["network_mode"] == "host"  # DDS needs the host network
    assert "tcp/127.0.0.1:7447" in bridge["command"]  # through the router's published port
    for name in ("router", "sim", "perception", "planner", "brain", "gateway", "robot", "demo"):
        service = services[name]  # unprivileged: no capabilities, no setuid escalation
        assert service["cap_drop"] == ["ALL"] and "no-new-privileges:true" in service["security_opt"], name
    assert services["router"]["user"] == "10001:10001"  # zenohd's image would run as root
    no_token = {k: v for k, v in env.items() if k != "AGENTVLN_GATEWAY_TOKEN"}
    refused = subprocess.run([tool, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, timeout=60,
                             cwd=REPO, env=no_token)
    assert refused.returncode != 0 and "AGENTVLN_GATEWAY_TOKEN" in refused.stderr


def test_ci_runs_the_readme_install_and_test_commands() -> None:
    """.ci/run must run exactly what the README gives a newcomer (less the final `agentvln up`)."""
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    install = re.search(r"^(python3 -m venv .+?) && \.venv/bin/agentvln up$", readme, re.M)
    assert install, "the README's install command is not where expected"
    assert re.search(rf"^{re.escape(install.group(1))}$", ci, re.M), install.group(1)
    assert re.search(r"^\.venv/bin/python -m pytest$", readme, re.M) and re.search(r"^\.venv/bin/python -m pytest$", ci, re.M)
    assert "-c constraints.txt" in install.group(1) and (REPO / "constraints.txt").is_file()


def test_the_secure_compose_override_gives_each_container_its_identity(tmp_path: Path) -> None:
    """docker-compose.secure.yml: every process reads its own identity's config from the profile folder
    and reaches the router over TLS (docs/security.md, "Zenoh: who may speak")."""
    from agentvln.shared.secure import IDENTITIES

    tool = shutil.which("docker-compose")
    if tool is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is missing; .ci/run installs it")
        pytest.skip("docker-compose (Debian package) is not installed here")
    env = {**os.environ, "AGENTVLN_GATEWAY_TOKEN": "a-token", "AGENTVLN_SECURE_DIR": str(tmp_path)}
    rendered = subprocess.run([tool, "-f", str(COMPOSE), "-f", str(REPO / "docker-compose.secure.yml"),
                               "--profile", "robot", "--profile", "demo", "config"], capture_output=True, text=True,
                              timeout=60, cwd=REPO, env=env)
    assert rendered.returncode == 0, rendered.stderr
    services = yaml.safe_load(rendered.stdout)["services"]
    for name, service in services.items():
        assert any(str(v).startswith(f"{tmp_path}:/etc/agentvln/zenoh") or
                   (isinstance(v, dict) and v.get("source") == str(tmp_path)) for v in service["volumes"]), name
        if name in ("router", "ros-bridge"):
            assert service["working_dir"] == "/etc/agentvln/zenoh" and "-c" in service["command"], name
            continue
        assert name in IDENTITIES, name
        assert service["environment"]["AGENTVLN_ZENOH_CONFIG_FILE"] == f"/etc/agentvln/zenoh/{name}.json5"
        assert service["environment"]["AGENTVLN_ZENOH_CONNECT"] == "tls/router:7447"

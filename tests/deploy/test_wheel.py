"""The built wheel, installed (not editable) into a fresh virtualenv, runs the gateway with its
dashboard: what `pip install agentvln` and the container image give users."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.support import REPO, Proc, free_port, port_open, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

DASHBOARD = ("index.html", "app.js", "style.css", "favicon.svg")


def source_copy(dest: Path) -> Path:
    """The checkout's files as a clone would have them (tracked and new, not ignored): a wheel built
    in the checkout itself could pick up a stale build/ folder and hide a missing file."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                            capture_output=True, check=True, cwd=REPO).stdout.decode().split("\0")
    for name in filter(None, listed):
        source = REPO / name
        if source.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    source = source_copy(tmp_path_factory.mktemp("source"))
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(source)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    (found,) = out.glob("agentvln-*.whl")
    return found


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A new virtualenv with only the wheel and its dependencies, at the versions CI tested."""
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", str(root)], check=True, timeout=120)
    done = subprocess.run([str(root / "bin" / "pip"), "install", "-q", "-c", str(REPO / "constraints.txt"), str(wheel)],
                          capture_output=True, text=True, timeout=800)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return root


def clean_env(extra: dict[str, str]) -> dict[str, str]:
    """This environment without anything that would put the checkout on the import path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return {**env, **extra}


def test_the_wheel_carries_the_dashboard(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in DASHBOARD:
        assert f"agentvln/services/gateway/static/{name}" in names, name


def test_the_installed_package_is_the_wheel_not_the_checkout(venv: Path, tmp_path: Path) -> None:
    done = subprocess.run([str(venv / "bin" / "python"), "-c",
                           "import agentvln.services.gateway.app as app; print(app.__file__, app.STATIC.is_dir())"],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path, env=clean_env({}))
    assert done.returncode == 0, done.stderr
    path, static = done.stdout.split()
    assert Path(path).is_relative_to(venv) and static == "True", done.stdout


@pytest.fixture
def gateway_from_wheel(venv: Path, tmp_path: Path) -> Iterator[str]:
    router_port, http_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    agentvln = str(venv / "bin" / "agentvln")
    env = clean_env({"AGENTVLN_ZENOH_CONNECT": endpoint, "AGENTVLN_GATEWAY_PORT": str(http_port),
                     "AGENTVLN_GATEWAY_DATA_DIR": str(tmp_path / "data"), "AGENTVLN_GATEWAY_TOKEN": "wheel-token-0123"})
    router = Proc([agentvln, "router", "--listen", endpoint], env=env, log=tmp_path / "router.log")
    gateway = None
    try:
        wait_for(lambda: port_open(router_port) or not router.alive(), 30, "the router to listen")
        assert router.alive(), router.output()
        gateway = Proc([agentvln, "serve", "gateway"], env=env, log=tmp_path / "gateway.log")
        url = f"http://127.0.0.1:{http_port}"

        def ready() -> bool:
            if not gateway.alive():
                raise RuntimeError(f"the gateway from the wheel exited:\n{gateway.output()}")
            try:  # connected to the router (no skill service runs here, so not "ready")
                return httpx.get(f"{url}/readyz", timeout=2).json().get("router") is True
            except (httpx.HTTPError, ValueError):
                return False

        wait_for(ready, 60, "the gateway to reach its router", interval=0.2)
        yield url
    finally:
        if gateway is not None:
            gateway.stop()
        router.stop()


def test_the_gateway_from_the_wheel_serves_its_dashboard(gateway_from_wheel: str) -> None:
    page = httpx.get(f"{gateway_from_wheel}/", timeout=10)
    assert page.status_code == 200 and "AgentVLN" in page.text
    for name in DASHBOARD[1:]:
        asset = httpx.get(f"{gateway_from_wheel}/static/{name}", timeout=10)
        assert asset.status_code == 200 and asset.content, name
    assert "javascript" in httpx.get(f"{gateway_from_wheel}/static/app.js", timeout=10).headers["content-type"]

"""`agentvln up` brings the embedded default up as processes and down on Ctrl-C; `agentvln navigate`
submits and follows a task through the gateway, with exit codes a script can use."""

from __future__ import annotations

import signal
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.gateway.stack import make_episodes
from tests.support import AGENTVLN, Proc, free_port, port_open, run_cli, wait_for


@dataclass
class Up:
    proc: Proc
    port: int
    router_port: int
    data_dir: Path
    env: dict[str, str]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"


@pytest.fixture(scope="module")
def up(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Up]:
    tmp = tmp_path_factory.mktemp("up")
    episodes = tmp / "val_unseen.json.gz"
    make_episodes(episodes, scenes=1, per_scene=2)
    port, router_port = free_port(), free_port()
    env = {"AGENTVLN_SIM_EPISODES_FILE": str(episodes), "AGENTVLN_ROBOT": f"up-{uuid.uuid4().hex[:6]}",
           "AGENTVLN_GATEWAY_TOKEN": "", "XDG_DATA_HOME": str(tmp / "xdg")}
    (tmp / "episodes").mkdir()
    make_episodes(tmp / "episodes" / "mine.json.gz", scenes=1, per_scene=1)  # a file a user names per task
    proc = Proc([AGENTVLN, "up", "--port", str(port), "--router-port", str(router_port), "--backend", "oracle",
                 "--data-dir", str(tmp / "data"), "--episodes-dir", str(tmp / "episodes")], env=env, log=tmp / "up.log")
    state = Up(proc, port, router_port, tmp / "data", env)
    try:
        wait_for(lambda: "AgentVLN is up" in proc.output() or not proc.alive(), 120, "agentvln up")
        assert proc.alive(), proc.output()
        yield state
    finally:
        proc.stop(signal.SIGINT, timeout=30)


def navigate(up: Up, *args: str, env: dict[str, str] | None = None) -> tuple[int, str]:
    done = run_cli("navigate", "--gateway", up.url, "--connect", f"tcp/127.0.0.1:{up.router_port}", *args,
                   env={**up.env, "AGENTVLN_GATEWAY_DATA_DIR": str(up.data_dir), **(env or {})}, timeout=120)
    return done.returncode, done.stdout + done.stderr


def test_up_prints_the_dashboard_url_with_a_token_it_keeps(up: Up) -> None:
    token = (up.data_dir / "gateway.token").read_text().strip()
    assert f"dashboard {up.url}/#token={token}" in up.proc.output()
    assert (up.data_dir / "gateway.token").stat().st_mode & 0o077 == 0  # only the owner reads it
    assert {p.name for p in (up.data_dir / "logs").iterdir()} >= {f"{n}.log" for n in
                                                                  ("router", "sim", "perception", "planner", "brain", "gateway")}


def _children(pid: int) -> dict[str, dict[str, str]]:
    """The processes ``pid`` started: their command line's last word -> their environment."""
    found = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) != pid:
                continue
            argv = (stat.parent / "cmdline").read_bytes().split(b"\0")
            environ = (stat.parent / "environ").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):  # a process that just ended
            continue
        words = [a.decode() for a in argv if a]
        name = words[-1] if words[-1] != "--listen" and "serve" in words else "router"
        found[name] = dict(e.decode(errors="replace").partition("=")[::2] for e in environ if e)
    return found


def test_up_gives_the_gateway_token_to_the_gateway_alone(up: Up) -> None:
    token = (up.data_dir / "gateway.token").read_text().strip()
    children = _children(up.proc.pid)
    assert set(children) == {"router", "sim", "perception", "planner", "brain", "gateway"}, set(children)
    assert children["gateway"].get("AGENTVLN_GATEWAY_TOKEN") == token
    for name, env in children.items():
        if name != "gateway":
            assert "AGENTVLN_GATEWAY_TOKEN" not in env and token not in "".join(env.values()), name
    assert (up.data_dir / "logs").stat().st_mode & 0o077 == 0  # the logs hold instructions too


def test_navigate_follows_an_episode_to_success(up: Up) -> None:
    code, out = navigate(up, "--episode", "0")
    assert code == 0, out
    assert "sim: episode 0" in out and "succeeded: stop" in out and "#1 " in out


def test_navigate_names_an_episode_file_in_the_episodes_dir(up: Up) -> None:
    mine = up.data_dir.parent / "episodes" / "mine.json.gz"
    code, out = navigate(up, "--episode", "0", "--episodes-file", str(mine))
    assert code == 0 and "sim: episode 0" in out and "succeeded: stop" in out, out
    code, out = navigate(up, "--episode", "0", "--episodes-file", str(up.data_dir.parent / "elsewhere.json.gz"))
    assert code == 2 and "episodes_file_refused" in out, out  # outside the folder: refused, whether it exists or not


def test_navigate_exits_1_when_the_task_fails(up: Up) -> None:
    code, out = navigate(up, "turn around", "--backend", "transformers")  # no model configured
    assert code == 1 and "failed: error: backend" in out, out


def test_navigate_refuses_clearly(up: Up) -> None:
    code, out = navigate(up, "go", "--token", "wrong")
    assert code == 2 and "refused the task (401)" in out
    code, out = navigate(up, "   ")
    assert code == 2 and "give an instruction" in out
    done = run_cli("navigate", "go", "--gateway", f"http://127.0.0.1:{free_port()}", env={"AGENTVLN_GATEWAY_TOKEN": "x"})
    assert done.returncode == 2 and "cannot reach the gateway" in done.stderr


def test_up_refuses_a_public_bind_without_a_token(tmp_path: Path) -> None:
    done = run_cli("up", "--host", "0.0.0.0", "--port", str(free_port()), "--data-dir", str(tmp_path),
                   env={"AGENTVLN_GATEWAY_TOKEN": ""})
    assert done.returncode == 2 and "without a token" in done.stderr
    served = run_cli("serve", "gateway", env={"AGENTVLN_GATEWAY_HOST": "0.0.0.0", "AGENTVLN_GATEWAY_TOKEN": "",
                                               "AGENTVLN_GATEWAY_DATA_DIR": str(tmp_path)})
    assert served.returncode == 2 and "AGENTVLN_GATEWAY_TOKEN" in served.stderr


@pytest.mark.last
def test_ctrl_c_stops_every_process(up: Up) -> None:
    """Last in the module: it takes the system down."""
    up.proc.popen.send_signal(signal.SIGINT)
    started = time.monotonic()
    up.proc.popen.wait(30)
    assert up.proc.popen.returncode == 0 and time.monotonic() - started < 30
    assert "stopped" in up.proc.output()
    assert not port_open(up.port) and not port_open(up.router_port)

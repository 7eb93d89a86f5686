"""The `agentvln` command and the PyPI zenoh-cli probing real skills, as a person would."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agentvln.shared import __version__
from tests.conftest import Network
from tests.support import AGENTVLN, BIN, REPO, Proc, free_port, run_cli

pytestmark = pytest.mark.usefixtures("demo")
ZENOH_CLI = str(BIN / "zenoh")


def cli(network: Network, *args: str, stdin: bytes | None = None) -> subprocess.CompletedProcess[str]:
    return run_cli(*args, env=network.env, stdin=stdin)


def test_version() -> None:
    done = run_cli("--version")
    assert done.returncode == 0 and done.stdout.strip() == f"agentvln {__version__}"


def test_skills_list_as_json(network: Network) -> None:
    done = cli(network, "skills", "list", "--json")
    assert done.returncode == 0, done.stderr
    rows = {row["skill"]: row for row in json.loads(done.stdout)}
    assert set(rows) == {"demo/add", "demo/echo", "demo/fail", "demo/frame", "demo/wait"}
    assert rows["demo/wait"]["tau"] == "planning" and rows["demo/add"]["tau"] == "perception"


def test_skills_list_table(network: Network) -> None:
    done = cli(network, "skills", "list")
    assert done.returncode == 0 and "demo/frame" in done.stdout and "5 live skills" in done.stdout


def test_skills_describe(network: Network) -> None:
    done = cli(network, "skills", "describe", "add")
    assert done.returncode == 0
    described = json.loads(done.stdout)
    assert described["key"] == f"agentvln/{network.robot}/skill/demo/add"
    assert described["input_schema"]["required"] == ["a", "b"]


@pytest.mark.parametrize(("args", "code", "needle"), [
    (["demo/add", '{"a": 2, "b": 40}'], 0, '"sum": 42.0'),
    (["add", '{"a": 2, "b": 40}'], 0, '"sum": 42.0'),
    (["demo/add", '{"a": 2}'], 1, "invalid_input"),
    (["demo/add", '{"a": 2,'], 1, "malformed_payload"),
    (["demo/fail", "{}"], 1, "skill_failed"),
    (["demo/nope", "{}"], 2, "no reply"),
    (["nope", "{}"], 2, "need exactly one"),
    (["demo/wait", '{"seconds": 30}', "--timeout", "0.5"], 2, "no reply within"),
])
def test_skills_call_exit_codes(network: Network, args: list[str], code: int, needle: str) -> None:
    done = cli(network, "skills", "call", *args)
    assert done.returncode == code, (done.stdout, done.stderr)
    assert needle in (done.stdout if code == 0 else done.stderr)


def test_skills_call_reads_a_file_and_stdin(network: Network, tmp_path: Path) -> None:
    request = tmp_path / "req.json"
    request.write_text('{"a": 1, "b": 2}')
    assert json.loads(cli(network, "skills", "call", "demo/add", f"@{request}").stdout)["sum"] == 3.0
    assert json.loads(cli(network, "skills", "call", "demo/add", "-", stdin=b'{"a": 5, "b": 5}').stdout)["sum"] == 10.0
    missing = cli(network, "skills", "call", "demo/add", f"@{tmp_path / 'missing.json'}")
    assert missing.returncode == 2 and "cannot read" in missing.stderr


def test_no_router_is_a_clear_fast_error(tmp_path: Path) -> None:
    start = time.monotonic()
    done = run_cli("skills", "list", "--connect", "tcp/127.0.0.1:1")
    assert done.returncode == 2 and "cannot reach a Zenoh router" in done.stderr
    assert time.monotonic() - start < 15


@pytest.mark.parametrize(("target", "needle"), [
    ("warp-drive", "unknown service"),
    ("missing_file.py:SERVICE", "no such file"),
    (f"{REPO / 'examples' / 'demo_service.py'}:skills", "is not an agentvln Service"),
])
def test_serve_refuses_what_it_cannot_run(target: str, needle: str) -> None:
    done = run_cli("serve", target, timeout=30)
    assert done.returncode == 2 and needle in done.stderr


def test_serve_reports_bad_configuration() -> None:
    done = run_cli("serve", f"{REPO / 'examples' / 'demo_service.py'}:SERVICE",
                   env={"AGENTVLN_MAX_CONCURRENCY": "zero"}, timeout=30)
    assert done.returncode == 2 and "bad configuration" in done.stderr


@pytest.fixture(scope="module")
def zenoh_cli() -> str:
    if not Path(ZENOH_CLI).exists() and shutil.which("zenoh") is None:
        pytest.fail("zenoh-cli is not installed; it is part of the [test] extra")
    return ZENOH_CLI if Path(ZENOH_CLI).exists() else shutil.which("zenoh")


def test_zenoh_cli_calls_a_skill_with_json(network: Network, zenoh_cli: str) -> None:
    key = f"agentvln/{network.robot}/skill/demo/add"
    done = subprocess.run([zenoh_cli, "--mode", "client", "--connect", network.endpoint, "get", "-s", key,
                           "-v", '{"a": 2, "b": 40}', "--decoder", "json"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["sum"] == 42.0


def test_zenoh_cli_describes_a_skill(network: Network, zenoh_cli: str) -> None:
    key = f"agentvln/{network.robot}/skill/demo/wait?describe"
    done = subprocess.run([zenoh_cli, "--mode", "client", "--connect", network.endpoint, "get", "-s", key,
                           "--decoder", "json"], capture_output=True, text=True, timeout=60)
    assert json.loads(done.stdout)["tau"] == "planning"


def test_zenoh_cli_sees_a_clear_error_for_a_typo(network: Network, zenoh_cli: str) -> None:
    key = f"agentvln/{network.robot}/skill/demo/add"
    done = subprocess.run([zenoh_cli, "--mode", "client", "--connect", network.endpoint, "get", "-s", key,
                           "-v", '{"a": 2, "b": }', "--decoder", "json"], capture_output=True, text=True, timeout=60)
    assert "malformed_payload" in done.stderr


def test_module_entry_point() -> None:
    done = subprocess.run([sys.executable, "-m", "agentvln.cli", "--version"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0 and __version__ in done.stdout


@pytest.fixture(scope="module")
def one_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from agentvln.services.sim.episodes import generate_split, save_episodes

    path = tmp_path_factory.mktemp("episodes") / "one.json.gz"
    save_episodes(path, [e for _, es in generate_split("val_unseen", 1, 1) for e in es])
    return path


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="watches /proc for zenoh's threads")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_eval_waiting_for_its_router_stops_on_a_signal(sig: int, one_episode: Path, tmp_path: Path) -> None:
    from tests.support import stop_while_waiting_for_router

    run = Proc([AGENTVLN, "eval", "--episodes", str(one_episode), "--out", str(tmp_path / "out"),
                "--connect", f"tcp/127.0.0.1:{free_port()}"], log=tmp_path / "eval.log")  # nothing listens there
    code, took, output = stop_while_waiting_for_router(run, sig, "eval to wait for its router")
    assert code == 130, output
    assert took < 3.0, f"took {took:.1f} s to stop"
    assert "interrupted; the finished episodes are in" in output and "Traceback" not in output, output


async def test_eval_gives_up_on_a_router_that_never_answers(monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    import threading

    import typer

    from agentvln.cli.eval import _open_session
    from agentvln.shared import service as service_module
    from agentvln.shared.config import ZenohSettings

    never = threading.Event()

    class Late:
        def close(self) -> None:
            pass

    def no_router(settings: ZenohSettings) -> Late:
        never.wait(10)
        return Late()

    monkeypatch.setattr(service_module, "open_session", no_router)
    try:
        with pytest.raises(typer.Exit) as exited:
            await _open_session(ZenohSettings(zenoh_connect=["tcp/127.0.0.1:9"]), timeout=0.3)
    finally:
        never.set()
    assert exited.value.exit_code == 1
    assert "no Zenoh router answered at tcp/127.0.0.1:9 within 0.3 s" in capsys.readouterr().err

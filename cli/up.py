"""``agentvln up``: the embedded default on one machine, one process per service.

The router, sim, perception, planner, brain and gateway run as the same commands the
docker-compose containers run (``agentvln router``, ``agentvln serve <service>``), wired to one
local router by environment variables. A child that dies is restarted with a backoff, up to a limit
(``RestartPolicy``: what compose's ``restart:`` does for the containers), so one crash does not take
the gateway and its records down. Ctrl-C (or SIGTERM) stops them in reverse order.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from enum import Enum
from pathlib import Path
from typing import Annotated

import httpx
import typer
from pydantic import ValidationError

from agentvln.cli.common import err_console, fail, out_console
from agentvln.shared.processes import ChildProcess, RestartPolicy, Supervisor

SERVICES = ("sim", "perception", "planner", "brain", "gateway")


class GiveUp(str, Enum):
    """What `agentvln up` does once a child is past its restart limit (the gateway's giving up always ends it)."""

    STAY = "stay"  # the rest stays up: the gateway keeps serving its records, /readyz says what is missing
    EXIT = "exit"  # stop everything and exit 1 (for a supervisor above, e.g. systemd, to act on)


_POLICY_OPTIONS = {"max_restarts": "--max-restarts", "window_s": "--restart-window", "backoff_s": "--restart-backoff",
                   "backoff_max_s": "--restart-backoff-max"}


def up(
    port: Annotated[int, typer.Option(envvar="AGENTVLN_GATEWAY_PORT", help="gateway HTTP port")] = 8080,
    host: Annotated[str, typer.Option(envvar="AGENTVLN_GATEWAY_HOST",
                                      help="gateway bind address (non-loopback needs AGENTVLN_GATEWAY_TOKEN)")] = "127.0.0.1",
    router_port: Annotated[int, typer.Option(min=1, max=65535, help="local Zenoh router port")] = 7447,
    backend: Annotated[str | None, typer.Option(help="brain backend [env AGENTVLN_BRAIN_BACKEND, default rules]")] = None,
    data_dir: Annotated[Path | None, typer.Option(envvar="AGENTVLN_GATEWAY_DATA_DIR", help="database, token and logs")] = None,
    ready_timeout: Annotated[float, typer.Option(help="seconds to wait for every service")] = 180.0,
    max_restarts: Annotated[int, typer.Option(envvar="AGENTVLN_UP_MAX_RESTARTS",
                                              help="restarts of one service within --restart-window; 0: none")] = 5,
    restart_window: Annotated[float, typer.Option(envvar="AGENTVLN_UP_RESTART_WINDOW",
                                                  help="seconds over which restarts are counted")] = 60.0,
    restart_backoff: Annotated[float, typer.Option(envvar="AGENTVLN_UP_RESTART_BACKOFF",
                                                   help="seconds before the first restart; doubles each time")] = 1.0,
    restart_backoff_max: Annotated[float, typer.Option(envvar="AGENTVLN_UP_RESTART_BACKOFF_MAX",
                                                       help="longest wait before a restart")] = 30.0,
    on_give_up: Annotated[GiveUp, typer.Option(envvar="AGENTVLN_UP_ON_GIVE_UP",
                                               help="past the limit: the rest stays up, or everything stops")]
    = GiveUp.STAY,
    episodes_dir: Annotated[Path | None, typer.Option(
        help="the folder whose episode files a task may name (`navigate --episodes-file`, sim/reset) "
             "[env AGENTVLN_SIM_EPISODES_DIRS; default: the folder agentvln up starts in]")] = None,
    secure: Annotated[Path | None, typer.Option(
        envvar="AGENTVLN_SECURE_DIR", help="a folder from `agentvln secure init`: mutual TLS and the router's "
                                           "access control, each process with its own certificate")] = None,
) -> None:
    """Start router, sim, perception, planner, brain and gateway; print the dashboard URL; stop on Ctrl-C."""
    from agentvln.services.gateway.settings import GatewaySettings, private_dir

    overrides: dict[str, object] = {"host": host, "port": port}
    if data_dir is not None:
        overrides["data_dir"] = data_dir
    try:
        settings = GatewaySettings(**overrides)  # type: ignore[arg-type]
        token = settings.resolve_token()
    except (ValueError, OSError) as exc:
        fail(f"bad gateway configuration: {exc}", code=2)
    try:
        policy = RestartPolicy(max_restarts=max_restarts, window_s=restart_window, backoff_s=restart_backoff,
                               backoff_max_s=restart_backoff_max)
    except ValidationError as exc:
        error = exc.errors()[0]
        option = _POLICY_OPTIONS.get(str(error["loc"][0]) if error["loc"] else "", "the restart options")
        fail(f"bad restart policy: {option}: {error['msg']}", code=2)
    # the token goes to the gateway alone: a service's environment is readable by its own user's
    # processes and ends up in crash reports, and none of the others needs it
    env = {name: value for name, value in os.environ.items() if name != "AGENTVLN_GATEWAY_TOKEN"}
    env.update(AGENTVLN_ZENOH_CONNECT=f"tcp/127.0.0.1:{router_port}", AGENTVLN_GATEWAY_PORT=str(port),
               AGENTVLN_GATEWAY_HOST=host, AGENTVLN_GATEWAY_DATA_DIR=str(settings.data_dir))
    env["AGENTVLN_BRAIN_BACKEND"] = backend or env.get("AGENTVLN_BRAIN_BACKEND", "rules")
    # the sim opens only episode files under these folders (a peer names them); the README's flow
    # writes its episodes where agentvln up runs
    if episodes_dir is not None or "AGENTVLN_SIM_EPISODES_DIRS" not in env:
        env["AGENTVLN_SIM_EPISODES_DIRS"] = str((episodes_dir or Path.cwd()).resolve())
    logs = settings.data_dir / "logs"
    private_dir(logs)  # the logs hold instructions and answers, like the database
    exe = [sys.executable, "-m", "agentvln.cli"]
    scheme = "tls" if secure is not None else "tcp"
    try:
        envs = {name: {**env, **(secure_env(secure, name, router_port) if secure is not None else {})}
                for name in ("router", *SERVICES)}
    except ValueError as exc:
        fail(str(exc), code=2)
    children = [ChildProcess("router", [*exe, "router", "--listen", f"{scheme}/127.0.0.1:{router_port}"],
                             envs["router"], logs / "router.log")]
    children += [ChildProcess(name, [*exe, "serve", name], {**envs[name], "AGENTVLN_GATEWAY_TOKEN": token}
                              if name == "gateway" else envs[name], logs / f"{name}.log") for name in SERVICES]

    supervisor = Supervisor(children, policy, report=lambda text: err_console.print(
        f"agentvln up: {text}", style="bold red", highlight=False, markup=False, soft_wrap=True))
    stopping = False

    def on_signal(signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    base = f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}"
    code = 0
    try:
        for child in children:
            child.start()
            if child.name == "router":
                time.sleep(0.5)
        err_console.print(f"starting {', '.join(c.name for c in children)} (logs in {logs}) ...")
        code = _wait_ready(supervisor, base, ready_timeout, lambda: stopping)
        if code == 0:
            out_console.print(f"[bold green]AgentVLN is up[/]: dashboard {base}/#token={token}", soft_wrap=True)
            out_console.print(f"  token (mutating requests): {token}", soft_wrap=True)
            out_console.print("  try: agentvln navigate \"walk to the sofa and stop\"   (Ctrl-C stops everything)",
                              soft_wrap=True)
            while not stopping:
                gave_up = supervisor.poll()
                if gave_up and (on_give_up is GiveUp.EXIT or "gateway" in gave_up):
                    err_console.print(f"gave up on {', '.join(gave_up)}: stopping everything", style="bold red")
                    code = 1
                    break
                if gave_up:
                    err_console.print(f"{', '.join(gave_up)} stays down; the rest stays up "
                                      "(--on-give-up exit stops everything instead)", style="bold red")
                time.sleep(0.2)
    finally:
        err_console.print("stopping ...")
        for child in reversed(children):
            child.stop(timeout=10)
        err_console.print("stopped")
    raise typer.Exit(code)


def secure_env(folder: Path, name: str, router_port: int) -> dict[str, str]:
    """What one child of ``up --secure`` adds to its environment: its own identity's zenoh config
    (certificate and, for the router, the ACL) and the router's TLS endpoint."""
    config = folder.resolve() / f"{name}.json5"
    if not config.is_file():
        raise ValueError(f"{folder} has no such identity's config ({config.name}): run `agentvln secure init {folder}`")
    return {"AGENTVLN_ZENOH_CONFIG_FILE": str(config), "AGENTVLN_ZENOH_CONNECT": f"tls/localhost:{router_port}"}


def _wait_ready(supervisor: Supervisor, base: str, timeout: float, stopping: object) -> int:
    """0 when /readyz says every service is live; 1 when a child gave up (restarted past the limit, or its
    configuration refused) or time ran out. A child that dies meanwhile is restarted as later on."""
    deadline = time.monotonic() + timeout
    last = ""
    with httpx.Client(timeout=2.0) as http:
        while time.monotonic() < deadline:
            if stopping():  # type: ignore[operator]
                return 130
            gave_up = supervisor.poll()
            if gave_up:
                err_console.print(f"[bold red]{', '.join(gave_up)} did not start[/]", highlight=False)
                return 1
            try:
                reply = http.get(f"{base}/readyz")
                if reply.status_code == 200:
                    return 0
                missing = [k for k, v in reply.json().get("services", {}).items() if not v]
                last = f"waiting for {', '.join(missing) or 'the router'}"
            except (httpx.HTTPError, ValueError):
                last = "waiting for the gateway"
            time.sleep(0.5)
    err_console.print(f"[bold red]not ready after {timeout:.0f} s[/]: {last}", highlight=False)
    return 1

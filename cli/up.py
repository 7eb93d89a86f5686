"""``agentvln up``: the embedded default on one machine, one process per service.

The router, sim, perception, planner, brain and gateway run as the same commands the
docker-compose containers run (``agentvln router``, ``agentvln serve <service>``), wired to one
local router by environment variables. Ctrl-C (or SIGTERM) stops them in reverse order.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from typing import Annotated

import httpx
import typer

from agentvln.cli.common import err_console, fail, out_console
from agentvln.shared.processes import ChildProcess

SERVICES = ("sim", "perception", "planner", "brain", "gateway")


def up(
    port: Annotated[int, typer.Option(envvar="AGENTVLN_GATEWAY_PORT", help="gateway HTTP port")] = 8080,
    host: Annotated[str, typer.Option(envvar="AGENTVLN_GATEWAY_HOST",
                                      help="gateway bind address (non-loopback needs AGENTVLN_GATEWAY_TOKEN)")] = "127.0.0.1",
    router_port: Annotated[int, typer.Option(min=1, max=65535, help="local Zenoh router port")] = 7447,
    backend: Annotated[str | None, typer.Option(help="brain backend [env AGENTVLN_BRAIN_BACKEND, default rules]")] = None,
    data_dir: Annotated[Path | None, typer.Option(envvar="AGENTVLN_GATEWAY_DATA_DIR", help="database, token and logs")] = None,
    ready_timeout: Annotated[float, typer.Option(help="seconds to wait for every service")] = 180.0,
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
    # the token goes to the gateway alone: a service's environment is readable by its own user's
    # processes and ends up in crash reports, and none of the others needs it
    env = {name: value for name, value in os.environ.items() if name != "AGENTVLN_GATEWAY_TOKEN"}
    env.update(AGENTVLN_ZENOH_CONNECT=f"tcp/127.0.0.1:{router_port}", AGENTVLN_GATEWAY_PORT=str(port),
               AGENTVLN_GATEWAY_HOST=host, AGENTVLN_GATEWAY_DATA_DIR=str(settings.data_dir))
    env["AGENTVLN_BRAIN_BACKEND"] = backend or env.get("AGENTVLN_BRAIN_BACKEND", "rules")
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
        code = _wait_ready(children, base, ready_timeout, lambda: stopping)
        if code == 0:
            out_console.print(f"[bold green]AgentVLN is up[/]: dashboard {base}/#token={token}", soft_wrap=True)
            out_console.print(f"  token (mutating requests): {token}", soft_wrap=True)
            out_console.print("  try: agentvln navigate \"walk to the sofa and stop\"   (Ctrl-C stops everything)",
                              soft_wrap=True)
            while not stopping:
                dead = [c for c in children if not c.alive()]
                if dead:
                    err_console.print(f"[bold red]{dead[0].name} exited[/] ({dead[0].returncode}); its log:\n"
                                      f"{dead[0].tail()}", highlight=False, markup=False)
                    code = 1
                    break
                time.sleep(0.5)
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


def _wait_ready(children: list[ChildProcess], base: str, timeout: float, stopping: object) -> int:
    """0 when /readyz says every service is live; 1 when a child died or time ran out."""
    deadline = time.monotonic() + timeout
    last = ""
    with httpx.Client(timeout=2.0) as http:
        while time.monotonic() < deadline:
            if stopping():  # type: ignore[operator]
                return 130
            for child in children:
                if not child.alive():
                    err_console.print(f"[bold red]{child.name} exited during start[/]; its log:", highlight=False)
                    err_console.print(child.tail(), highlight=False, markup=False)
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

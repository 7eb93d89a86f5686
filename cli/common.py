"""Options and helpers every subcommand shares."""

from __future__ import annotations

import logging
import os
import sys
from typing import Annotated, Any

import typer
import zenoh
from rich.console import Console
from rich.markup import escape

from agentvln.shared.config import ZenohSettings

err_console = Console(stderr=True)
out_console = Console()

ConnectOpt = Annotated[
    str | None,
    typer.Option("--connect", "-c", help="router endpoint(s), comma separated [env AGENTVLN_ZENOH_CONNECT]",
                 show_default=False),
]
RobotOpt = Annotated[str | None, typer.Option("--robot", help="robot id [env AGENTVLN_ROBOT, default robot0]")]
NamespaceOpt = Annotated[str | None, typer.Option("--namespace", help="key namespace [env AGENTVLN_NAMESPACE]")]


def zenoh_settings(connect: str | None, robot: str | None, namespace: str | None, **extra: Any) -> ZenohSettings:
    """Settings from the environment, overridden by whatever was given on the command line."""
    given = {"zenoh_connect": connect, "robot": robot, "namespace": namespace, **extra}
    try:
        return ZenohSettings(**{k: v for k, v in given.items() if v is not None})
    except ValueError as exc:
        fail(f"bad settings: {exc}", code=2)


def open_cli_session(settings: ZenohSettings) -> zenoh.Session:
    """A client session that fails fast (no retry) with a hint when no router answers."""
    from agentvln.shared.zenoh_session import endpoints, open_session

    try:
        return open_session(settings.model_copy(update={"zenoh_connect_retry": False}))
    except ValueError as exc:  # an unreadable AGENTVLN_ZENOH_CONFIG_FILE
        fail(str(exc), code=2)
    except zenoh.ZError as exc:
        fail(f"cannot reach a Zenoh router at {', '.join(endpoints(settings))} ({exc}); "
             "start one with `agentvln router`", code=2)


def fail(message: str, code: int = 1) -> typer.Exit:  # type: ignore[return]
    # soft_wrap: an error line is never broken (people and scripts grep it); escape: a message
    # quoting user input such as "[1, 2]" must not be read as rich markup.
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def setup_logging(level: str | None = None) -> None:
    level_name = (level or os.environ.get("AGENTVLN_LOG_LEVEL") or "INFO").upper()
    logging.basicConfig(level=getattr(logging, level_name, logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

"""``agentvln router``: the embedded stand-in for zenohd (a Python session in router mode)."""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Annotated

import typer
import zenoh

from agentvln.cli.common import fail, setup_logging
from agentvln.shared.config import DEFAULT_ROUTER, ZenohSettings
from agentvln.shared.service import install_stop_signals
from agentvln.shared.zenoh_session import endpoints, open_session, zenoh_config

log = logging.getLogger("agentvln.router")


def router(
    listen: Annotated[str | None, typer.Option(
        "--listen", "-l", envvar="AGENTVLN_ROUTER_LISTEN",
        help=f"endpoint(s) to listen on, comma separated [default: the config file's "
             f"(AGENTVLN_ZENOH_CONFIG_FILE), else {DEFAULT_ROUTER}]")] = None,
    connect: Annotated[str | None, typer.Option(
        "--connect", "-c", envvar="AGENTVLN_ROUTER_CONNECT",
        help="other routers to connect to, comma separated (one per host of a multi-host deployment; "
             "retried until they answer, and again after the link drops) [default: the config file's, "
             "else none]")] = None,
    admin: Annotated[bool, typer.Option(help="answer admin-space queries (@/*/router)")] = False,
) -> None:
    """Run a Zenoh router until SIGTERM / SIGINT."""
    setup_logging()
    given: dict[str, object] = {"zenoh_listen": listen} if listen is not None else {}
    if connect is not None:
        given["zenoh_router_connect"] = connect
    try:
        settings = ZenohSettings(zenoh_mode="router", zenoh_admin=admin, **given)  # type: ignore[arg-type]
        where = ", ".join(endpoints(settings))
        session = open_session(settings)
    except (zenoh.ZError, ValueError) as exc:
        fail(f"cannot listen on {listen or 'the configured endpoints'}: {exc}")
    try:
        log.info("router %s listening on %s", session.zid(), where)
        if peers := _peers(settings):
            log.info("router %s connecting to the routers at %s", session.zid(), ", ".join(peers))

        async def wait() -> None:
            stop = asyncio.Event()
            install_stop_signals(stop)
            await stop.wait()

        asyncio.run(wait())
    finally:
        session.close()
        log.info("router stopped")


def _peers(settings: ZenohSettings) -> list[str]:
    """The routers this one connects to (``--connect`` or the config file's ``connect/endpoints``)."""
    value = json.loads(zenoh_config(settings).get_json("connect/endpoints"))
    if isinstance(value, dict):  # zenoh's per-mode form
        value = value.get("router", [])
    return [str(v) for v in value] if isinstance(value, list) else []

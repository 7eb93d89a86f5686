"""``agentvln router``: the embedded stand-in for zenohd (a Python session in router mode)."""

from __future__ import annotations

import asyncio
import logging
from typing import Annotated

import typer
import zenoh

from agentvln.cli.common import fail, setup_logging
from agentvln.shared.config import DEFAULT_ROUTER, ZenohSettings
from agentvln.shared.service import install_stop_signals
from agentvln.shared.zenoh_session import open_session

log = logging.getLogger("agentvln.router")


def router(
    listen: Annotated[str, typer.Option("--listen", "-l", help="endpoint(s) to listen on, comma separated",
                                        envvar="AGENTVLN_ROUTER_LISTEN")] = DEFAULT_ROUTER,
    admin: Annotated[bool, typer.Option(help="answer admin-space queries (@/*/router)")] = False,
) -> None:
    """Run a Zenoh router until SIGTERM / SIGINT."""
    setup_logging()
    settings = ZenohSettings(zenoh_mode="router", zenoh_listen=listen, zenoh_connect=[], zenoh_admin=admin)
    try:
        session = open_session(settings)
    except zenoh.ZError as exc:
        fail(f"cannot listen on {listen}: {exc}")
    try:
        log.info("router %s listening on %s", session.zid(), ", ".join(settings.zenoh_listen))

        async def wait() -> None:
            stop = asyncio.Event()
            install_stop_signals(stop)
            await stop.wait()

        asyncio.run(wait())
    finally:
        session.close()
        log.info("router stopped")

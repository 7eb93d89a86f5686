"""``agentvln serve gateway``: the HTTP gateway under uvicorn (what its container runs)."""

from __future__ import annotations

import contextlib
import signal
import sys

import uvicorn

from agentvln.services.gateway.app import create_app
from agentvln.services.gateway.settings import GatewaySettings
from agentvln.shared.service import exit_now_if_opening


def serve_gateway(settings: GatewaySettings | None = None, log_level: str = "info") -> None:
    """Run until SIGINT / SIGTERM (exit 0); uvicorn drains open requests and the lifespan closes Zenoh and SQLite.

    HTTP is served from the start; a gateway still waiting for its router stops at once too. A
    Zenoh session that cannot be opened at all (connect retry off, a bad config) ends it with 1.
    """
    settings = settings or GatewaySettings()
    failed: list[BaseException] = []

    def cannot_connect(exc: BaseException) -> None:
        failed.append(exc)
        server.should_exit = True

    app = create_app(settings, on_connect_error=cannot_connect)
    server = uvicorn.Server(uvicorn.Config(app, host=settings.host, port=settings.port, log_level=log_level.lower(),
                                           access_log=False, timeout_graceful_shutdown=3, ws_max_size=1 << 16))
    # uvicorn re-raises the signal it stopped on once it has shut down; with these handlers in place
    # (it restores them first) that is a no-op, and a stopped gateway exits 0 like every service.
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(ValueError):  # not the main thread: uvicorn captures no signals either
            signal.signal(sig, lambda signum, frame: None)
    try:
        server.run()
    except SystemExit as exc:  # uvicorn: the port is taken, or the lifespan failed
        exit_now_if_opening(exc.code if isinstance(exc.code, int) else 1)
        raise
    if failed:
        sys.exit(1)  # the lifespan logged why
    if not server.started:
        sys.exit(3)  # what uvicorn.run exits with when the server never started
    exit_now_if_opening()  # stopped while still waiting for the router

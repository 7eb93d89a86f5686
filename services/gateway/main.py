"""``agentvln serve gateway``: the HTTP gateway under uvicorn (what its container runs)."""

from __future__ import annotations

import uvicorn

from agentvln.services.gateway.app import create_app
from agentvln.services.gateway.settings import GatewaySettings


def serve_gateway(settings: GatewaySettings | None = None, log_level: str = "info") -> None:
    """Run until SIGINT / SIGTERM; uvicorn drains open requests and the lifespan closes Zenoh and SQLite."""
    settings = settings or GatewaySettings()
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=log_level.lower(), access_log=False,
                timeout_graceful_shutdown=3, ws_max_size=1 << 16)

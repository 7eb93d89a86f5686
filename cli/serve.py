"""``agentvln serve SERVICE``: run one service in the foreground.

SERVICE is a name from the ``services`` registry (what each container of docker-compose.yml runs), or
a ``path/to/file.py:NAME`` / ``package.module:NAME`` reference to a ``Service`` of your own.
"""

from __future__ import annotations

from typing import Annotated, Any

import typer

from agentvln.cli.common import fail, setup_logging
from agentvln.shared.registry import Registry
from agentvln.shared.service import Service, StartupError, run_service


def _service(obj: Any) -> Service:
    if not isinstance(obj, Service):
        raise TypeError("is not an agentvln Service")
    return obj


services: Registry[Service] = Registry("service", _service, group="agentvln.services",
                                       reference="path/file.py:NAME")
"""What ``serve NAME`` runs; an installed package adds a service with an entry point of ``agentvln.services``."""
# what docker-compose.yml's containers run, imported only when served
services.lazy("sim", "agentvln.services.sim.main:SERVICE")
services.lazy("perception", "agentvln.services.perception.main:SERVICE")
services.lazy("planner", "agentvln.services.planner.main:SERVICE")
services.lazy("brain", "agentvln.services.brain.main:SERVICE")
services.lazy("robot", "agentvln.services.robot.main:SERVICE")
services.lazy("replay", "agentvln.services.robot.replay:SERVICE")


def load_service(target: str) -> Service:
    """Resolve SERVICE (a registered name, ``path/file.py:NAME`` or ``package.module:NAME``) to a ``Service``."""
    return services.resolve(target)


def serve(
    service: Annotated[str, typer.Argument(
        help="sim | robot | replay | perception | planner | brain | gateway | path/file.py:NAME")],
    log_level: Annotated[str | None, typer.Option(help="DEBUG, INFO, WARNING [env AGENTVLN_LOG_LEVEL]")] = None,
) -> None:
    """Run one service in the foreground until SIGTERM / SIGINT."""
    setup_logging(log_level)
    if service == "gateway":  # an HTTP server, not a skill service
        _serve_gateway(log_level)
        return
    try:
        spec = load_service(service)
    except LookupError as exc:
        fail(str(exc), code=2)
    try:
        settings = spec.settings()
    except ValueError as exc:
        fail(f"bad configuration for {spec.name}: {exc}", code=2)
    try:
        run_service(spec, settings)
    except StartupError as exc:
        fail(f"{spec.name} cannot start: {exc}", code=1)


def _serve_gateway(log_level: str | None) -> None:
    from agentvln.services.gateway.main import serve_gateway
    from agentvln.services.gateway.settings import GatewaySettings

    try:
        settings = GatewaySettings()
        settings.resolve_token()
    except (ValueError, OSError) as exc:
        fail(f"bad configuration for gateway: {exc}", code=2)
    serve_gateway(settings, log_level=log_level or "info")

"""``agentvln serve SERVICE``: run one service in the foreground.

SERVICE is a name from ``SERVICES`` (what each container of docker-compose.yml runs), or a
``path/to/file.py:NAME`` / ``package.module:NAME`` reference to a ``Service`` of your own.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Annotated

import typer

from agentvln.cli.common import fail, setup_logging
from agentvln.shared.service import Service, StartupError, run_service

# name -> module whose SERVICE attribute is the service: what docker-compose.yml's containers run.
# A name whose module is missing is reported as not implemented instead of starting something hollow.
SERVICES: dict[str, str] = {
    "sim": "agentvln.services.sim.main",
    "perception": "agentvln.services.perception.main",
    "planner": "agentvln.services.planner.main",
    "brain": "agentvln.services.brain.main",
    "robot": "agentvln.services.robot.main",
    "replay": "agentvln.services.robot.replay",
}


def _load_module(ref: str) -> object:
    path = Path(ref)
    if ref.endswith(".py"):
        if not path.is_file():
            raise LookupError(f"no such file: {ref}")
        spec = importlib.util.spec_from_file_location(f"agentvln_user_service_{path.stem}", path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module
        spec.loader.exec_module(module)
        return module
    try:
        return importlib.import_module(ref)
    except ModuleNotFoundError as exc:
        raise LookupError(f"cannot import {ref}: {exc}") from None


def load_service(target: str) -> Service:
    """Resolve SERVICE (a registered name or a module/file reference) to a ``Service``."""
    if target in SERVICES:
        module_name, attr = SERVICES[target], "SERVICE"
        if importlib.util.find_spec(module_name) is None:
            raise LookupError(f"service {target!r} is not implemented yet (see services/{target}/README.md)")
    elif ":" in target:
        module_name, _, attr = target.rpartition(":")
    else:
        raise LookupError(f"unknown service {target!r}; known: {', '.join(SERVICES)}, or give path/file.py:NAME")
    service = getattr(_load_module(module_name), attr, None)
    if not isinstance(service, Service):
        raise LookupError(f"{module_name}:{attr} is not an agentvln Service")
    return service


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

"""Running a service: what ``agentvln serve NAME`` does in each container and local process.

A service module exposes a ``Service``: its skill set, its settings class and an optional
lifespan (an async context manager that builds the state handlers see as ``ctx.state``, like
FastAPI's). ``run_service`` opens the Zenoh session, serves until SIGTERM or SIGINT, then
answers what is in flight, closes the session and returns - no hang at exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from agentvln.shared.config import ServiceSettings
from agentvln.shared.skills.declare import SkillSet
from agentvln.shared.skills.server import SkillServer
from agentvln.shared.zenoh_session import open_session

log = logging.getLogger(__name__)

class StartupError(RuntimeError):
    """A service cannot start (no device, unreadable file, ...): the CLI prints it on one line and exits 1."""


Lifespan = Callable[[Any, zenoh.Session], contextlib.AbstractAsyncContextManager[Any]]


@contextlib.asynccontextmanager
async def _no_state(settings: Any, session: zenoh.Session) -> AsyncIterator[None]:
    yield None


@dataclass(frozen=True)
class Service:
    """A deployable unit: one process, one folder under services/, one README."""

    name: str
    skills: SkillSet
    settings: type[ServiceSettings] = ServiceSettings
    lifespan: Lifespan = field(default=_no_state)
    description: str = ""


def install_stop_signals(stop: asyncio.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (a process started with ``&`` ignores SIGINT otherwise)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)


async def serve(service: Service, settings: ServiceSettings, stop: asyncio.Event,
                ready: Callable[[], None] | None = None) -> None:
    """Serve ``service`` until ``stop`` is set."""
    session = await asyncio.to_thread(open_session, settings)  # may wait for the router
    try:
        async with service.lifespan(settings, session) as state:
            server = SkillServer(session, settings.keys, service.skills, state=state,
                                 max_payload_bytes=settings.max_payload_bytes,
                                 max_concurrency=settings.max_concurrency, worker_threads=settings.worker_threads)
            await server.start()
            log.info("service %s ready: %d skills for %s", service.name, len(service.skills), settings.keys.prefix)
            if ready is not None:
                ready()
            try:
                await stop.wait()
            finally:
                await server.close()
    finally:
        session.close()


def run_service(service: Service, settings: ServiceSettings | None = None) -> None:
    """Blocking entry point with signal handling."""

    async def main() -> None:
        stop = asyncio.Event()
        install_stop_signals(stop)
        await serve(service, settings or service.settings(), stop)

    asyncio.run(main())

"""Running a service: what ``agentvln serve NAME`` does in each container and local process.

A service module exposes a ``Service``: its skill set, its settings class and an optional
lifespan (an async context manager that builds the state handlers see as ``ctx.state``, like
FastAPI's). ``run_service`` opens the Zenoh session, serves until SIGTERM or SIGINT, then
answers what is in flight, closes the session and returns - no hang at exit. A stop that comes
while the session is still waiting for its router ends the service at once, too.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from agentvln.shared.config import ServiceSettings, ZenohSettings
from agentvln.shared.skills.declare import SkillSet
from agentvln.shared.skills.server import SkillServer
from agentvln.shared.zenoh_session import endpoints, open_session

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


_opening: set[threading.Thread] = set()
"""Threads of ``open_session_or_stop`` still inside ``zenoh.open`` (or closing the session it gave)."""


async def open_session_or_stop(settings: ZenohSettings, stop: asyncio.Event) -> zenoh.Session | None:
    """Open a session, or return None if ``stop`` is set first.

    With connect retry (the default) ``zenoh.open`` blocks until a router answers, and nothing
    interrupts it. It runs on a daemon thread of its own, not ``asyncio.to_thread``, whose worker
    ``asyncio.run`` joins at exit. A session that opens after the stop is closed by that thread.
    Errors from opening are raised here. A process that returns while such a thread is still in
    ``zenoh.open`` must leave through ``exit_now_if_opening`` (see there).
    """
    loop = asyncio.get_running_loop()
    woke = asyncio.Event()
    lock = threading.Lock()
    slot: dict[str, Any] = {}  # "session" or "error" from the thread; "abandoned" from here

    def opener() -> None:
        try:
            try:
                session = open_session(settings)
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting coroutine
                with lock:
                    if "abandoned" not in slot:
                        slot["error"] = exc
            else:
                with lock:
                    keep = "abandoned" not in slot
                    if keep:
                        slot["session"] = session
                if not keep:
                    session.close()
        finally:
            _opening.discard(thread)
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits any more
            loop.call_soon_threadsafe(woke.set)

    thread = threading.Thread(target=opener, name="zenoh-open", daemon=True)
    _opening.add(thread)
    thread.start()
    waits = [asyncio.ensure_future(woke.wait()), asyncio.ensure_future(stop.wait())]
    try:
        await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in waits:
            task.cancel()
        with lock:
            session = slot.pop("session", None)
            error = slot.pop("error", None)
            slot["abandoned"] = True
        if session is not None and stop.is_set():
            session.close()
            session = None
    if error is not None:
        raise error
    return session


def exit_now_if_opening(code: int = 0) -> None:
    """End the process with status ``code`` (0 unless told) at once if a session is still being opened.

    Python 3.11 ends a daemon thread that wants the GIL back during interpreter shutdown with
    ``pthread_exit``, and unwinding that through zenoh's Rust frames aborts the process ("FATAL:
    exception not rethrown", status 134) - which is what happens when the router appears just as
    a stopped service exits. ``os._exit`` skips the shutdown; nothing ran that needs it (no
    session; the caller has closed whatever else it opened), and the log is flushed first.
    """
    if _opening:
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)


async def serve(service: Service, settings: ServiceSettings, stop: asyncio.Event,
                ready: Callable[[], None] | None = None) -> None:
    """Serve ``service`` until ``stop`` is set (also while still waiting for the router)."""
    session = await open_session_or_stop(settings, stop)
    if session is None:
        log.info("service %s stopped before connecting to %s", service.name, ", ".join(endpoints(settings)))
        return
    try:
        async with service.lifespan(settings, session) as state:
            server = SkillServer(session, settings.keys, service.skills, state=state,
                                 max_payload_bytes=settings.max_payload_bytes, max_items=settings.max_items,
                                 max_depth=settings.max_depth, max_concurrency=settings.max_concurrency,
                                 max_queued=settings.max_queued, worker_threads=settings.worker_threads)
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
    exit_now_if_opening()  # stopped while still waiting for the router

"""Assembles the gateway: lifespan (Zenoh session, SQLite, event hub), middleware, routers, dashboard."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import zenoh
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.middleware.trustedhost import TrustedHostMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from agentvln.services.gateway.deps import Connection, GatewayState, StreamSlots
from agentvln.services.gateway.hub import EventHub
from agentvln.services.gateway.metrics import Metrics
from agentvln.services.gateway.routes import health, robots, tasks
from agentvln.services.gateway.settings import GatewaySettings
from agentvln.services.gateway.store import TaskStore
from agentvln.shared import __version__
from agentvln.shared.skills import (
    SkillCallError,
    SkillInputRejected,
    SkillNotFound,
    SkillReplyError,
    SkillTimeout,
    SkillUnavailable,
)
from agentvln.shared.service import open_session_or_stop

log = logging.getLogger(__name__)
STATIC = Path(__file__).parent / "static"
# skill error code -> HTTP status, for replies the brain refuses
SKILL_CODES = {"queue_full": 429, "unknown_task": 404, "bad_options": 422, "invalid_input": 422}


def create_app(settings: GatewaySettings | None = None,
               on_connect_error: Callable[[BaseException], None] | None = None) -> FastAPI:
    """The gateway's ASGI app. Its HTTP side serves at once; the Zenoh side joins when the router
    answers (until then what needs Zenoh is 503, ``/readyz`` too). ``on_connect_error`` is told when
    the session cannot be opened at all (a bad config, or no router with connect retry off)."""
    settings = settings or GatewaySettings()
    token = settings.resolve_token()  # refuses a non-loopback bind without one, before anything opens
    where = ", ".join(settings.zenoh_connect)

    async def connect(app: FastAPI, store: TaskStore, stop: asyncio.Event) -> GatewayState | None:
        """Open the session (or give up when ``stop`` is set first) and start the Zenoh side."""
        try:
            session = await open_session_or_stop(settings, stop)
        except Exception as exc:  # noqa: BLE001 - ends the gateway (on_connect_error), said in one line
            app.state.connection.error = str(exc)
            log.error("gateway cannot connect to Zenoh at %s: %s", where, exc,
                      exc_info=not isinstance(exc, (zenoh.ZError, ValueError)))
            if on_connect_error is not None:
                on_connect_error(exc)
            return None
        if session is None:
            log.info("gateway stopped before connecting to %s", where)
            return None
        try:
            metrics = Metrics(store.counts)
            hub = EventHub(settings, session, store, metrics)
            await hub.start()
        except Exception as exc:
            await asyncio.to_thread(session.close)
            app.state.connection.error = f"its Zenoh side did not start ({exc})"
            log.exception("gateway: the Zenoh side did not start")
            if on_connect_error is not None:
                on_connect_error(exc)
            return None
        app.state.gateway = GatewayState(settings, session, store, hub, metrics, token,
                                         StreamSlots(settings.max_streams, settings.max_streams_per_client))
        log.info("gateway connected to Zenoh at %s", where)
        return app.state.gateway

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = TaskStore(settings.database)
        app.state.settings = settings
        app.state.connection = Connection(list(settings.zenoh_connect))
        stop = asyncio.Event()
        connecting = asyncio.ensure_future(connect(app, store, stop))
        log.info("gateway on http://%s:%d (database %s), connecting to Zenoh at %s", settings.host, settings.port,
                 settings.database, where)
        try:
            yield
        finally:
            stop.set()  # a gateway stopped while still waiting for its router stops at once
            state = await connecting
            if state is not None:
                await state.hub.stop()
                await asyncio.to_thread(state.session.close)
            store.close()

    app = FastAPI(title="AgentVLN gateway", version=__version__, lifespan=lifespan,
                  description="Submit navigation instructions, follow their events, latch the e-stop.",
                  generate_unique_id_function=lambda route: f"{route.tags[0]}-{route.name}" if route.tags else route.name)
    _install_errors(app)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["Authorization", "Content-Type", "Last-Event-ID"])
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.middleware("http")(_timed)
    # outermost: a Host no one configured (DNS rebinding: evil.example resolving to 127.0.0.1) is 400
    # before any route, WebSocket included; every answer says nosniff
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=settings.trusted_hosts)
    app.add_middleware(NoSniff)
    for module in (tasks, robots, health):
        app.include_router(module.router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def dashboard() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    return app


def _install_errors(app: FastAPI) -> None:
    """Skill failures become 4xx/5xx with a one-line detail; validation errors read as sentences."""

    @app.exception_handler(SkillCallError)
    async def skill_error(_: Request, exc: SkillCallError) -> JSONResponse:
        if isinstance(exc, (SkillUnavailable, SkillNotFound)):
            code = 503
        elif isinstance(exc, SkillTimeout):
            code = 504
        elif isinstance(exc, (SkillReplyError, SkillInputRejected)):
            code = SKILL_CODES.get(exc.code, 502)
        else:
            code = 502
        return JSONResponse({"detail": str(exc)}, status_code=code)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors()[:5]:
            where = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
            parts.append(f"{where}: {err.get('msg', 'invalid')}" if where else str(err.get("msg", "invalid")))
        return JSONResponse({"detail": "; ".join(parts) or "invalid request"}, status_code=422)


async def _timed(request: Request, call_next: Any) -> Any:
    started = time.perf_counter()
    response = await call_next(request)
    route = request.scope.get("route")
    path = route.path if isinstance(route, APIRoute) else "other"
    gateway = getattr(request.app.state, "gateway", None)
    if gateway is not None:
        gateway.metrics.http.labels(request.method, path, str(response.status_code)).observe(
            time.perf_counter() - started)
    return response


class NoSniff:
    """``X-Content-Type-Options: nosniff`` on every response: a browser renders what the type says
    (a frame as an image), never HTML it guessed from the bytes."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_nosniff(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), (b"x-content-type-options", b"nosniff")]
            await send(message)

        await self.app(scope, receive, send_nosniff)


class BodyLimit:
    """413 for bodies over the limit, declared or streamed, before any route reads them."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            await _too_large(scope, receive, send, self.max_bytes)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise _TooLarge
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await _too_large(scope, receive, send, self.max_bytes)


class _TooLarge(Exception):
    pass


async def _too_large(scope: Scope, receive: Receive, send: Send, limit: int) -> None:
    response = JSONResponse({"detail": f"request body larger than {limit} bytes"}, status_code=413)
    await response(scope, receive, send)

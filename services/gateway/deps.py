"""Injectables of the routes: the gateway's state, the access levels (read, read a stream or an
image, mutate), the WebSocket Origin check and the stream caps."""

from __future__ import annotations

import secrets
from collections import Counter
from dataclasses import dataclass, field
from typing import Annotated
from urllib.parse import urlsplit

import zenoh
from fastapi import Depends, HTTPException, Request, WebSocket
from starlette.requests import HTTPConnection

from agentvln.services.gateway.hub import EventHub
from agentvln.services.gateway.metrics import Metrics
from agentvln.services.gateway.settings import GatewaySettings
from agentvln.services.gateway.store import TaskStore


@dataclass
class GatewayState:
    settings: GatewaySettings
    session: zenoh.Session
    store: TaskStore
    hub: EventHub
    metrics: Metrics
    token: str
    streams: StreamSlots = field(default_factory=lambda: StreamSlots(64, 8))


@dataclass
class Connection:
    """The Zenoh side as the HTTP side sees it: the gateway serves HTTP while it waits for its router."""

    endpoints: list[str]
    error: str | None = None  # zenoh.open failed (the gateway is exiting)

    def not_ready(self) -> str:
        where = ", ".join(self.endpoints)
        if self.error is not None:
            return f"the gateway cannot connect to Zenoh at {where}: {self.error}"
        return f"not connected yet: the gateway is waiting for its Zenoh router at {where}"


def connected_state(app: object) -> GatewayState | None:
    """The gateway's state once its Zenoh session is open, else None."""
    return getattr(app.state, "gateway", None)  # type: ignore[attr-defined]


def not_connected(app: object) -> HTTPException:
    connection: Connection | None = getattr(app.state, "connection", None)  # type: ignore[attr-defined]
    detail = connection.not_ready() if connection is not None else "the gateway is not started"
    return HTTPException(503, detail, headers={"Retry-After": "1"})


def get_state(request: Request) -> GatewayState:
    """503 (with Retry-After) until the Zenoh session is open."""
    state = connected_state(request.app)
    if state is None:
        raise not_connected(request.app)
    return state


StateDep = Annotated[GatewayState, Depends(get_state)]


def presented_token(conn: HTTPConnection, *, query: bool = False) -> str | None:
    """``Authorization: Bearer <t>``; ``?access_token=<t>`` too where ``query`` (EventSource, WebSocket
    and ``<img>`` cannot set headers). Never on a mutating route: a URL ends up in logs, histories and
    Referer headers, and a link or form could carry it."""
    auth = conn.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return conn.query_params.get("access_token") if query else None


def token_ok(state: GatewayState, given: str | None) -> bool:
    return given is not None and secrets.compare_digest(given.encode(), state.token.encode())


def _unauthorized() -> HTTPException:
    return HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})


def require_token(request: Request, state: StateDep) -> None:
    """Mutating endpoints: always, in the Authorization header."""
    if not token_ok(state, presented_token(request)):
        raise _unauthorized()


def require_read(request: Request, state: StateDep) -> None:
    """Reading endpoints: only when the gateway listens beyond loopback; in the header."""
    if not state.settings.loopback and not token_ok(state, presented_token(request)):
        raise _unauthorized()


def require_read_media(request: Request, state: StateDep) -> None:
    """Event streams and images (GET only): like ``require_read``, the token may be in the query too."""
    if not state.settings.loopback and not token_ok(state, presented_token(request, query=True)):
        raise _unauthorized()


def websocket_allowed(websocket: WebSocket, state: GatewayState) -> bool:
    return state.settings.loopback or token_ok(state, presented_token(websocket, query=True))


def origin_allowed(websocket: WebSocket, state: GatewayState) -> bool:
    """A browser's WebSocket is not held to the same-origin policy, so any page could read a loopback
    gateway's events through one: its Origin must be the gateway's own (the Host it asked for) or one of
    ``cors_origins``. No Origin at all is a client that is not a browser."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    if origin in state.settings.cors_origins:
        return True
    parts = urlsplit(origin)
    return parts.scheme in ("http", "https") and parts.netloc.lower() == websocket.headers.get("host", "").lower()


@dataclass
class StreamSlots:
    """At most ``total`` SSE and WebSocket streams at once, ``per_client`` of them from one address.

    Each open stream holds a socket; without a cap a client can take every file descriptor the
    process may open, and then not even ``POST /v1/estop`` is accepted.
    """

    total: int
    per_client: int
    open: Counter[str] = field(default_factory=Counter)

    def take(self, client: str) -> str | None:
        """None with a slot taken (give it back with ``give``), else which cap refused: global or client."""
        if sum(self.open.values()) >= self.total:
            return "global"
        if self.open[client] >= self.per_client:
            return "client"
        self.open[client] += 1
        return None

    def give(self, client: str) -> None:
        self.open[client] -= 1
        if self.open[client] <= 0:
            del self.open[client]


Mutating = [Depends(require_token)]
Reading = [Depends(require_read)]
ReadingMedia = [Depends(require_read_media)]

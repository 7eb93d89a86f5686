"""Injectables of the routes: the gateway's state and the two access levels (read, mutate)."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Annotated

import zenoh
from fastapi import Depends, HTTPException, Request, WebSocket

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


def presented_token(headers: dict[str, str] | object, query: dict[str, str] | object) -> str | None:
    """``Authorization: Bearer <t>``, or ``?access_token=<t>`` (EventSource and WebSocket cannot set headers)."""
    auth = headers.get("authorization", "")  # type: ignore[attr-defined]
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return query.get("access_token")  # type: ignore[attr-defined, no-any-return]


def token_ok(state: GatewayState, given: str | None) -> bool:
    return given is not None and secrets.compare_digest(given.encode(), state.token.encode())


def require_token(request: Request, state: StateDep) -> None:
    """Mutating endpoints: always."""
    if not token_ok(state, presented_token(request.headers, request.query_params)):
        raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})


def require_read(request: Request, state: StateDep) -> None:
    """Reading endpoints: only when the gateway listens beyond loopback."""
    if not state.settings.loopback:
        require_token(request, state)


def websocket_allowed(websocket: WebSocket, state: GatewayState) -> bool:
    return state.settings.loopback or token_ok(state, presented_token(websocket.headers, websocket.query_params))


Mutating = [Depends(require_token)]
Reading = [Depends(require_read)]

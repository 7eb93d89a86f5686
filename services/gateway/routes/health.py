"""Liveness, readiness (router and services reachable) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from agentvln.shared import __version__
from agentvln.services.gateway.deps import Reading, StateDep, connected_state
from agentvln.services.gateway.models import Health, Readiness
from agentvln.shared.skills import SkillCallError

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The gateway process answers."""
    return Health(version=__version__)


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}})
async def readyz(request: Request) -> Response:
    """Ready when a Zenoh router is connected and every required service has live skills."""
    state = connected_state(request.app)
    if state is None:  # still waiting for the router: nothing is live yet
        s = request.app.state.settings
        body = Readiness(ready=False, router=False, services={name: False for name in [*s.required_services, s.body]})
        return JSONResponse(body.model_dump(), status_code=503, headers={"Retry-After": "1"})
    s = state.settings
    router_ok = s.zenoh_mode != "client" or bool(list(state.session.info.routers_zid()))
    live: set[str] = set()
    if router_ok:
        try:
            live = {ref.service for ref in await state.hub.client(s.robot).list_skills(timeout=1.0)}
        except SkillCallError:
            live = set()
    services = {name: name in live for name in [*s.required_services, s.body]}
    ready = router_ok and all(services.values())
    body = Readiness(ready=ready, router=router_ok, services=services)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get("/metrics", dependencies=Reading, response_class=Response,
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}})
async def metrics(state: StateDep) -> Response:
    """Task counts, task-event lag, per-phase skill latencies, HTTP latencies."""
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

"""Tasks: submit, list, read, cancel, and their events as SSE and WebSocket."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Callable
from typing import Annotated

from pydantic import ValidationError
from fastapi import (APIRouter, Header, HTTPException, Path, Query, Request, Response, WebSocket, WebSocketDisconnect,
                     status)
from fastapi.responses import JSONResponse
from sse_starlette import EventSourceResponse
from starlette.types import Receive, Scope, Send

from agentvln.shared.contracts.brain import MAX_SEQ, SubmitRequest, TaskRef
from agentvln.services.gateway.deps import (
    GatewayState,
    Mutating,
    Reading,
    ReadingMedia,
    StateDep,
    connected_state,
    not_connected,
    origin_allowed,
    websocket_allowed,
)
from agentvln.services.gateway.models import ErrorBody, TaskCreate, TaskLinks, TaskPublic, TasksPublic
from agentvln.services.gateway.store import TaskRow
from agentvln.shared.contracts.brain import TaskEvent
from agentvln.shared.messages import Task, TaskState

router = APIRouter(prefix="/v1/tasks", tags=["tasks"])
TaskId = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-.]+$")]
ERRORS = {401: {"model": ErrorBody}, 404: {"model": ErrorBody}, 503: {"model": ErrorBody}}
STREAM_ERRORS = {**ERRORS, 429: {"model": ErrorBody}}
After = Annotated[int, Query(ge=-1, le=MAX_SEQ, description="start after this event seq")]


def public(row: TaskRow) -> TaskPublic:
    base = f"/v1/tasks/{row.task.task_id}"
    return TaskPublic(**row.task.model_dump(), robot=row.robot, last_seq=row.last_seq,
                      links=TaskLinks(self=base, events=f"{base}/events", websocket=f"{base}/ws"))


def _row(state: GatewayState, task_id: str) -> TaskRow:
    row = state.store.get(task_id)
    if row is None:
        raise HTTPException(404, f"no task {task_id!r}")
    return row


@router.post("", status_code=status.HTTP_202_ACCEPTED, dependencies=Mutating, response_model=TaskPublic,
             responses={**ERRORS, 422: {"model": ErrorBody}, 429: {"model": ErrorBody}})
async def create_task(body: TaskCreate, state: StateDep, response: Response) -> TaskPublic:
    """Queue a navigation instruction for a robot's brain; follow it at links.events."""
    s = state.settings
    if len(body.instruction) > s.max_instruction_chars:
        raise HTTPException(422, f"instruction is longer than {s.max_instruction_chars} characters")
    robot = body.robot or s.robot
    if not await state.hub.brain_alive(robot):
        if robot not in state.hub.brains:
            raise HTTPException(404, f"no brain serves robot {robot!r}")
        # a brain that was there and is gone is usually being restarted (agentvln up, compose): try again soon
        raise HTTPException(503, f"no brain serves robot {robot!r} (it is gone: restarting?)",
                            headers={"Retry-After": "2"})
    try:
        request = SubmitRequest(instruction=body.instruction, episode_id=body.episode_id, options=body.options)
    except ValidationError as exc:  # the brain's own limits, where they are tighter than the gateway's
        raise HTTPException(422, f"the brain would refuse this task: {exc.errors()[0]['msg']}") from None
    task = await state.hub.client(robot).call("brain/submit", request, output=Task, timeout=s.skill_timeout_s)
    state.store.upsert_task(task, robot)
    state.metrics.submitted.labels(robot).inc()
    row = state.store.get(task.task_id)
    assert row is not None
    response.headers["Location"] = f"/v1/tasks/{task.task_id}"
    return public(row)


@router.get("", dependencies=Reading, response_model=TasksPublic)
async def read_tasks(state: StateDep, limit: Annotated[int, Query(ge=1, le=500)] = 50,
                     offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
                     task_state: Annotated[TaskState | None, Query(alias="state")] = None,
                     robot: Annotated[str | None, Query(max_length=64)] = None) -> TasksPublic:
    """Task records, newest first."""
    rows, count = state.store.list(limit=limit, offset=offset, state=task_state, robot=robot)
    return TasksPublic(data=[public(r) for r in rows], count=count, limit=limit, offset=offset)


@router.get("/{task_id}", dependencies=Reading, response_model=TaskPublic, responses=ERRORS)
async def read_task(task_id: TaskId, state: StateDep) -> TaskPublic:
    """One task record: state, reason, steps, decisions, times."""
    return public(_row(state, task_id))


@router.delete("/{task_id}", status_code=status.HTTP_202_ACCEPTED, dependencies=Mutating, response_model=TaskPublic,
               responses={**ERRORS, 409: {"model": ErrorBody}})
async def cancel_task(task_id: TaskId, state: StateDep) -> TaskPublic:
    """Cancel a queued or running task; a running one stops the body."""
    row = _row(state, task_id)
    if row.task.state.terminal:
        raise HTTPException(409, f"task {task_id} already ended ({row.task.state.value})")
    task = await state.hub.client(row.robot).call("brain/cancel", TaskRef(task_id=task_id), output=Task,
                                                  timeout=state.settings.skill_timeout_s)
    state.store.upsert_task(task, row.robot)
    updated = state.store.get(task_id)
    assert updated is not None
    return public(updated)


def _start_after(after: int | None, last_event_id: str | None) -> int:
    if last_event_id is not None:
        text = last_event_id.strip()
        if not (text.isascii() and text.lstrip("-").isdigit()) or not -1 <= int(text) <= MAX_SEQ:
            raise HTTPException(422, f"Last-Event-ID must be an event sequence number (-1 to {MAX_SEQ})")
        return int(text)
    return -1 if after is None else after


def _stream_refused(state: GatewayState, cap: str) -> tuple[int, str]:
    """The status and sentence for a stream over a cap (the client's own: 429; everyone's: 503)."""
    state.metrics.refused_streams.labels(cap).inc()
    if cap == "client":
        return 429, f"too many streams open from this address (at most {state.streams.per_client})"
    return 503, f"too many streams open (at most {state.streams.total})"


class CountedStream(EventSourceResponse):
    """An SSE response that gives its stream slot back however it ends (done, client gone, cancelled)."""

    def __init__(self, *args: object, release: Callable[[], None], **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._release = release

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._release()


def _sse(event: TaskEvent) -> dict[str, str]:
    return {"id": str(event.seq), "event": event.kind, "data": event.model_dump_json()}  # every field, null or not


@router.get("/{task_id}/events", dependencies=ReadingMedia, responses={
    **STREAM_ERRORS, 200: {"content": {"text/event-stream": {}}, "description": "the task's events"}})
async def stream_events(request: Request, task_id: TaskId, state: StateDep, after: After | None = None,
                        follow: Annotated[bool, Query(description="keep streaming until the task ends")] = True,
                        last_event_id: Annotated[str | None, Header(max_length=32)] = None) -> Response:
    """The task's events as Server-Sent Events (id = seq); the stream ends with the task.

    At most ``max_streams`` streams (SSE and WebSocket) at once, ``max_streams_per_client`` from one
    address: beyond them 503 / 429, on a connection that is then closed.
    """
    _row(state, task_id)
    start = _start_after(after, last_event_id)
    client = request.client.host if request.client else ""
    refused = state.streams.take(client)
    if refused is not None:
        code, detail = _stream_refused(state, refused)
        return JSONResponse({"detail": detail}, status_code=code, headers={"Retry-After": "5", "Connection": "close"})

    async def events():  # noqa: ANN202
        async for event in state.hub.follow(task_id, start, live=follow):
            if event is not None:
                yield _sse(event)

    return CountedStream(events(), ping=10, headers={"Cache-Control": "no-store"},
                         release=lambda: state.streams.give(client))


@router.get("/{task_id}/frames/{seq}.jpg", dependencies=ReadingMedia, responses={
    **ERRORS, 200: {"content": {"image/jpeg": {}}, "description": "the frame of a decision"}})
async def read_frame(task_id: TaskId, seq: Annotated[int, Path(ge=0, le=MAX_SEQ)], state: StateDep) -> Response:
    """The camera frame a decision was made on (as the brain sent it, downscaled)."""
    jpeg = state.store.frame(task_id, seq)
    if jpeg is None:
        raise HTTPException(404, f"no frame for event {seq} of task {task_id!r}")
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400, immutable"})


@router.websocket("/{task_id}/ws")
async def task_websocket(websocket: WebSocket, task_id: str, after: str = "-1") -> None:
    """The same events as /events, one JSON text message each; closes with the task.

    Refused before the handshake completes (an HTTP status): 403 an Origin of another site, 401 no
    token where one is needed, 404 an unknown task, 422 a bad ``after``, 429 / 503 the stream caps.
    """
    state = connected_state(websocket.app)
    if state is None:  # 1013: try again later
        reason = str(not_connected(websocket.app).detail).encode()[:123].decode(errors="ignore")  # a close reason's limit
        await websocket.close(code=1013, reason=reason)
        return
    if not origin_allowed(websocket, state):
        await _deny(websocket, 403, "a WebSocket from another site's page (Origin) is not accepted")
        return
    if not websocket_allowed(websocket, state):
        await _deny(websocket, 401, "missing or wrong bearer token")
        return
    start = after.strip()
    if len(start) > 9 or not (start.isascii() and start.lstrip("-").isdigit()) or not -1 <= int(start) <= MAX_SEQ:
        await _deny(websocket, 422, f"after must be an event sequence number (-1 to {MAX_SEQ})")
        return
    if state.store.get(task_id) is None:
        await _deny(websocket, 404, f"no task {task_id!r}")
        return
    client = websocket.client.host if websocket.client else ""
    refused = state.streams.take(client)
    if refused is not None:
        await _deny(websocket, *_stream_refused(state, refused))
        return
    try:
        await _serve_websocket(websocket, state, task_id, int(start))
    finally:
        state.streams.give(client)


async def _deny(websocket: WebSocket, code: int, detail: str) -> None:
    """Refuse the handshake with an HTTP status and a JSON detail (a plain 403 where the server cannot)."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(JSONResponse({"detail": detail}, status_code=code,
                                                          headers={"Connection": "close"}))
    else:
        await websocket.close(code=1008, reason=detail.encode()[:123].decode(errors="ignore"))


async def _serve_websocket(websocket: WebSocket, state: GatewayState, task_id: str, after: int) -> None:
    await websocket.accept()
    sender = asyncio.ensure_future(_send_events(websocket, state, task_id, after))
    receiver = asyncio.ensure_future(_drain(websocket))
    done, pending = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
    if sender in done and sender.exception() is None:
        with contextlib.suppress(Exception):
            await websocket.close(code=1000, reason="task ended")


async def _send_events(websocket: WebSocket, state: GatewayState, task_id: str, after: int) -> None:
    async for event in state.hub.follow(task_id, after):
        message = {"type": "ping"} if event is None else json.loads(event.model_dump_json())
        await websocket.send_text(json.dumps(message))


async def _drain(websocket: WebSocket) -> None:
    """Read (and ignore) what the client sends, to notice it leaving."""
    with contextlib.suppress(WebSocketDisconnect):
        while True:
            await websocket.receive_text()

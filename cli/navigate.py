"""``agentvln navigate "instruction"``: submit a task to the gateway and follow it in the terminal.

Exits 0 when the task succeeds, 1 when it fails or is cancelled, 2 on a usage or connection error,
130 after Ctrl-C (which cancels the task first). A dropped event stream is resumed where it broke
(Last-Event-ID), so no event is shown twice or missed.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import httpx
import typer
from rich.live import Live
from rich.spinner import Spinner
from pydantic import ValidationError
from rich.text import Text

from agentvln.cli.common import ConnectOpt, NamespaceOpt, RobotOpt, err_console, fail, out_console
from agentvln.services.gateway.models import TaskCreate, TaskPublic
from agentvln.shared.contracts.brain import DecisionRecord, StateRecord, TaskEvent
from agentvln.shared.messages import TaskOptions, TaskState

log = logging.getLogger(__name__)


def find_token(explicit: str | None) -> str | None:
    """--token, else AGENTVLN_GATEWAY_TOKEN, else the token file a local gateway keeps."""
    if explicit:
        return explicit
    if os.environ.get("AGENTVLN_GATEWAY_TOKEN"):
        return os.environ["AGENTVLN_GATEWAY_TOKEN"]
    from agentvln.services.gateway.settings import default_data_dir

    data_dir = os.environ.get("AGENTVLN_GATEWAY_DATA_DIR")
    path = (Path(data_dir) if data_dir else default_data_dir()) / "gateway.token"
    try:
        return path.read_text().strip() or None
    except OSError:
        return None


def navigate(
    instruction: Annotated[str | None, typer.Argument(help="what the robot should do (default: the episode's)")] = None,
    gateway: Annotated[str, typer.Option(envvar="AGENTVLN_GATEWAY_URL", help="gateway base URL")] = "http://127.0.0.1:8080",
    token: Annotated[str | None, typer.Option(help="bearer token [env AGENTVLN_GATEWAY_TOKEN, or the local token file]",
                                              show_default=False)] = None,
    episode: Annotated[str | None, typer.Option(help="simulator: reset to this episode id first (needs Zenoh)")] = None,
    episodes_file: Annotated[str | None, typer.Option(help="with --episode: the R2R-CE file the sim should read")] = None,
    backend: Annotated[str | None, typer.Option(help="override the brain's backend for this task")] = None,
    max_steps: Annotated[int | None, typer.Option(min=1, help="primitive actions allowed")] = None,
    timeout: Annotated[float, typer.Option(min=1, help="give up following after this many seconds")] = 1800.0,
    connect: ConnectOpt = None, robot: RobotOpt = None, namespace: NamespaceOpt = None,
) -> None:
    """Submit an instruction and stream its progress until the task ends."""
    headers = {"Accept": "application/json"}
    bearer = find_token(token)
    if bearer:
        headers["Authorization"] = f"Bearer {bearer}"
    if episode is not None:
        instruction = _reset_episode(episode, episodes_file, instruction, connect, robot, namespace)
    if not instruction or not instruction.strip():
        fail("give an instruction (or --episode ID to use an episode's)", code=2)
    try:
        body = TaskCreate(instruction=instruction, robot=robot or None, episode_id=episode,
                          options=TaskOptions(backend=backend, max_steps=max_steps))
    except ValidationError as exc:
        fail(f"cannot submit this task: {exc.errors()[0]['loc']}: {exc.errors()[0]['msg']}", code=2)
    base = gateway.rstrip("/")
    with httpx.Client(base_url=base, headers=headers, timeout=httpx.Timeout(15.0, read=30.0)) as http:
        try:
            reply = http.post("/v1/tasks", content=body.model_dump_json(exclude_none=True),
                              headers={"Content-Type": "application/json"})
        except httpx.HTTPError as exc:
            fail(f"cannot reach the gateway at {base} ({exc}); start it with `agentvln up`", code=2)
        if reply.status_code != 202:
            fail(f"the gateway refused the task ({reply.status_code}): {_detail(reply)}", code=2)
        try:
            task = TaskPublic.model_validate_json(reply.content)
        except ValidationError as exc:
            fail(f"the gateway's reply is not a task ({exc.error_count()} errors): is {base} an AgentVLN gateway?",
                 code=2)
        err_console.print(f"task {task.task_id} on {task.robot}: {instruction}", highlight=False)
        try:
            final = _follow(http, task.task_id, timeout)
        except KeyboardInterrupt:
            http.delete(f"/v1/tasks/{task.task_id}")
            err_console.print(f"cancelled task {task.task_id}")
            raise typer.Exit(130) from None
    state = final.state.value if final.state else "?"
    totals = final.data if isinstance(final.data, StateRecord) else StateRecord()
    colour = "green" if final.state is TaskState.SUCCEEDED else "red"
    out_console.print(f"[bold {colour}]{state}[/]: {final.message} ({_count(totals.steps)} steps, "
                      f"{_count(totals.decisions)} decisions)", highlight=False)
    raise typer.Exit(0 if final.state is TaskState.SUCCEEDED else 1)


def _count(value: int | None) -> str:
    return "?" if value is None else str(value)


def _detail(reply: httpx.Response) -> str:
    try:
        return str(reply.json().get("detail", reply.text))
    except ValueError:
        return reply.text[:300]


def _follow(http: httpx.Client, task_id: str, timeout: float) -> TaskEvent:
    """Print decisions as they come, with a live status line; return the terminal state event."""
    deadline = time.monotonic() + timeout
    last_id: str | None = None
    status = Spinner("dots", text=Text("queued"))
    with Live(status, console=err_console, transient=True, refresh_per_second=8):
        while time.monotonic() < deadline:
            try:
                for event in _sse(http, task_id, last_id):
                    last_id = str(event.seq)
                    if isinstance(d := event.data, DecisionRecord):
                        raw = d.raw.replace("\n", " ")[:80]
                        err_console.print(f"  #{d.decision} {event.message}: {raw}", highlight=False, markup=False)
                        status.update(text=Text(f"running · {d.decision} decisions · {d.steps} steps"))
                    elif event.state is not None and event.state.terminal:
                        return event
                    else:
                        status.update(text=Text(f"{event.state.value if event.state else ''} · {event.message}"))
            except httpx.HTTPError as exc:  # the stream broke: resume after the last event seen
                status.update(text=Text(f"reconnecting ({type(exc).__name__})"))
                time.sleep(1.0)
    fail(f"gave up following task {task_id} after {timeout:.0f} s (it may still be running)", code=1)
    raise AssertionError  # unreachable


def _sse(http: httpx.Client, task_id: str, last_id: str | None) -> Iterator[TaskEvent]:
    """The task's events; one that does not read as an event (a gateway of another version) is skipped."""
    headers = {"Accept": "text/event-stream"}
    if last_id is not None:
        headers["Last-Event-ID"] = last_id
    with http.stream("GET", f"/v1/tasks/{task_id}/events", headers=headers,
                     timeout=httpx.Timeout(15.0, read=60.0)) as reply:
        if reply.status_code != 200:
            fail(f"cannot follow task {task_id} ({reply.status_code}): {reply.read().decode(errors='replace')[:300]}")
        data: list[str] = []
        for line in reply.iter_lines():
            if line.startswith("data:"):
                data.append(line[5:].lstrip())
            elif not line and data:
                try:
                    yield TaskEvent.model_validate_json("\n".join(data))
                except ValidationError as exc:
                    log.debug("skipped an event that does not read: %s", exc)
                data = []


def _reset_episode(episode: str, episodes_file: str | None, instruction: str | None, connect: str | None,
                   robot: str | None, namespace: str | None) -> str | None:
    """Load the episode in the simulator (over Zenoh) and return its instruction unless one was given."""
    import asyncio

    from agentvln.cli.common import open_cli_session, zenoh_settings
    from agentvln.shared.contracts.sim import ResetRequest, ResetResult
    from agentvln.shared.skills import SkillCallError, SkillClient

    settings = zenoh_settings(connect, robot, namespace)
    session = open_cli_session(settings)
    request = ResetRequest(episode_id=int(episode) if episode.isdigit() else episode)
    if episodes_file:  # a file here is sent as an absolute path: the sim's working directory differs
        request.episodes_file = str(Path(episodes_file).resolve()) if Path(episodes_file).exists() else episodes_file
    try:
        result = asyncio.run(SkillClient(session, settings.keys).call("sim/reset", request, output=ResetResult,
                                                                      timeout=60))
    except SkillCallError as exc:
        fail(f"cannot reset the simulator to episode {episode}: {exc}", code=2)
    finally:
        session.close()
    err_console.print(f"sim: episode {result.episode_id} in {result.scene_id}", highlight=False)
    return instruction or result.instruction

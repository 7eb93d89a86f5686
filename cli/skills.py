"""``agentvln skills list | describe | call``: probe the live skills of a robot.

Exit codes of ``call``: 0 ok, 1 the skill replied with an error, 2 no reply (no such skill, it
died, or it timed out).
"""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from agentvln.cli.common import ConnectOpt, NamespaceOpt, RobotOpt, fail, open_cli_session, out_console, zenoh_settings
from agentvln.shared.codec import Encoding
from agentvln.shared.skills import (
    SkillBadReply,
    SkillClient,
    SkillNotFound,
    SkillReplyError,
    SkillTimeout,
    SkillUnavailable,
)

app = typer.Typer(help="List, describe and call the skills of a robot.", no_args_is_help=True)

EXIT_OK, EXIT_SKILL_ERROR, EXIT_NO_REPLY = 0, 1, 2


def _run(connect: str | None, robot: str | None, namespace: str | None, job: Any) -> Any:
    settings = zenoh_settings(connect, robot, namespace)
    session = open_cli_session(settings)
    try:
        return asyncio.run(job(SkillClient(session, settings.keys)))
    finally:
        session.close()


@app.command("list")
def list_skills(
    connect: ConnectOpt = None, robot: RobotOpt = None, namespace: NamespaceOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
) -> None:
    """List live skills with their tau class and description."""

    async def job(client: SkillClient) -> Any:
        refs = await client.list_skills()
        descriptions = {d.key: d for d in await client.describe_all()}
        return refs, descriptions

    refs, descriptions = _run(connect, robot, namespace, job)
    rows = [{"skill": r.qualified_name, "key": r.key,
             "tau": descriptions[r.key].tau.value if r.key in descriptions else None,
             "description": descriptions[r.key].description if r.key in descriptions else None} for r in refs]
    if as_json:
        sys.stdout.write(json.dumps(rows, indent=2) + "\n")
        return
    table = Table("skill", "tau", "description", title=f"{len(rows)} live skills")
    for row in rows:
        table.add_row(row["skill"], row["tau"] or "?", (row["description"] or "(no describe reply)").splitlines()[0])
    out_console.print(table)


@app.command()
def describe(
    name: Annotated[str, typer.Argument(help="'service/skill', or a skill name that is unique")],
    connect: ConnectOpt = None, robot: RobotOpt = None, namespace: NamespaceOpt = None,
    timeout: Annotated[float, typer.Option(help="seconds")] = 3.0,
) -> None:
    """Print a skill's description and JSON schemas."""

    async def job(client: SkillClient) -> Any:
        return await client.describe(name, timeout=timeout)

    try:
        description = _run(connect, robot, namespace, job)
    except (SkillUnavailable, SkillTimeout, SkillNotFound) as exc:
        fail(str(exc), code=EXIT_NO_REPLY)
    except (SkillReplyError, SkillBadReply) as exc:
        fail(str(exc), code=EXIT_SKILL_ERROR)
    sys.stdout.write(description.model_dump_json(indent=2) + "\n")


def _request_bytes(request: str) -> bytes:
    """The request as typed, ``@file`` for a file, or ``-`` for stdin. Sent as is: the skill judges it."""
    if request == "-":
        return sys.stdin.buffer.read()
    if request.startswith("@"):
        try:
            return Path(request[1:]).read_bytes()
        except OSError as exc:
            raise typer.BadParameter(f"cannot read {request[1:]}: {exc.strerror}") from None
    return request.encode()


@app.command()
def call(
    name: Annotated[str, typer.Argument(help="'service/skill', or a skill name that is unique")],
    request: Annotated[str, typer.Argument(help="request JSON, @FILE, or - for stdin")] = "{}",
    connect: ConnectOpt = None, robot: RobotOpt = None, namespace: NamespaceOpt = None,
    timeout: Annotated[float, typer.Option(help="seconds to wait for the reply")] = 30.0,
) -> None:
    """Call a skill with a JSON request and print its JSON reply (exit 0 ok, 1 skill error, 2 no reply)."""
    payload = _request_bytes(request)

    async def job(client: SkillClient) -> Any:
        return await client.call_raw(name, payload, encoding=Encoding.JSON, timeout=timeout)

    try:
        result = _run(connect, robot, namespace, job)
    except (SkillUnavailable, SkillTimeout, SkillNotFound) as exc:
        fail(str(exc), code=EXIT_NO_REPLY)
    except (SkillReplyError, SkillBadReply) as exc:
        fail(str(exc), code=EXIT_SKILL_ERROR)
    sys.stdout.write(json.dumps(result, indent=2) + "\n")

"""``agentvln record`` and ``agentvln replay``: a body's stream to MCAP and back through the body contract."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Annotated

import typer

from agentvln.cli.common import (
    ConnectOpt,
    NamespaceOpt,
    RobotOpt,
    err_console,
    fail,
    out_console,
    setup_logging,
    zenoh_settings,
)
from agentvln.shared.service import StartupError, exit_now_if_opening, install_stop_signals


def record(
    out: Annotated[Path, typer.Argument(help="MCAP file to write (opens in Foxglove)")],
    duration: Annotated[float | None, typer.Option(
        help="stop this many seconds after the start, the wait for a router included (default: Ctrl-C)")] = None,
    body: Annotated[str, typer.Option(help="the body service, asked once per scene for instance categories")] = "sim",
    force: Annotated[bool, typer.Option("--force", help="overwrite OUT if it exists")] = False,
    connect: ConnectOpt = None, robot: RobotOpt = None, namespace: NamespaceOpt = None,
) -> None:
    """Record frames, poses, commands, body states and task events of one robot until Ctrl-C / SIGTERM.

    Waits for a Zenoh router if none answers yet; stopped before one does, it writes no file (exit 0; 1 when --duration ran out).
    """
    from agentvln.services.robot.recording import BodyRecorder

    setup_logging()
    if duration is not None and duration <= 0:
        fail("--duration must be positive", code=2)
    if out.exists() and not force:
        fail(f"{out} exists; pass --force to overwrite it", code=2)
    if not out.parent.is_dir():
        fail(f"no such folder: {out.parent}", code=2)
    settings = zenoh_settings(connect, robot, namespace)
    recorder = BodyRecorder(out, settings, body=body)

    stop = asyncio.Event()

    async def main() -> dict[str, int] | None:
        install_stop_signals(stop)
        out_console.print(f"recording {settings.keys.prefix} to {out} (Ctrl-C to stop)")
        return await recorder.run(stop, duration)

    try:
        counts = asyncio.run(main())
    except OSError as exc:
        fail(f"cannot write {out}: {exc.strerror or exc}")
    if counts is None:  # stopped while still waiting for the router; the open goes on on its thread
        where = ", ".join(settings.zenoh_connect)
        if stop.is_set():
            err_console.print(f"stopped before a Zenoh router answered at {where}: nothing recorded, {out} not written",
                              highlight=False, markup=False, soft_wrap=True)
            exit_now_if_opening(0)
            raise typer.Exit(0)
        try:
            fail(f"no Zenoh router answered at {where} within {duration:g} s: nothing recorded, {out} not written")
        finally:
            exit_now_if_opening(1)
    out_console.print("recorded " + ", ".join(f"{v} {k}" for k, v in counts.items()) + f" to {out}")


def replay(
    recording: Annotated[Path, typer.Argument(help="MCAP file from `agentvln record`")],
    mode: Annotated[str, typer.Option(help="step: advance on each motion command; realtime: on the clock")] = "step",
    rate: Annotated[float, typer.Option(help="realtime playback speed")] = 1.0,
    info: Annotated[bool, typer.Option("--info", help="print what the file holds and exit")] = False,
    log_level: Annotated[str | None, typer.Option(help="DEBUG, INFO, WARNING")] = None,
) -> None:
    """Serve a recording as the `replay` body (point the other services at it with AGENTVLN_<SERVICE>_BODY=replay)."""
    from agentvln.services.robot.mcap_log import McapFileError, mcap_summary
    from agentvln.services.robot.replay import SERVICE, ReplaySettings
    from agentvln.shared.service import run_service

    setup_logging(log_level)
    if not recording.is_file():
        fail(f"no such recording: {recording}", code=2)
    try:
        summary = mcap_summary(recording)  # before waiting for a router: a bad file fails at once
    except McapFileError as exc:
        fail(f"cannot replay {recording}: {exc}", code=2 if info else 1)
    if info:
        typer.echo(f"{recording}: {summary.message_count} messages over {summary.duration_s:.1f} s")
        for topic in sorted(summary.topics.values(), key=lambda t: t.topic):
            typer.echo(f"  {topic.topic:42s} {topic.msgtype:36s} {topic.count:>7d}")
        return
    if mode not in ("step", "realtime"):
        fail("--mode is step or realtime", code=2)
    try:
        settings = ReplaySettings(file=recording, mode=mode, rate=rate)  # type: ignore[arg-type]
    except ValueError as exc:
        fail(f"bad settings: {exc}", code=2)
    try:
        run_service(SERVICE, settings)
    except StartupError as exc:
        fail(str(exc))

"""The ``agentvln`` command."""

from __future__ import annotations

from typing import Annotated

import typer

from agentvln.cli import (  # noqa: A004
    dataset,
    episodes,
    eval,
    navigate,
    perception,
    record,
    router,
    secure,
    serve,
    skills,
    train,
    up,
)
from agentvln.shared import __version__

app = typer.Typer(
    name="agentvln", help="AgentVLN: vision-and-language navigation as Zenoh skill services.",
    no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
)
app.command("router")(router.router)
app.command("serve")(serve.serve)
app.command("up")(up.up)
app.command("navigate")(navigate.navigate)
app.command("train")(train.train)
app.command("record")(record.record)
app.command("replay")(record.replay)
app.add_typer(skills.app, name="skills")
app.add_typer(episodes.app, name="episodes")
app.add_typer(eval.app, name="eval")
app.add_typer(dataset.app, name="dataset")
app.add_typer(secure.app, name="secure")
app.add_typer(perception.app, name="perception")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"agentvln {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
) -> None:
    """AgentVLN command line."""

"""``agentvln episodes generate``: R2R-CE-style episode files from procedural apartments."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from agentvln.cli.common import err_console, fail

app = typer.Typer(help="Generate and inspect navigation episodes.", no_args_is_help=True)


@app.command()
def generate(
    split: Annotated[str, typer.Option(help="train | val_seen | val_unseen")] = "val_unseen",
    scenes: Annotated[int, typer.Option(min=1, max=100_000, help="scenes of the split to use")] = 10,
    per_scene: Annotated[int, typer.Option(min=1, max=1000, help="episodes per scene")] = 10,
    out: Annotated[Path, typer.Option(help="output file (.json.gz or .json)")] = Path("episodes.json.gz"),
    radius: Annotated[float, typer.Option(min=0.05, max=0.5, help="agent radius, metres")] = 0.18,
) -> None:
    """Generate episodes: scenes are regenerated from their ids, so the file is all that is needed."""
    from agentvln.services.sim.episodes import generate_split, save_episodes

    if split not in ("train", "val_seen", "val_unseen"):
        fail(f"unknown split {split!r}: use train, val_seen or val_unseen", code=2)
    if out.is_dir():
        fail(f"--out {out} is a directory: give a file name (.json.gz or .json)", code=2)
    try:  # before generating, which can take minutes: the place to write to must exist
        out.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        fail(f"cannot write --out {out}: {out.parent} is not a folder", code=2)
    except OSError as exc:
        fail(f"cannot create the folder {out.parent} for --out: {exc.strerror or exc}", code=2)
    episodes = []
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=err_console) as progress:
        task = progress.add_task(f"{split} scenes", total=scenes)
        for scene, found in generate_split(split, scenes, per_scene, radius=radius):  # type: ignore[arg-type]
            episodes += found
            progress.update(task, advance=1, description=f"{split} {scene.scene_id}: {len(episodes)} episodes")
    try:
        save_episodes(out, episodes)
    except OSError as exc:
        fail(f"cannot write {out}: {exc.strerror or exc}")
    err_console.print(f"wrote {len(episodes)} episodes from {scenes} scenes to {out}")


@app.command()
def show(
    file: Annotated[Path, typer.Argument(help="an R2R-CE episode file")],
    limit: Annotated[int, typer.Option(min=1, help="episodes to print")] = 5,
) -> None:
    """Print the first episodes of a file (a check that it reads)."""
    from agentvln.services.sim.episodes import load_episodes

    try:
        episodes = load_episodes(file)
    except ValueError as exc:
        fail(str(exc), code=2)
    for e in episodes[:limit]:
        typer.echo(json.dumps({"episode_id": e.episode_id, "scene_id": e.scene_id,
                               "geodesic_distance": e.info.get("geodesic_distance"),
                               "instruction": e.instruction.instruction_text}))
    err_console.print(f"{len(episodes)} episodes in {file}")

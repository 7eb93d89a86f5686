"""``agentvln perception train``: the learned detector, trained here on the simulator's train scenes."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from agentvln.cli.common import err_console, fail, out_console

app = typer.Typer(help="The perception service's tools: train the learned detector.", no_args_is_help=True)


def _default(name: str) -> Any:
    from agentvln.training.detector import TrainConfig

    return TrainConfig.model_fields[name].default


@app.command("train")
def train(
    out: Annotated[Path, typer.Option(help="checkpoint folder (perception detector_model_path)")],
    train_scenes: Annotated[int, typer.Option(min=1, help="train-split scenes rendered")] = _default("train_scenes"),
    frames_per_scene: Annotated[int, typer.Option(min=1, help="training frames per scene")] = _default("frames_per_scene"),
    val_scenes: Annotated[int, typer.Option(min=1, help="val_unseen scenes for the IoU table")] = _default("val_scenes"),
    val_frames_per_scene: Annotated[int, typer.Option(min=1)] = _default("val_frames_per_scene"),
    epochs: Annotated[int, typer.Option(min=1)] = _default("epochs"),
    batch: Annotated[int, typer.Option(min=1)] = _default("batch"),
    lr: Annotated[float, typer.Option(help="peak learning rate (one-cycle)")] = _default("lr"),
    width: Annotated[int, typer.Option(min=4, help="channels of the first block")] = _default("width"),
    input_width: Annotated[int, typer.Option(help="network input width (multiple of 8)")] = _default("input_width"),
    input_height: Annotated[int, typer.Option(help="network input height (multiple of 8)")] = _default("input_height"),
    seed: Annotated[int, typer.Option(help="poses, initial weights, batch order")] = _default("seed"),
    threads: Annotated[int, typer.Option(min=1, help="torch threads (1 on a shared machine)")] = _default("threads"),
    render_backend: Annotated[str, typer.Option(help="auto | egl | osmesa")] = _default("render_backend"),
) -> None:
    """Render labelled frames of train scenes, train a small U-Net on the CPU, report val_unseen IoU."""
    try:
        import torch  # noqa: F401
    except ImportError:
        fail("training needs torch: pip install -e '.[vlm]'", code=2)
    from pydantic import ValidationError

    from agentvln.training.detector import TrainConfig, train_detector

    try:
        config = TrainConfig(out=out, train_scenes=train_scenes, frames_per_scene=frames_per_scene, val_scenes=val_scenes,
                             val_frames_per_scene=val_frames_per_scene, epochs=epochs, batch=batch, lr=lr, width=width,
                             input_width=input_width, input_height=input_height, seed=seed, threads=threads,
                             render_backend=render_backend)
    except ValidationError as exc:
        fail(f"invalid options: {exc}", code=2)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=err_console) as bar:
        tasks = {"rendering train": bar.add_task("rendering train", total=config.train_scenes),
                 "rendering val_unseen": bar.add_task("rendering val_unseen", total=config.val_scenes),
                 "training": bar.add_task("training", total=config.epochs * config.train_scenes * config.frames_per_scene)}
        table = train_detector(config, lambda what, n: bar.advance(tasks[what], n))
    _print(table)
    out_console.print(f"checkpoint: {out} (AGENTVLN_PERCEPTION_DETECTOR=learned "
                      f"AGENTVLN_PERCEPTION_DETECTOR_MODEL_PATH={out}); table: {out / 'iou.json'}")


def _print(table: dict[str, Any]) -> None:
    rows = Table(title=f"IoU on {table['frames']} {table['split']} frames (scenes never trained on)")
    rows.add_column("category")
    rows.add_column("IoU", justify="right")
    rows.add_column("pixels", justify="right")
    for name, row in table["per_category"].items():
        rows.add_row(name, "-" if row["iou"] is None else f"{row['iou']:.3f}", str(row["pixels"]))
    out_console.print(rows)
    out_console.print(f"mean IoU over object categories present: {table['mean_iou_objects']}; "
                      f"pixel accuracy {table['pixel_accuracy']}; losses per epoch {table['losses']}")

"""``agentvln train``: fine-tune Qwen2.5-VL on an AgentVLN-Instruct chat export (vision frozen)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from agentvln.cli.common import err_console, fail, out_console


def _default(name: str) -> Any:
    """The CLI's defaults are the config's (paper, then official code: training/README.md)."""
    from agentvln.training.train import TrainConfig

    return TrainConfig.model_fields[name].default


def train(
    model: Annotated[Path, typer.Option(help="local Qwen2.5-VL / Qwen3-VL folder")],
    data: Annotated[Path, typer.Option(help="`agentvln dataset export` folder (train.jsonl + images/)")],
    out: Annotated[Path, typer.Option(help="checkpoint folder (the brain's AGENTVLN_BRAIN_MODEL_PATH)")],
    lr: Annotated[float, typer.Option(help="peak learning rate (paper)")] = _default("lr"),
    batch_size: Annotated[int, typer.Option(min=1, help="global batch over all processes (paper); "
                                                        "gradient accumulation makes it up")] = _default("batch_size"),
    epochs: Annotated[float, typer.Option(min=0.001, help="official code")] = _default("epochs"),
    max_steps: Annotated[int | None, typer.Option(min=1, help="optimizer steps (overrides epochs)")] = None,
    warmup_ratio: Annotated[float, typer.Option(min=0, max=0.99, help="paper")] = _default("warmup_ratio"),
    lr_schedule: Annotated[str, typer.Option(help="cosine (paper) or constant after the warmup")] = _default(
        "lr_schedule"),
    vision: Annotated[str, typer.Option(help="frozen (encoder and merger: paper), merger (official code) or all "
                                             "(a model trained from scratch)")] = _default("vision"),
    cache_encoded: Annotated[bool, typer.Option(help="keep encoded samples in memory across epochs (small data "
                                                     "sets)")] = _default("cache_encoded"),
    weight_decay: Annotated[float, typer.Option(min=0, help="on every parameter (official code)")] = _default(
        "weight_decay"),
    lora_rank: Annotated[int | None, typer.Option(min=1, help="LoRA on the language model (needs peft)")] = None,
    save_every: Annotated[int, typer.Option(min=1, help="steps between resumable states")] = _default("save_every"),
    seed: Annotated[int, typer.Option(help="sample order (official code's seed)")] = _default("seed"),
    cotrain_data: Annotated[Path | None, typer.Option(help="LLaVA-format JSON/JSONL of image or video QA to mix "
                                                           "in (the paper mixes LLaVA-Video-178K)")] = None,
    cotrain_media: Annotated[Path | None, typer.Option(help="root of its image/video paths (default: its folder)")] \
        = None,
    cotrain_ratio: Annotated[float | None, typer.Option(min=0, max=0.99, help="fraction of each epoch from it "
                                                                             "(default: all of it once per epoch)")] \
        = None,
    history_max_pixels: Annotated[int | None, typer.Option(min=784, help="pixels per history frame (default: full "
                                                                         "size, the official); saved for the brain")] = None,
    current_max_pixels: Annotated[int | None, typer.Option(min=784, help="pixels of the current frame (default: "
                                                                         "full size)")] = None,
    max_length: Annotated[int, typer.Option(min=64, help="tokens per sample, truncated beyond (the official)")] = 4096,
) -> None:
    """Vision encoder and merger frozen (by default), AdamW + cosine, loss on the answer; resumable; `accelerate
    launch` for GPUs."""
    try:
        import torch  # noqa: F401
    except ImportError:
        fail("training needs the [vlm] extra: pip install -e '.[vlm]'", code=2)
    from agentvln.training.train import Data, TrainConfig
    from agentvln.training.train import train as run

    try:
        config = TrainConfig(model=model, data=data, out=out, lr=lr, batch_size=batch_size, epochs=epochs,
                             max_steps=max_steps, warmup_ratio=warmup_ratio, lr_schedule=lr_schedule,
                             vision=vision, cache_encoded=cache_encoded, weight_decay=weight_decay,
                             lora_rank=lora_rank, save_every=save_every, seed=seed, cotrain_data=cotrain_data,
                             cotrain_media=cotrain_media, cotrain_ratio=cotrain_ratio,
                             history_max_pixels=history_max_pixels, current_max_pixels=current_max_pixels,
                             max_length=max_length)
        Data(config).plan()
        if not (model / "config.json").is_file():
            raise ValueError(f"{model} is not a model folder (no config.json)")
    except ValueError as exc:
        fail(str(exc), code=2)
    out.mkdir(parents=True, exist_ok=True)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=err_console) as progress:
        bar = progress.add_task("training", total=None)

        def on_step(step: int, total: int, loss: float) -> None:
            progress.update(bar, completed=step, total=total, description=f"training: loss {loss:.3f}")

        try:
            result = run(config, on_step)
        except ValueError as exc:
            fail(str(exc), code=1)
    losses = result["losses"]
    if not result["main"]:  # one summary per run, not one per process
        return
    out_console.print(f"{result['steps']} steps, loss {losses[0]:.3f} -> {losses[-1]:.3f}; checkpoint {out}")

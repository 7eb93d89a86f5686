"""``agentvln train``: fine-tune Qwen2.5-VL on an AgentVLN-Instruct chat export (vision frozen)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from agentvln.cli.common import err_console, fail, out_console


def train(
    model: Annotated[Path, typer.Option(help="local Qwen2.5-VL / Qwen3-VL folder")],
    data: Annotated[Path, typer.Option(help="`agentvln dataset export` folder (train.jsonl + images/)")],
    out: Annotated[Path, typer.Option(help="checkpoint folder (the brain's AGENTVLN_BRAIN_MODEL_PATH)")],
    lr: Annotated[float, typer.Option(help="peak learning rate (paper: 2e-5)")] = 2e-5,
    batch_size: Annotated[int, typer.Option(min=1, help="effective batch, by gradient accumulation")] = 128,
    epochs: Annotated[float, typer.Option(min=0.001)] = 1.0,
    max_steps: Annotated[int | None, typer.Option(min=1, help="optimizer steps (overrides epochs)")] = None,
    warmup_ratio: Annotated[float, typer.Option(min=0, max=0.99)] = 0.03,
    weight_decay: Annotated[float, typer.Option(min=0)] = 0.0,
    lora_rank: Annotated[int | None, typer.Option(min=1, help="LoRA on the language model (needs peft)")] = None,
    save_every: Annotated[int, typer.Option(min=1, help="steps between resumable states")] = 50,
    seed: Annotated[int, typer.Option()] = 0,
    history_max_pixels: Annotated[int | None, typer.Option(min=784, help="pixels per history frame (default: full "
                                                                         "size, the official); saved for the brain")] = None,
    current_max_pixels: Annotated[int | None, typer.Option(min=784, help="pixels of the current frame (default: "
                                                                         "full size)")] = None,
    max_length: Annotated[int, typer.Option(min=64, help="tokens per sample, truncated beyond (the official)")] = 4096,
) -> None:
    """Vision encoder and merger frozen, AdamW + cosine, loss on the answer; resumable; `accelerate launch` for GPUs."""
    try:
        import torch  # noqa: F401
    except ImportError:
        fail("training needs the [vlm] extra: pip install -e '.[vlm]'", code=2)
    from agentvln.training.train import TrainConfig, read_samples
    from agentvln.training.train import train as run

    try:
        config = TrainConfig(model=model, data=data, out=out, lr=lr, batch_size=batch_size, epochs=epochs,
                             max_steps=max_steps, warmup_ratio=warmup_ratio, weight_decay=weight_decay,
                             lora_rank=lora_rank, save_every=save_every, seed=seed,
                             history_max_pixels=history_max_pixels, current_max_pixels=current_max_pixels,
                             max_length=max_length)
        read_samples(data)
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
    out_console.print(f"{result['steps']} steps, loss {losses[0]:.3f} -> {losses[-1]:.3f}; checkpoint {out}")

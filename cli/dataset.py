"""``agentvln dataset``: build AgentVLN-Instruct from expert rollouts; validate, audit, export it; or record the
oracle expert through the services (samples whose states are the deployed ones)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from agentvln.cli.common import err_console, fail, out_console

app = typer.Typer(help="AgentVLN-Instruct: build (expert rollouts), validate, audit, export; record (the oracle "
                  "through the services).", no_args_is_help=True)


@app.command()
def build(
    out: Annotated[Path, typer.Option(help="dataset folder (a rerun resumes it)")] = Path("data/agentvln-instruct"),
    episodes: Annotated[Path | None, typer.Option(help="R2R-CE episode file (default: generate --split)")] = None,
    split: Annotated[str, typer.Option(help="train | val_seen | val_unseen")] = "train",
    scenes: Annotated[int, typer.Option(min=1, max=100_000)] = 10,
    per_scene: Annotated[int, typer.Option(min=1, max=1000)] = 10,
    workers: Annotated[int, typer.Option(min=1, max=64, help="processes, each owning whole scenes")] = 1,
    noise: Annotated[float, typer.Option(min=0, max=1, help="actuation noise factor (sim)")] = 0.0,
    perturb: Annotated[float, typer.Option(min=0, max=0.5, help="share of steps executed off the expert's action")] = 0.05,
    max_steps: Annotated[int, typer.Option(min=1, max=5000)] = 500,
    quality: Annotated[int, typer.Option(min=10, max=100, help="JPEG quality (with --image-format jpeg)")] = 85,
    image_format: Annotated[str, typer.Option(help="png (lossless: what the brain sees) | jpeg (the official)")] = "png",
) -> None:
    """Expert rollouts over the episodes, written as schema v3 (columnar JSON + one LMDB per scene)."""
    from agentvln.dataset.build import build as run_build
    from agentvln.dataset.build import done_tasks
    from agentvln.dataset.schema import GenerationConfig, audit
    from agentvln.services.sim.episodes import generate_split, load_episodes

    if episodes is not None:
        try:
            eps = load_episodes(episodes)
        except ValueError as exc:
            fail(str(exc), code=2)
    else:
        if split not in ("train", "val_seen", "val_unseen"):
            fail(f"unknown split {split!r}: use train, val_seen or val_unseen", code=2)
        eps = [e for _, es in generate_split(split, scenes, per_scene) for e in es]  # type: ignore[arg-type]
    if image_format not in ("png", "jpeg"):
        fail(f"unknown image format {image_format!r}: png or jpeg", code=2)
    config = GenerationConfig(actuation_noise_factor=noise, perturbation_rate=perturb, max_steps=max_steps,
                              image_format=image_format)  # type: ignore[arg-type]
    already = len([e for e in eps if str(e.episode_id) in done_tasks(out)])
    if already:
        err_console.print(f"resuming: {already} of {len(eps)} tasks already built")
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=err_console) as progress:
        bar = progress.add_task("rollouts", total=len(eps), completed=already)
        data = run_build(out, eps, config, workers=workers, quality=quality,
                         on_task=lambda t: progress.update(bar, advance=1, description=f"rollouts ({t['scene_id']})"))
    report = audit(data)
    out_console.print_json(json.dumps(report))
    err_console.print(f"wrote {out}/exploration_data.json(.gz) and {len({t['scene_id'] for t in data['tasks']})} LMDBs")


@app.command()
def record(
    episodes: Annotated[Path, typer.Option(help="R2R-CE episode file (.json or .json.gz)")],
    out: Annotated[Path, typer.Option(help="output folder: train.jsonl + images/, the expert run and its recordings")
                   ] = Path("data/agentvln-recorded"),
    history: Annotated[int, typer.Option(min=0, max=32, help="history frames (the brain's history_frames)")] = 8,
    map_source: Annotated[str, typer.Option(help="truth (the labeller's map: deterministic) | depth")] = "truth",
    execution: Annotated[str, typer.Option(help="paper | official (the brain's execution mode)")] = "paper",
    plan_interval: Annotated[int, typer.Option(min=1, max=100, help="official execution: primitives per decision")
                             ] = 4,
    conjunctions: Annotated[str, typer.Option(help="task (each episode's prompts its own: reproducible) | run")
                            ] = "task",
    keep_failed: Annotated[bool, typer.Option("--keep-failed", help="also the episodes the expert failed")] = False,
    workers: Annotated[int, typer.Option(min=1, max=16, help="robots (one full stack each) recording in parallel")
                       ] = 1,
) -> None:
    """The oracle expert run through the real services, each decision recorded by the brain: samples whose
    states are the ones their labels lead to when deployed (dataset/README.md, "Recorded expert decisions").

    Deploy what is trained on this data with the same --history, --map-source, --execution,
    --plan-interval and --conjunctions (the brain settings it records under: out/recording.json).
    """
    import os
    import subprocess
    import sys

    from agentvln.dataset.recorded import recorded_tasks, samples_of, successful_episodes

    if map_source not in ("truth", "depth"):
        fail(f"unknown map source {map_source!r}: truth or depth", code=2)
    if execution not in ("paper", "official"):
        fail(f"unknown execution {execution!r}: paper or official", code=2)
    if conjunctions not in ("task", "run"):
        fail(f"unknown conjunctions {conjunctions!r}: task or run", code=2)
    if (out / "train.jsonl").exists():
        fail(f"{out} holds a recorded dataset already; use another --out", code=2)
    settings = {"AGENTVLN_BRAIN_HISTORY_FRAMES": str(history), "AGENTVLN_BRAIN_EXECUTION": execution,
                "AGENTVLN_BRAIN_PLAN_INTERVAL": str(plan_interval), "AGENTVLN_BRAIN_CONJUNCTIONS": conjunctions,
                "AGENTVLN_PLANNER_RECOVERY_ENABLED": "false",
                "AGENTVLN_BRAIN_RECORD_INPUTS": str((out / "recordings").resolve())}
    done = subprocess.run([sys.executable, "-m", "agentvln.cli", "eval", "--brain", "oracle", "--episodes",
                           str(episodes), "--out", str(out / "expert"), "--map-source", map_source, "--plots", "0",
                           "--workers", str(workers)],
                          env={**os.environ, **settings}, check=False)
    if done.returncode != 0:
        fail(f"the expert run failed (exit {done.returncode}); its logs are under {out / 'expert'}", code=1)
    succeeded = successful_episodes(out / "expert" / "results.json")
    successes = sum(succeeded.values())
    n = kept = 0
    try:
        with (out / "train.jsonl").open("w") as fh:
            for folder, task in recorded_tasks(out / "recordings"):
                if not keep_failed and not succeeded.get(str(task.episode_id), False):
                    continue
                kept += 1
                for sample in samples_of(folder, task, out):
                    fh.write(json.dumps(sample) + "\n")
                    n += 1
    except ValueError as exc:
        fail(str(exc), code=1)
    (out / "recording.json").write_text(json.dumps({"episodes": str(episodes), "map_source": map_source,
                                                    "environment": settings, "episodes_kept": kept,
                                                    "expert_sr": successes / max(1, len(succeeded))},
                                                   indent=1))
    err_console.print(f"wrote {n} samples of {kept} episodes to {out}/train.jsonl (expert SR "
                      f"{successes}/{len(succeeded)})")


@app.command()
def validate(dataset: Annotated[Path, typer.Argument(help="dataset folder or exploration_data.json(.gz)")]) -> None:
    """Check the official contract (column lengths, action codes, one STOP ending each success, ...)."""
    from agentvln.dataset.schema import validate as check

    data = _load(dataset)
    errors = check(data)
    for line in errors[:50]:
        err_console.print(line, highlight=False, markup=False)
    if errors:
        fail(f"{len(errors)} contract violation(s) in {len(data['tasks'])} tasks", code=1)
    out_console.print(f"valid: {len(data['tasks'])} tasks, schema v{data.get('schema_version')}")


@app.command("audit")
def audit_cmd(dataset: Annotated[Path, typer.Argument(help="dataset folder or exploration_data.json(.gz)")]) -> None:
    """Label counts per mode, candidate recall@5, and label conflicts (identical frames, different labels)."""
    from agentvln.dataset.build import FrameReader
    from agentvln.dataset.schema import audit, samples

    data = _load(dataset)
    report = audit(data)
    root = dataset if dataset.is_dir() else dataset.parent
    seen: dict[bytes, str] = {}  # frame digest -> label (digests: the frames themselves would fill memory)
    conflicts = 0
    with FrameReader(root) as frames:
        for task in data["tasks"]:
            for s in samples(task):
                jpeg = frames.get(task["scene_id"], task["task_id"], s["step"])
                if jpeg is None:
                    continue
                key = hashlib.blake2b(jpeg, digest_size=16).digest()
                text = json.dumps({k: v for k, v in s.items() if k != "step"})
                conflicts += key in seen and seen[key] != text
                seen.setdefault(key, text)
    report["label_conflicts"] = conflicts
    out_console.print_json(json.dumps(report))


@app.command()
def export(
    dataset: Annotated[Path, typer.Argument(help="dataset folder")],
    out: Annotated[Path, typer.Option(help="output folder: train.jsonl + images/")] = Path("data/agentvln-chat"),
    dialect: Annotated[str, typer.Option(help="agentvln | tools")] = "agentvln",
    export_format: Annotated[str, typer.Option("--format", help="qwen (chat messages with image files)")] = "qwen",
    history: Annotated[int, typer.Option(min=0, max=32)] = 8,
) -> None:
    """Chat-format JSONL for generic trainers, prompts from the brain's own builders."""
    from agentvln.dataset.export import export as run_export

    if export_format != "qwen":
        fail(f"unknown format {export_format!r}: qwen is the one there is", code=2)
    if dialect not in ("agentvln", "tools"):
        fail(f"unknown dialect {dialect!r}: agentvln or tools", code=2)
    data = _load(dataset)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    with (out / "train.jsonl").open("w") as fh:
        try:
            for record in run_export(dataset, data, out, dialect=dialect, history=history):  # type: ignore[arg-type]
                fh.write(json.dumps(record) + "\n")
                n += 1
        except ValueError as exc:
            fail(str(exc), code=1)
    err_console.print(f"wrote {n} samples to {out}/train.jsonl")


def _load(dataset: Path) -> dict:
    """The dataset's JSON, or exit 2 with why it cannot be read."""
    from agentvln.dataset.build import load

    try:
        return load(dataset)
    except ValueError as exc:
        fail(str(exc), code=2)
    raise AssertionError  # unreachable: fail raised

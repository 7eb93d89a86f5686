"""``agentvln eval``: VLN metrics from real runs of the services; ``agentvln eval compare`` for tables.

    agentvln eval --split val_unseen --scenes 20 --per-scene 5 --brain oracle --out runs/oracle
    agentvln eval --episodes my_r2r.json.gz --brain rules --workers 2 --out runs/rules
    agentvln eval compare runs/oracle runs/rules runs/random
"""

from __future__ import annotations

import asyncio
import os
import signal
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from agentvln.cli.common import NamespaceOpt, err_console, fail, out_console
from agentvln.shared.service import exit_now_if_opening

app = typer.Typer(help="Evaluate a brain on episodes (VLN-CE metrics); compare runs. Ctrl-C or SIGTERM stop a run "
                       "at any point, also while it waits for its router (exit 130); the same command resumes.")

ROUTER_WAIT_S = 120.0  # with --connect: how long to wait for the router (and then for the services)
Ablation = Annotated[list[str] | None, typer.Option("--ablate", help="rules brain: self_correction and/or queries")]


@app.callback(invoke_without_command=True)
def evaluate(
    ctx: typer.Context,
    brain: Annotated[str, typer.Option(help="rules | oracle | random | openai | transformers")] = "oracle",
    model: Annotated[Path | None, typer.Option(
        help="--brain transformers: the checkpoint folder (e.g. `agentvln train --out`); sets the brain's "
             "AGENTVLN_BRAIN_MODEL_PATH")] = None,
    episodes: Annotated[Path | None, typer.Option(help="R2R-CE / RxR-CE episode file (.json or .json.gz)")] = None,
    split: Annotated[str, typer.Option(help="without --episodes: generate this split of the simulator")] = "val_unseen",
    scenes: Annotated[int, typer.Option(min=1, max=10_000, help="with --split: scenes")] = 20,
    per_scene: Annotated[int, typer.Option(min=1, max=100, help="with --split: episodes per scene")] = 5,
    limit: Annotated[int | None, typer.Option(min=1, help="the first N episodes only")] = None,
    workers: Annotated[int, typer.Option(min=1, max=16, help="robots (one full stack each) run in parallel")] = 1,
    out: Annotated[Path, typer.Option(help="output folder; a rerun resumes what it holds")] = Path("runs/eval"),
    map_source: Annotated[str, typer.Option(help="depth (built from depth) | truth (privileged, sim)")] = "depth",
    ablate: Ablation = None,
    max_steps: Annotated[int, typer.Option(min=1, max=100_000)] = 500,
    seed: Annotated[int, typer.Option(min=0, help="the random brain's seed")] = 0,
    episode_timeout: Annotated[float, typer.Option(min=1, help="seconds per episode")] = 900.0,
    plots: Annotated[int, typer.Option(min=0, help="top-down trajectory pictures to keep")] = 12,
    label: Annotated[str, typer.Option(help="the run's name in tables")] = "",
    connect: Annotated[str | None, typer.Option(
        "--connect", "-c", show_default=False,
        help="router endpoint(s) of a running stack, comma separated: nothing is started here; eval waits "
             f"up to {ROUTER_WAIT_S:.0f} s for the router (then exits 1), and as long again for the services")] = None,
    robots: Annotated[str | None, typer.Option(
        help="with --connect: robots to use, comma separated (on one host or many: each takes the next episode; "
             "one whose services vanish mid-episode is dropped and its episode run again on another)")] = None,
    namespace: NamespaceOpt = None,
) -> None:
    """Run every episode through the services (started here unless --connect) and write the results.

    Ctrl-C or SIGTERM stop it at any point, also while it waits for the router (exit 130); the same command resumes.
    """
    if ctx.invoked_subcommand is not None:
        return
    from agentvln.evaluation.runner import RunConfig

    if map_source not in ("depth", "truth"):
        fail(f"--map-source must be depth or truth, not {map_source!r}", code=2)
    bad = [a for a in ablate or [] if a not in ("self_correction", "queries")]
    if bad:
        fail(f"unknown ablation {bad[0]!r}: use self_correction or queries", code=2)
    environment = _service_environment()
    if model is not None:
        environment["AGENTVLN_BRAIN_MODEL_PATH"] = str(_model_folder(model, brain, connect))
    out.mkdir(parents=True, exist_ok=True)
    episode_file, loaded = _episodes(episodes, split, scenes, per_scene, out)
    loaded = loaded[:limit] if limit else loaded
    try:
        config = RunConfig(brain=brain, episodes_file=str(episode_file), map_source=map_source,  # type: ignore[arg-type]
                           ablations=sorted(set(ablate or [])), max_steps=max_steps, seed=seed,  # type: ignore[arg-type]
                           episode_timeout_s=episode_timeout, label=label, environment=environment)
    except ValueError as exc:
        fail(f"bad options: {exc}", code=2)
    signal.signal(signal.SIGTERM, _interrupt)  # stop like Ctrl-C: the launched services are shut down too
    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C, also when started in the background
    try:
        summary = asyncio.run(_run(config, loaded, episode_file, out, workers, plots, connect, robots, namespace))
    except KeyboardInterrupt:
        _leave(f"interrupted; the finished episodes are in {out}/episodes.jsonl - rerun the same command to resume",
               130)
    except OSError as exc:  # the output folder went away or filled up
        _leave(f"cannot write the results in {out}: {exc}", 1)
    except typer.Exit as exc:
        exit_now_if_opening(exc.exit_code)
        raise
    from agentvln.evaluation.report import markdown

    out_console.print(markdown([summary]), highlight=False, markup=False, soft_wrap=True)
    err_console.print(f"wrote {out}/results.json, episodes.csv, summary.md, plots/", highlight=False)


def _service_environment() -> dict[str, str]:
    """The services' settings from the environment (part of the run's identity), secrets left out."""
    prefixes = tuple(f"AGENTVLN_{s}_" for s in ("SIM", "PERCEPTION", "PLANNER", "BRAIN"))
    return {k: v for k, v in sorted(os.environ.items())
            if k.startswith(prefixes) and not any(w in k for w in ("KEY", "TOKEN", "SECRET", "PASSWORD"))}


def _model_folder(model: Path, brain: str, connect: str | None) -> Path:
    """The checkpoint folder, absolute (the services run elsewhere), or exit 2 with why it cannot be used."""
    if brain != "transformers":
        fail(f"--model is for --brain transformers, not {brain!r}", code=2)
    if connect:
        fail("--model starts the brain with that checkpoint; with --connect the running brain's model is used "
             "(its AGENTVLN_BRAIN_MODEL_PATH)", code=2)
    if not (model / "config.json").is_file():
        fail(f"{model} is not a model folder (no config.json)", code=2)
    return model.resolve()


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _leave(message: str, code: int) -> None:
    """``fail``, also while a session is still being opened on its thread (see exit_now_if_opening)."""
    try:
        fail(message, code=code)
    finally:
        exit_now_if_opening(code)


def _episodes(episodes: Path | None, split: str, scenes: int, per_scene: int, out: Path) -> tuple[Path, list]:
    from agentvln.services.sim.episodes import generate_split, load_episodes, save_episodes

    if episodes is not None:
        try:
            return episodes.resolve(), load_episodes(episodes)
        except (OSError, ValueError) as exc:
            fail(f"cannot use {episodes}: {exc}", code=2)
    if split not in ("train", "val_seen", "val_unseen"):
        fail(f"unknown split {split!r}: use train, val_seen or val_unseen", code=2)
    path = (out / f"{split}-{scenes}x{per_scene}.json.gz").resolve()
    if not path.exists():
        with Progress(TextColumn("generating {task.description}"), BarColumn(), MofNCompleteColumn(),
                      console=err_console, transient=True) as progress:
            bar = progress.add_task(split, total=scenes)
            found = []
            for _, eps in generate_split(split, scenes, per_scene):  # type: ignore[arg-type]
                found += eps
                progress.advance(bar)
        save_episodes(path, found)
    return path, load_episodes(path)


async def _run(config, episodes: list, episode_file: Path, out: Path, workers: int, plots: int,  # noqa: ANN001
               connect: str | None, robots: str | None, namespace: str | None) -> dict:
    from agentvln.evaluation.launch import LocalStack
    from agentvln.evaluation.report import write_outputs
    from agentvln.evaluation.runner import ResultLog, run_all
    from agentvln.shared.config import ZenohSettings
    from agentvln.shared.keys import Keys
    from agentvln.shared.skills import SkillClient

    try:
        results = ResultLog(out, config)
    except ValueError as exc:
        fail(str(exc), code=2)
    todo = [e for e in episodes if str(e.episode_id) not in results.records]
    if len(todo) < len(episodes):
        err_console.print(f"resuming: {len(episodes) - len(todo)} of {len(episodes)} episodes already done")
    stack = None
    if connect:
        endpoints, names = connect, (robots or "robot0").split(",")
    else:
        env = {**config.environment, "AGENTVLN_BRAIN_BACKEND": config.brain,
               "AGENTVLN_SIM_EPISODES_FILE": str(episode_file), "AGENTVLN_BRAIN_MAX_SECONDS": str(config.episode_timeout_s)}
        stack = LocalStack(workers, out / "logs", env).__enter__()
        endpoints, names = stack.endpoint, stack.robots
    settings = ZenohSettings(zenoh_connect=endpoints, **({"namespace": namespace} if namespace else {}))
    session = None
    started = time.monotonic()
    try:
        session = await _open_session(settings)
        clients = {r: SkillClient(session, Keys(settings.namespace, r)) for r in names}
        await _wait_live(clients, stack)
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TimeRemainingColumn())
        with Progress(*columns, console=err_console) as progress:
            bar = progress.add_task(config.name, total=len(episodes), completed=len(episodes) - len(todo))

            def done(record) -> None:  # noqa: ANN001
                scored = [r for r in results.records.values() if r.metrics]
                sr = sum(r.metrics.sr for r in scored) / max(1, len(scored))
                progress.update(bar, advance=1, description=f"{config.name}: SR {sr * 100:.0f} %")

            async def before(robot: str) -> None:
                if stack is not None and stack.revive(robot):
                    await _wait_live({robot: clients[robot]}, stack)

            lost = await run_all(clients, todo, config, results, plots, done, before,
                                 lost_window=settings.zenoh_lease_ms / 1000 + 1.0)  # tokens outlive a lease
    finally:
        if session is not None:
            session.close()
        if stack is not None:
            stack.__exit__(None, None, None)
    wanted = {str(e.episode_id) for e in episodes}
    records = [r for k, r in results.records.items() if k in wanted]
    summary = write_outputs(out, config, records, (len(todo), time.monotonic() - started))
    for robot in lost:
        err_console.print(f"robot {robot} was lost (its services left); its unfinished episode was queued again",
                          highlight=False)
    if unrun := len(wanted) - len(records):
        fail(f"{unrun} episodes not run: every robot was lost ({', '.join(lost)}); rerun the same command to "
             "resume", code=1)
    return summary


async def _open_session(settings, timeout: float = ROUTER_WAIT_S):  # noqa: ANN001, ANN202
    """A session to the router, waiting up to ``timeout`` s for it; interruptible (Ctrl-C, SIGTERM)."""
    import zenoh

    from agentvln.shared.service import open_session_or_stop

    given_up = asyncio.Event()
    timer = asyncio.get_running_loop().call_later(timeout, given_up.set)
    where = ", ".join(settings.zenoh_connect)
    try:
        session = await open_session_or_stop(settings, given_up)
    except zenoh.ZError as exc:  # connect retry turned off (AGENTVLN_ZENOH_CONNECT_RETRY=false)
        fail(f"cannot reach a Zenoh router at {where}: {exc}", code=1)
    finally:
        timer.cancel()
    if session is None:
        fail(f"no Zenoh router answered at {where} within {timeout:g} s; start the stack "
             "(`agentvln up`, docker compose) or check --connect", code=1)
    return session


async def _wait_live(clients: dict, stack, timeout: float = 120.0) -> None:  # noqa: ANN001
    """Until every robot's brain, sim, perception and planner answer (a fresh stack takes seconds)."""
    deadline = time.monotonic() + timeout
    need = {"sim", "perception", "planner", "brain"}
    for robot, client in clients.items():
        while True:
            live = {ref.service for ref in await client.list_skills(timeout=1.0)}
            if need <= live:
                break
            if time.monotonic() > deadline:
                fail(f"robot {robot}: {', '.join(sorted(need - live))} not live after {timeout:.0f} s"
                     + (f" (logs in {stack.logs})" if stack else ""), code=1)
            await asyncio.sleep(0.5)


@app.command()
def compare(
    runs: Annotated[list[Path], typer.Argument(help="output folders of agentvln eval")],
    plot: Annotated[Path | None, typer.Option(help="write metric bars of all runs to this PNG")] = None,
) -> None:
    """One table (Markdown) of several runs: brains side by side, ablations against their base."""
    from agentvln.evaluation.report import bars, load_summary, markdown

    try:
        summaries = [load_summary(folder) for folder in runs]
    except ValueError as exc:
        fail(str(exc), code=2)
    out_console.print(markdown(summaries), highlight=False, markup=False, soft_wrap=True)
    if plot is not None:
        bars(plot, summaries)
        err_console.print(f"wrote {plot}")

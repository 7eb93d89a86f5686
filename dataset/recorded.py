"""Training samples from the brain's own recordings of an expert run (``agentvln dataset record``).

``agentvln dataset build`` writes the official tool's format: each saved step is labelled (a
waypoint, a target pixel, actions) but the step *executed* is the privileged path follower's
primitive, so the states of a trajectory are not those its labels lead to when the brain executes
them: a policy that learns the labels exactly still meets other states at deployment within a few
decisions (docs/benchmarks.md, "Overfit and deploy"). Here the expert is the oracle brain run
through the real services with ``record_inputs``: every sample is a decision the deployed system
made, its input recorded by the brain (``shared/model_input.ModelInput`` and lossless frames) and its
label the oracle's answer to exactly that input, so a policy that gives the same answers drives the
same trajectory.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from typing import TypeVar

from pydantic import BaseModel, ValidationError

from agentvln.services.brain.dialects.agentvln import parse
from agentvln.shared.model_input import ModelInput, chat_messages

SAMPLE_KINDS = frozenset({"stop", "waypoint", "target", "actions"})
"""The parsed kinds a label may have (its sample's ``mode``): the official grammar's four forms."""
ModelT = TypeVar("ModelT", bound=BaseModel)


class RecordedTask(BaseModel):
    """``task.json`` of a recording folder (the brain writes it beside the first decision)."""

    task_id: str
    episode_id: str | None = None
    instruction: str

    @property
    def episode(self) -> str:
        """What the samples are named and kept by: the episode, or the task for a task that named none."""
        return self.episode_id or self.task_id


def _read(model: type[ModelT], path: Path, what: str) -> ModelT:
    """``path`` as ``model``, or a ValueError naming the file and the first problem."""
    try:
        return model.model_validate_json(path.read_text())
    except ValidationError as exc:
        raise ValueError(f"{path}: not a recorded {what}: {exc.errors()[0]['msg']}") from None


def recorded_tasks(recordings: Path) -> list[tuple[Path, RecordedTask]]:
    """The recording folders under ``recordings`` that hold a task file, one per episode, sorted by folder name.

    An episode recorded more than once (an interrupted expert run, resumed: the cut-off attempt left its
    folder) keeps its newest folder only, the attempt the run's results describe."""
    newest: dict[str, tuple[float, Path, RecordedTask]] = {}
    for folder in sorted(p for p in recordings.iterdir() if p.is_dir()):
        path = folder / "task.json"
        if not path.exists():
            continue
        task = _read(RecordedTask, path, "task")
        key, stamp = task.episode, path.stat().st_mtime
        if key not in newest or stamp >= newest[key][0]:
            newest[key] = (stamp, folder, task)
    return sorted(((folder, task) for _, folder, task in newest.values()), key=lambda t: t[0].name)


def samples_of(folder: Path, task: RecordedTask, out: Path) -> Iterator[dict[str, Any]]:
    """One chat record per recorded decision of the task (frames copied under ``out/images``), in order.

    A decision without its answer (the run was cut off) ends the task's samples; a tools-dialect
    recording is refused (its samples come from ``agentvln dataset export --dialect tools``)."""
    episode = task.episode
    for path in sorted(folder.glob("decision_[0-9][0-9][0-9][0-9].json")):
        answer_path = path.with_suffix(".output.txt")
        if not answer_path.exists():
            return
        inp = _read(ModelInput, path, "model input")
        if inp.dialect != "agentvln":
            raise ValueError(f"{path}: a {inp.dialect} recording; only the agentvln dialect's are samples here")
        answer = answer_path.read_text()
        parsed = parse(answer)
        if parsed.kind not in SAMPLE_KINDS:
            raise ValueError(f"{answer_path}: the expert's answer {answer[:80]!r} is not in the official grammar")
        moved = inp.model_copy(update={"history": [_copy(folder, ref, out, episode) for ref in inp.history],
                                       "current": _copy(folder, inp.current, out, episode)})
        decision = int(path.stem.split("_")[1])
        yield {"id": f"{episode}/{decision}", "mode": parsed.kind, "episode_id": episode,
               "messages": chat_messages(moved.prompt, moved.frames, moved.system, answer),
               "model_input": moved.model_dump(exclude_none=True)}


def _copy(folder: Path, ref: str, out: Path, episode: str) -> str:
    """The frame under ``out/images/<episode>/``, by the path a chat record names it with."""
    source = (folder / ref).resolve()
    if folder.resolve() not in source.parents:
        raise ValueError(f"{folder}: frame {ref!r} lies outside the recording")
    rel = Path("images") / _safe(episode) / Path(ref).name
    target = out / rel
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)
    return str(rel)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "_"


def successful_episodes(results: Path) -> dict[str, bool]:
    """Episode id -> whether the expert succeeded (SR), from an evaluation's ``results.json``."""
    data = json.loads(results.read_text())
    return {str(e["episode_id"]): bool(e.get("metrics") and e["metrics"]["sr"]) for e in data["episodes"]}

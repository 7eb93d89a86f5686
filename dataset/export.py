"""Chat-format export for generic trainers, built with the brain's own prompt code (no drift).

Each sample becomes one JSONL line: a user turn with the history frames and the current frame as
image files (in the prompt's ``<image>`` order) and the prompt text, and an assistant turn with the
label in the chosen dialect:

- ``agentvln``: the official templates (PromptBuilder) and outputs (STOP, ``<target> (u, v)``,
  ``<frontiers_coord> (u, v)``, ``<action> ...``);
- ``tools``: the tools dialect's user text with numbered candidates and a tool call
  (``planner__navigate`` with a candidate or a pixel, ``planner__move``, or ``done``).

History frames follow the inference rule (``sample_history``: up to 8, spread over the past saved
steps), so training sees what the brain will show.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from agentvln.dataset.build import frame
from agentvln.dataset.schema import ACTIONS, samples
from agentvln.services.brain.dialects import agentvln
from agentvln.services.brain.dialects import tools as tools_dialect

NAMES = {1: "forward", 2: "left", 3: "right"}


def label(sample: dict[str, Any], dialect: Literal["agentvln", "tools"]) -> str:
    mode = sample["mode"]
    if dialect == "agentvln":
        if mode == "stop":
            return "STOP"
        if mode == "target":
            return agentvln.target_text(tuple(sample["pixel"]))
        if mode == "waypoint":
            return agentvln.waypoint_text(tuple(sample["pixel"]))
        return agentvln.actions_text([NAMES[a] for a in sample["actions"]])
    if mode == "stop":
        call = {"name": "done", "arguments": {}}
    elif mode == "waypoint":
        call = {"name": "planner__navigate", "arguments": {"candidate": sample["candidate"]}}
    elif mode == "target":
        call = {"name": "planner__navigate", "arguments": {"pixel": list(sample["pixel"])}}
    else:
        call = {"name": "planner__move", "arguments": {"action": NAMES[sample["actions"][0]],
                                                       "count": len(sample["actions"])}}
    return f"<tool_call>\n{json.dumps(call)}\n</tool_call>"


def export(root: Path, data: dict[str, Any], out: Path, dialect: Literal["agentvln", "tools"] = "agentvln",
           history: int = 8) -> Iterator[dict[str, Any]]:
    """Write images under ``out/images`` and yield one chat record per sample (the caller writes JSONL)."""
    builder = agentvln.PromptBuilder()
    images = out / "images"
    for task in data["tasks"]:
        saved = [i for i, a in enumerate(task["actions"]) if a is not None]
        for sample in samples(task):
            step = sample["step"]
            past = [i for i in saved if i < step]
            shown = [past[k] for k in agentvln.sample_history(len(past), history)]
            paths = [_image(root, images, task, i) for i in [*shown, step]]
            pixels = [tuple(p) for p in task["pixel_coords"][step]]
            if dialect == "agentvln":
                prompt, system = builder.build(task["instruction"], pixels, len(shown)), None
            else:
                head = f"These are your historical observations: {'<image>' * len(shown)}. " if shown else ""
                text = tools_dialect.user_text(task["instruction"], [(k, *p) for k, p in enumerate(pixels)], [])
                prompt, system = f"{head}Current view: <image>.\n{text}", tools_dialect.SYSTEM
            content: list[dict[str, Any]] = []
            parts = prompt.split("<image>")
            for k, part in enumerate(parts):
                if part:
                    content.append({"type": "text", "text": part})
                if k < len(paths):
                    content.append({"type": "image", "image": paths[k]})
            messages = ([{"role": "system", "content": system}] if system else []) + [
                {"role": "user", "content": content}, {"role": "assistant", "content": label(sample, dialect)}]
            yield {"id": f"{task['scene_id']}/{task['task_id']}/{step}", "mode": sample["mode"],
                   "action_names": [ACTIONS[a] for a in sample.get("actions", [])], "messages": messages}


def _image(root: Path, images: Path, task: dict[str, Any], step: int) -> str:
    rel = Path(task["scene_id"]) / task["task_id"] / f"step_{step:04d}.jpg"
    path = images / rel
    if not path.exists():
        data = frame(root, task["scene_id"], task["task_id"], step)
        if data is None:
            raise ValueError(f"no frame {task['task_id']}/rgb/step_{step:04d} in {task['scene_id']}.lmdb")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return str(Path("images") / rel)

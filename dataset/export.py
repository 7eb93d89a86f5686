"""Chat-format export for generic trainers, built with the brain's own prompt code (no drift).

Each sample becomes one JSONL line: a user turn with the history frames and the current frame as
image files (in the prompt's ``<image>`` order) and the prompt text, and an assistant turn with the
label in the chosen dialect:

- ``agentvln``: the official templates (PromptBuilder) and outputs (STOP, ``<target> (u, v)``,
  ``<frontiers_coord> (u, v)``, ``<action> ...``);
- ``tools``: the tools dialect's user text with numbered candidates and a tool call
  (``planner__navigate`` with a candidate or a pixel, ``planner__move``, or ``done``).

Each record also carries ``model_input``: the recorded quantities the turn was built from
(``shared/model_input.ModelInput``: the instruction verbatim, the candidates' int-truncated pixels,
the prompt, the frames by path), from which ``agentvln train`` rebuilds the turn with the code the
brain's transformers backend runs. History frames follow the inference rule (``sample_history``: up
to 8, spread over the past saved steps). Frames are copied as stored (PNG by default: lossless); a
marked frame (tools dialect) is written as PNG.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from agentvln.dataset.build import FrameReader, image_suffix
from agentvln.dataset.schema import ACTIONS, samples
from agentvln.services.brain.dialects import agentvln
from agentvln.services.brain.dialects import tools as tools_dialect
from agentvln.shared.model_input import ModelInput, candidate_pixels, chat_messages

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
    with FrameReader(root) as frames:
        yield from _records(frames, data, out / "images", dialect, history)


def _records(frames: FrameReader, data: dict[str, Any], images: Path, dialect: Literal["agentvln", "tools"],
             history: int) -> Iterator[dict[str, Any]]:
    builder = agentvln.PromptBuilder()
    for task in data["tasks"]:
        saved = [i for i, a in enumerate(task["actions"]) if a is not None]
        # one conjunction per saved step, drawn in order: a replay of the episode through the brain, one
        # decision per saved step, meets the same ones (the official draws per sample, in shuffled order)
        conjunctions = {i: builder.draw() for i in saved} if dialect == "agentvln" else {}
        for sample in samples(task):
            step = sample["step"]
            past = [i for i in saved if i < step]
            shown = [past[k] for k in agentvln.sample_history(len(past), history)]
            pixels = candidate_pixels([tuple(p) for p in task["pixel_coords"][step]])
            paths = [_image(frames, images, task, i) for i in shown]
            # the tools loop shows the current frame with the numbered candidate markers drawn on it
            paths.append(_image(frames, images, task, step, marked=pixels if dialect == "tools" else None))
            head = f"These are your historical observations: {'<image>' * len(shown)}. " if shown else ""
            if dialect == "agentvln":
                prompt = builder.build(task["instruction"], pixels, len(shown), conjunction=conjunctions[step])
                system = None
            else:
                text = tools_dialect.user_text(task["instruction"], [(k, *p) for k, p in enumerate(pixels)], [])
                prompt, system = f"{head}Current view: <image>.\n{text}", tools_dialect.SYSTEM
            inp = ModelInput(dialect=dialect, instruction=task["instruction"], candidates=pixels, system=system,
                             prompt=prompt, history=paths[:-1], current=paths[-1])
            sid = f"{task['scene_id']}/{task['task_id']}/{step}"
            qd = (task.get("qd_pcot") or [None] * (step + 1))[step] if dialect == "tools" else None
            if qd and sample["mode"] == "target":
                # QD-PCoT as the tools loop runs it: the question first, then (its answer appended to the
                # user text) the pixel - two records, each exactly an inference prompt
                ask = {"name": qd["skill"].replace("/", "__"), "arguments": qd["arguments"]}
                yield _record(f"{sid}/ask", "question", inp, f"<tool_call>\n{json.dumps(ask)}\n</tool_call>", sample)
                text = tools_dialect.user_text(task["instruction"], [(k, *p) for k, p in enumerate(pixels)],
                                               [qd["answer"]])
                inp = inp.model_copy(update={"prompt": f"{head}Current view: <image>.\n{text}"})
            yield _record(sid, sample["mode"], inp, label(sample, dialect), sample)


def _record(sid: str, mode: str, inp: ModelInput, answer: str, sample: dict[str, Any]) -> dict[str, Any]:
    """The chat record (image files by path, for any trainer) and the recorded input it was built from
    (``model_input``: what ``agentvln train`` rebuilds the turn from, with the brain's code)."""
    return {"id": sid, "mode": mode, "action_names": [ACTIONS[a] for a in sample.get("actions", [])],
            "messages": chat_messages(inp.prompt, inp.frames, inp.system, answer),
            "model_input": inp.model_dump(exclude_none=True)}


def _image(frames: FrameReader, images: Path, task: dict[str, Any], step: int,
           marked: list[tuple[int, int]] | None = None) -> str:
    """The frame's file under ``images/`` (the stored bytes as they are; a marked frame as PNG), by its path."""
    data = frames.get(task["scene_id"], task["task_id"], step)
    if data is None:
        raise ValueError(f"no frame {task['task_id']}/rgb/step_{step:04d} in {task['scene_id']}.lmdb")
    suffix = ".png" if marked is not None else image_suffix(data)
    rel = Path(task["scene_id"]) / task["task_id"] / f"step_{step:04d}{'_marked' if marked is not None else ''}{suffix}"
    path = images / rel
    if not path.exists():
        if marked is not None:
            data = _draw_markers(data, marked)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return str(Path("images") / rel)


def _draw_markers(encoded: bytes, pixels: list[tuple[int, int]]) -> bytes:
    """The brain's own marker drawing (perception's overlay), so the picture matches inference; PNG, lossless."""
    import cv2
    import numpy as np

    from agentvln.shared.messages import CandidateWaypoint
    from agentvln.shared.visual_prompt import MarkerStyle, draw_candidates, encode_image

    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    cands = [CandidateWaypoint(id=k, pixel=(float(u), float(v)), world=(0.0, 0.0, 0.0), distance=0.0, bearing=0.0)
             for k, (u, v) in enumerate(pixels)]
    return encode_image(draw_candidates(rgb, cands, MarkerStyle()), "png")

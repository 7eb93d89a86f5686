"""Overfit and deploy, end to end, through the public CLI (docs/benchmarks.md, "Overfit and deploy").

A researcher's path on a handful of train episodes: ``agentvln episodes generate``, ``agentvln
dataset record`` (the oracle expert run through the real services, each decision's model input
recorded by the brain and labelled with the oracle's answer to it), ``agentvln train`` of a tiny
Qwen2.5-VL from scratch (random weights, a tokenizer learnt on the samples' own text) until its loss
is near zero, then the checkpoint deployed twice:

- **decision agreement**: every sample (a decision of the expert's run) is given to the brain's own
  ``transformers`` backend exactly as a decision would be, its greedy output parsed with the
  dialect's parser and compared with the expert's label (same kind, same pixel, same actions);
- **closed loop**: ``agentvln eval --brain transformers --model <checkpoint>`` on the same episodes
  through the real services, under the brain settings the data were recorded with; its SR against
  the expert's, and how many episodes retrace the expert's trajectory exactly.

The issue's targets are checked: SR within 10 points of the expert's, agreement >= 95 %, the last
epoch's loss < 0.05. ``agentvln dataset build`` data (the official tool's format) do not reach the
SR: their states follow the privileged path follower, not the labels as the brain executes them
(docs/benchmarks.md). The image budgets and the history length are passed explicitly to every step,
so training and deployment see the same inputs whatever the defaults are.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")

from tests.support import run_cli  # noqa: E402

# about 2 minutes on an idle 2-core machine (the 10); the bound leaves room for a loaded one
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SCENES = int(os.environ.get("AGENTVLN_OVERFIT_SCENES", "3"))  # train scenes ...
PER_SCENE = int(os.environ.get("AGENTVLN_OVERFIT_PER_SCENE", "2"))  # ... and episodes of each (31 samples)
HISTORY = 2  # history frames: dataset record --history, i.e. the brain's AGENTVLN_BRAIN_HISTORY_FRAMES
CURRENT_MAX_PIXELS = 640 * 480  # the current frame at its own size ...
PROCESSOR_MAX_PIXELS = 224 * 224  # ... which the tiny model's image processor brings to 8 x 12 visual tokens
HISTORY_MAX_PIXELS = 56 * 56  # a history frame: 2 x 2 visual tokens
EPOCHS = int(os.environ.get("AGENTVLN_OVERFIT_EPOCHS", "70"))  # batch 1: one optimizer step per sample
RECORDED = {"AGENTVLN_BRAIN_HISTORY_FRAMES": str(HISTORY), "AGENTVLN_BRAIN_EXECUTION": "paper",
            "AGENTVLN_BRAIN_CONJUNCTIONS": "task", "AGENTVLN_PLANNER_RECOVERY_ENABLED": "false"}
"""The brain and planner settings of the recording (``dataset record``'s defaults and --history), deployed alike."""
HIDDEN = int(os.environ.get("AGENTVLN_OVERFIT_HIDDEN", "128"))  # the tiny language model's width ...
LAYERS = int(os.environ.get("AGENTVLN_OVERFIT_LAYERS", "2"))  # ... and depth
LR = os.environ.get("AGENTVLN_OVERFIT_LR", "2e-3")  # cosine to zero: the last epochs settle the memorised answers
VISION = os.environ.get("AGENTVLN_OVERFIT_VISION", "frozen")  # frozen (paper), merger or all
SCHEDULE = os.environ.get("AGENTVLN_OVERFIT_SCHEDULE", "cosine")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # 2 threads on a busy 2-core machine: several x slower


def _cli(*args: str, timeout: float, env: dict[str, str] | None = None) -> str:
    done = run_cli(*args, timeout=timeout, env={**ONE_THREAD, **(env or {})})
    assert done.returncode == 0, f"agentvln {' '.join(args[:2])}: {done.stderr[-3000:]}"
    return done.stdout


def _texts(chat: Path) -> list[str]:
    """Every text of the samples' conversations (what the tiny model's tokenizer is trained on)."""
    out = []
    for line in (chat / "train.jsonl").read_text().splitlines():
        for m in json.loads(line)["messages"]:
            c = m["content"]
            out += [c] if isinstance(c, str) else [p["text"] for p in c if p["type"] == "text"]
    return out


def _decision_input(record: dict[str, Any], chat: Path) -> Any:
    """A sample's user turn as the brain hands it to a policy: the prompt with ``<image>`` markers, RGB frames."""
    from PIL import Image

    from agentvln.services.brain.backends.base import DecisionInput

    parts = record["messages"][-2]["content"]
    prompt = "".join("<image>" if p["type"] == "image" else p["text"] for p in parts)
    images = []
    for p in parts:
        if p["type"] == "image":
            with Image.open(chat / p["image"]) as im:
                images.append(np.asarray(im.convert("RGB")))
    system = record["messages"][0]["content"] if record["messages"][0]["role"] == "system" else None
    return DecisionInput(instruction="", prompt=prompt, images=images, frame=None, candidates=[],  # type: ignore[arg-type]
                         decision=0, client=None, system=system)  # type: ignore[arg-type]


def agreement(checkpoint: Path, chat: Path) -> dict[str, Any]:
    """Teacher-forced decision agreement through the deployed backend (its loader, budgets, greedy decoding)."""
    import torch

    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy
    from agentvln.services.brain.dialects.agentvln import parse

    torch.set_num_threads(1)
    policy = TransformersPolicy(checkpoint, "cpu")  # the budgets: the checkpoint's, as the brain reads them
    trained = policy.input_budgets
    assert (trained.current_max_pixels, trained.history_max_pixels) == (CURRENT_MAX_PIXELS, HISTORY_MAX_PIXELS)
    records = [json.loads(line) for line in (chat / "train.jsonl").read_text().splitlines()]
    same_kind = same = 0
    misses = []
    for record in records:
        want = parse(record["messages"][-1]["content"])
        got = parse(policy.generate(_decision_input(record, chat)))
        same_kind += got.kind == want.kind
        ok = (got.kind, got.pixel, got.actions) == (want.kind, want.pixel, want.actions)
        same += ok
        if not ok:
            misses.append({"id": record["id"], "label": want.raw, "output": got.raw})
    return {"samples": len(records), "agreement": same / len(records), "kind_agreement": same_kind / len(records),
            "misses": misses[:10]}


def test_a_tiny_model_overfit_on_expert_episodes_drives_the_services_like_the_expert(tmp_path: Path) -> None:
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    started = time.monotonic()
    episodes, chat = tmp_path / "train.json.gz", tmp_path / "recorded"
    _cli("episodes", "generate", "--split", "train", "--scenes", str(SCENES), "--per-scene", str(PER_SCENE),
         "--out", str(episodes), timeout=120)
    _cli("dataset", "record", "--episodes", str(episodes), "--out", str(chat), "--history", str(HISTORY),
         timeout=600)
    recording = json.loads((chat / "recording.json").read_text())
    assert {k: recording["environment"][k] for k in RECORDED} == RECORDED, recording
    expert = {e["episode_id"]: e for e in json.loads((chat / "expert" / "results.json").read_text())["episodes"]}
    expert_sr = recording["expert_sr"]
    samples = len((chat / "train.jsonl").read_text().splitlines())
    built = time.monotonic()

    tiny = build_tiny_qwen(tmp_path / "tiny", hidden_size=HIDDEN, layers=LAYERS, max_pixels=PROCESSOR_MAX_PIXELS,
                           corpus=_texts(chat), vocab_size=2000)
    checkpoint = tmp_path / "overfit"
    _cli("train", "--model", str(tiny), "--data", str(chat), "--out", str(checkpoint), "--lr", LR,
         "--batch-size", "1", "--max-steps", str(EPOCHS * samples), "--warmup-ratio", "0.02",
         "--save-every", "100000", "--current-max-pixels", str(CURRENT_MAX_PIXELS),
         "--history-max-pixels", str(HISTORY_MAX_PIXELS), "--vision", VISION, "--lr-schedule", SCHEDULE,
         "--cache-encoded", timeout=3000)
    losses = json.loads((checkpoint / "trainer-state" / "progress.json").read_text())["losses"]
    final_loss = sum(losses[-samples:]) / samples  # the last epoch's mean
    trained = time.monotonic()

    agreed = agreement(checkpoint, chat)
    measured = time.monotonic()

    run = tmp_path / "eval"
    # the image budgets are not set on the brain: it reads them from the checkpoint (agentvln-training.json)
    _cli("eval", "--brain", "transformers", "--model", str(checkpoint), "--episodes", str(episodes),
         "--out", str(run), "--plots", "0", "--episode-timeout", "240", "--map-source", recording["map_source"],
         timeout=3000, env={**RECORDED, "AGENTVLN_BRAIN_DEVICE": "cpu"})
    summary = json.loads((run / "results.json").read_text())["summary"]
    deployed = {e["episode_id"]: e for e in map(json.loads, (run / "episodes.jsonl").read_text().splitlines())}
    ends = [{"episode": k, "outcome": e["outcome"], "ne": round(e["metrics"]["ne"], 2), "steps": e["steps"],
             "decisions": e["decisions"], "expert": {"outcome": expert[k]["outcome"], "steps": expert[k]["steps"]},
             "same_trajectory": e["trajectory"] == expert[k]["trajectory"]} for k, e in sorted(deployed.items())]
    figures = {"episodes": len(expert), "kept": recording["episodes_kept"], "samples": samples, "ends": ends,
               "retraced": sum(e["same_trajectory"] for e in ends),
               "hidden": HIDDEN, "layers": LAYERS, "lr": LR,
               "vision": VISION, "schedule": SCHEDULE,
               "expert_sr": expert_sr, "sr": summary["sr"],
               "final_loss": final_loss, "first_loss": losses[0], "steps": len(losses), **agreed,
               "seconds": {"data": built - started, "train": trained - built, "agreement": measured - trained,
                           "eval": time.monotonic() - measured, "total": time.monotonic() - started},
               "load_average": os.getloadavg()}
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=1))
    if report := os.environ.get("AGENTVLN_OVERFIT_REPORT"):  # where a documented run keeps its figures
        Path(report).write_text(json.dumps(figures, indent=1))
    print(json.dumps(figures, indent=1))
    # the path itself must work: every episode scored, every sample decided, the loss well down
    assert summary["scored"] == len(expert) and agreed["samples"] == samples, figures
    # the targets that this recipe reaches (docs/benchmarks.md, "Overfit and deploy"): a regression fails
    assert final_loss < 0.05, figures
    assert agreed["agreement"] >= 0.95, figures
    assert summary["sr"] >= expert_sr - 0.10, figures

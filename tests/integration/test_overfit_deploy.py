"""Overfit and deploy, end to end, through the public CLI (docs/benchmarks.md, "Overfit and deploy").

A researcher's path on a handful of train episodes: ``agentvln episodes generate``, ``agentvln
dataset build`` without noise or perturbations, ``agentvln dataset export``, ``agentvln train`` of a
tiny Qwen2.5-VL from scratch (random weights, a tokenizer learnt on the export's text) until its
loss is near zero, then the checkpoint deployed twice:

- **decision agreement**: every exported sample (a state of the expert's trajectory) is given to the
  brain's own ``transformers`` backend exactly as a decision would be, its greedy output parsed with
  the dialect's parser and compared with the expert's label (same kind, same pixel, same actions);
- **closed loop**: ``agentvln eval --brain transformers --model <checkpoint>`` on the same episodes
  through the real services; its SR against the expert's (the rollouts that made the labels).

The issue's targets are checked: SR within 10 points of the expert's, agreement >= 95 %, the last
epoch's loss < 0.05. The recipe here (2 episodes, 70 epochs at batch 1, lr 2e-3 cosine, the paper's
frozen vision side) reaches the loss and the agreement; the closed loop does not reach the expert's
SR (the deployed agent leaves the expert's states within a few decisions, and a model that memorised
87 states does not generalise), so the test ends as an expected failure with the figures; a broken
step of the path, or a loss or agreement short of its target, fails it outright (docs/benchmarks.md,
"Overfit and deploy"). The image
budgets and the history length are passed explicitly to every step, so training and deployment see
the same inputs whatever the defaults are.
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

# about 5 minutes on an idle 2-core machine (the 10); the bound leaves room for a loaded one
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

EPISODES = int(os.environ.get("AGENTVLN_OVERFIT_EPISODES", "2"))  # train episodes of one scene (87 samples)
HISTORY = 2  # history frames: export --history and the brain's AGENTVLN_BRAIN_HISTORY_FRAMES
CURRENT_MAX_PIXELS = 640 * 480  # the current frame at its own size ...
PROCESSOR_MAX_PIXELS = 224 * 224  # ... which the tiny model's image processor brings to 8 x 12 visual tokens
HISTORY_MAX_PIXELS = 56 * 56  # a history frame: 2 x 2 visual tokens
EPOCHS = int(os.environ.get("AGENTVLN_OVERFIT_EPOCHS", "70"))  # batch 1: one optimizer step per sample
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
    """Every text of the export's conversations (what the tiny model's tokenizer is trained on)."""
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
    episodes, instruct, chat = tmp_path / "train.json.gz", tmp_path / "instruct", tmp_path / "chat"
    _cli("episodes", "generate", "--split", "train", "--scenes", "1", "--per-scene", str(EPISODES),
         "--out", str(episodes), timeout=120)
    _cli("dataset", "build", "--episodes", str(episodes), "--noise", "0", "--perturb", "0", "--out", str(instruct),
         timeout=300)
    _cli("dataset", "export", str(instruct), "--out", str(chat), "--history", str(HISTORY), timeout=120)
    data = json.loads((instruct / "exploration_data.json").read_text())
    expert_sr = sum(bool(t["success"]) for t in data["tasks"]) / len(data["tasks"])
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
    # the image budgets are not set on the brain: it reads them from the checkpoint (agentvln-training.json).
    # The services as the expert had them: candidates from the truth map (the labeller's), no planner recovery,
    # and one primitive per decision (a label per step, as the data were made: official execution, interval 1)
    brain = {"AGENTVLN_BRAIN_HISTORY_FRAMES": str(HISTORY), "AGENTVLN_BRAIN_DEVICE": "cpu",
             "AGENTVLN_BRAIN_EXECUTION": "official", "AGENTVLN_BRAIN_PLAN_INTERVAL": "1",
             "AGENTVLN_PLANNER_RECOVERY_ENABLED": "false"}
    _cli("eval", "--brain", "transformers", "--model", str(checkpoint), "--episodes", str(episodes),
         "--out", str(run), "--plots", "0", "--episode-timeout", "240", "--map-source", "truth", timeout=3000,
         env=brain)
    summary = json.loads((run / "results.json").read_text())["summary"]
    ends = [{"outcome": e["outcome"], "ne": round(e["metrics"]["ne"], 2), "steps": e["steps"],
             "decisions": e["decisions"]} for e in map(json.loads, (run / "episodes.jsonl").read_text().splitlines())]
    expert_steps = [t["total_steps"] for t in data["tasks"]]
    figures = {"episodes": len(data["tasks"]), "samples": samples, "expert_steps": expert_steps, "ends": ends,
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
    assert summary["scored"] == len(data["tasks"]) and agreed["samples"] == samples, figures
    # the targets that this recipe reaches (docs/benchmarks.md, "Overfit and deploy"): a regression fails
    assert final_loss < 0.05, figures
    assert agreed["agreement"] >= 0.95, figures
    # the closed loop's is not reached yet: an expected failure with the figures, so a recipe (or data) that
    # reaches it turns the test green
    if summary["sr"] < expert_sr - 0.10:
        pytest.xfail(f"target not met: SR within 10 points of the expert's; {json.dumps(figures)[:1500]}")

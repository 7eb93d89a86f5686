"""Fine-tunes Qwen2.5-VL (or Qwen3-VL) on the chat export of AgentVLN-Instruct.

Defaults follow the paper; where it is silent, the official code; where both are, ours (each field
says which; training/README.md has the table). The paper: vision encoder and multimodal projector
(merger) frozen, AdamW, cosine schedule, peak lr 2e-5, warmup ratio 0.03, batch 128, 8 history
frames (the export's), LLaVA-Video-178K mixed in (``cotrain_data``). The official code: weight
decay 0.01 on every parameter, no separate embedding lr, 3 epochs, gradient clip 1.0, seed 42,
loss only on the assistant response. bf16 and gradient checkpointing on a GPU, fp32 on the CPU;
resumable; optional LoRA (peft, ours).

The model is loaded and prompted exactly as the brain's transformers backend does: the same loader,
and the chat turn, image budgets and truncation of ``shared/model_input`` (by default the official:
frames at their own size, 4096 tokens); saved as a folder that backend loads as is, with the budgets
in ``agentvln-training.json`` so the brain shows the model what it was trained on.

Data parallel under ``accelerate launch --num_processes N``: the batch is global, each rank trains
its own ``batch_size / N`` samples of every step (``sampling.SamplePlan``) with gradient
accumulation inside the rank, and the schedule steps once per optimizer step.

The model is loaded and prompted exactly as the brain's transformers backend does (same loader,
same image budgets, same chat template), and saved as a folder that backend loads as is.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field

from agentvln.shared.model_input import (OFFICIAL_MAX_LENGTH, TRAINING_FILE, InputBudgets, ModelInput, fitted,
                                         read_frame, tokenize)
from agentvln.shared.model_input import model_messages as model_input_messages
from agentvln.training.cotrain import LlavaRecord, cotrain_messages, read_cotrain
from agentvln.training.sampling import SamplePlan

log = logging.getLogger(__name__)


class TrainConfig(BaseModel):
    model: Path = Field(description="a local Qwen2.5-VL / Qwen3-VL folder (never a hub id)")
    data: Path = Field(description="an `agentvln dataset export --format qwen` folder (train.jsonl + images/)")
    out: Path
    lr: float = Field(default=2e-5, gt=0, description="peak lr (paper)")
    embedding_lr: float | None = Field(default=None, gt=0,
                                       description="a separate lr for embeddings and LM head (ours; default: "
                                                   "none, as in the official code)")
    weight_decay: float = Field(default=0.01, ge=0, description="AdamW decay (official code)")
    decay_norms_and_biases: bool = Field(default=True,
                                         description="decay every parameter (official code); False: matrices only")
    warmup_ratio: float = Field(default=0.03, ge=0, lt=1, description="linear warmup, then cosine (paper)")
    lr_schedule: Literal["cosine", "constant"] = Field(
        default="cosine", description="after the warmup: cosine to zero (paper) or constant (ours)")
    vision: Literal["frozen", "merger", "all"] = Field(
        default="frozen", description="what of the vision side trains: frozen (encoder and merger: paper), merger "
                                      "(the official code's tune_mm_mlp), all (the encoder too; ours: a model "
                                      "trained from scratch, whose random encoder is no prior)")
    cache_encoded: bool = Field(default=False,
                                description="keep every encoded sample in memory after its first epoch (ours: "
                                            "small data sets; encoding is deterministic, so results are the same)")
    batch_size: int = Field(default=128, ge=1,
                            description="global batch over all processes (paper); accumulation makes up the rest")
    micro_batch: int = Field(default=1, ge=1, le=1, description="samples per forward (1: no padding; ours)")
    epochs: float = Field(default=3.0, gt=0, description="official code (the paper does not say)")
    max_steps: int | None = Field(default=None, ge=1, description="optimizer steps (overrides epochs)")
    grad_clip: float = Field(default=1.0, gt=0, description="official code")
    seed: int = Field(default=42, description="sample order and co-training draw (official code's seed)")
    save_every: int = Field(default=50, ge=1, description="optimizer steps between resumable states (ours)")
    current_max_pixels: int | None = Field(default=None, ge=28 * 28,
                                           description="current frame's pixels; None: full size (official code)")
    history_max_pixels: int | None = Field(default=None, ge=28 * 28,
                                           description="pixels per history frame; None: full size (official code)")
    max_length: int | None = Field(default=OFFICIAL_MAX_LENGTH, ge=64,
                                   description="tokens; truncated beyond (official code)")
    lora_rank: int | None = Field(default=None, ge=1, le=256, description="train LoRA adapters instead (merged at "
                                                                           "save; ours: paper and code fine-tune fully)")
    gradient_checkpointing: bool | None = Field(default=None, description="default: on for GPUs")
    cotrain_data: Path | None = Field(default=None, description="LLaVA-format JSON / JSONL of image or video QA")
    cotrain_media: Path | None = Field(default=None, description="root of its image/video paths (default: its folder)")
    cotrain_ratio: float | None = Field(default=None, ge=0, lt=1,
                                        description="fraction of each epoch's samples drawn from it; None: all of it "
                                                    "once per epoch (the official code concatenates)")
    cotrain_video_frames: int = Field(default=8, ge=1, description="frames per video, as images (official code)")


def read_samples(data: Path) -> list[dict[str, Any]]:
    path = data / "train.jsonl"
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            messages = record["messages"]
            ok = (isinstance(messages, list) and len(messages) >= 2 and messages[-1].get("role") == "assistant"
                  and isinstance(messages[-1].get("content"), str))
        except (ValueError, KeyError, AttributeError, TypeError):
            ok = False
        if not ok:
            raise ValueError(f"{path}:{n} is not a chat record with an assistant answer")
        out.append(record)
    if not out:
        raise ValueError(f"{path} holds no samples")
    return out


def budgets_of(config: TrainConfig) -> InputBudgets:
    """The input budgets of this run: saved in the checkpoint (``agentvln-training.json``) for the brain."""
    return InputBudgets(current_max_pixels=config.current_max_pixels, history_max_pixels=config.history_max_pixels,
                        max_length=config.max_length)


def model_messages(record: dict[str, Any], root: Path, budgets: InputBudgets) -> list[dict[str, Any]]:
    """The sample's chat turn and answer, built as the brain builds it (``shared/model_input``).

    A record of ``agentvln dataset export`` carries its ``model_input`` (the recorded quantities):
    the turn is rebuilt from it with the brain's code. Any other chat record's file images are
    loaded and fitted to the same budgets (the last image is the current frame).
    """
    answer = record["messages"][-1]["content"]
    if "model_input" in record:
        inp = ModelInput.model_validate(record["model_input"])
        return model_input_messages(inp, [_frame(record, root, ref) for ref in inp.frames], budgets, answer)
    messages = []
    for m in record["messages"]:
        if isinstance(m["content"], str):
            messages.append(m)
            continue
        refs = [c["image"] for c in m["content"] if c["type"] == "image"]
        images = iter(fitted([_frame(record, root, ref) for ref in refs], budgets))
        messages.append({**m, "content": [{"type": "image", "image": next(images)} if c["type"] == "image" else c
                                          for c in m["content"]]})
    return messages


def _frame(record: dict[str, Any], root: Path, ref: str) -> Any:
    try:
        return read_frame(root / ref)
    except OSError as exc:
        raise ValueError(f"sample {record.get('id')}: cannot read image {ref}: {exc}") from None


def encode(processor: Any, messages: list[dict[str, Any]], budgets: InputBudgets | None = None) -> dict[str, Any]:
    """Token ids with labels only on the assistant's answer (everything the prompt renders is -100).

    The prompt is tokenized exactly as the brain tokenizes it (``shared/model_input.tokenize``, with
    the truncation); the conversation with the same limit, so an answer past it is cut, as officially.
    """
    budgets = budgets or InputBudgets()
    full = tokenize(processor, messages, budgets, generation=False)
    prompt = tokenize(processor, messages[:-1], budgets, generation=True)
    n = prompt["input_ids"].shape[1]
    if not bool((full["input_ids"][0, :n] == prompt["input_ids"][0]).all()):
        raise ValueError("the chat template does not render the prompt as a prefix of the conversation")
    if full["input_ids"].shape[1] <= n:
        raise ValueError(f"a prompt of {n} tokens leaves no room for the answer within max_length "
                         f"{budgets.max_length}: raise it or lower the pixel budgets")
    labels = full["input_ids"].clone()
    labels[:, :n] = -100
    return {**full, "labels": labels}


def trainable(model: Any, config: TrainConfig) -> Any:
    """Freeze the vision side as ``config.vision`` says (by default all of it); optionally wrap the language
    model with LoRA."""
    visual = model.model.visual
    visual.requires_grad_(config.vision == "all")
    if config.vision == "merger":
        # Qwen2.5-VL's merger; Qwen3-VL adds the deepstack mergers, which the official code trains with it
        for name in ("merger", "deepstack_merger_list"):
            if hasattr(visual, name):
                getattr(visual, name).requires_grad_(True)
    if config.lora_rank:
        try:
            from peft import LoraConfig, get_peft_model
        except ImportError:
            raise ValueError("LoRA needs peft: pip install peft") from None
        lora = LoraConfig(r=config.lora_rank, lora_alpha=2 * config.lora_rank, lora_dropout=0.0,
                          target_modules=r".*language_model.*\.(q|k|v|o|gate|up|down)_proj")
        model = get_peft_model(model, lora)
    return model


def param_groups(model: Any, config: TrainConfig) -> list[dict[str, Any]]:
    """One group by default (the official code decays everything at one lr); the optional groups are ours."""
    decay, no_decay, embed = [], [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if config.embedding_lr is not None and ("embed_tokens" in name or "lm_head" in name):
            embed.append(p)
        elif p.ndim < 2 and not config.decay_norms_and_biases:
            no_decay.append(p)
        else:
            decay.append(p)
    groups = [{"params": decay, "weight_decay": config.weight_decay, "lr": config.lr},
              {"params": no_decay, "weight_decay": 0.0, "lr": config.lr},
              {"params": embed, "weight_decay": config.weight_decay, "lr": config.embedding_lr}]
    return [g for g in groups if g["params"]]


class Data:
    """The navigation samples and the optional co-training samples, in ``SamplePlan``'s index space."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.nav = read_samples(config.data)
        self.cotrain: list[LlavaRecord] = read_cotrain(config.cotrain_data) if config.cotrain_data else []
        if config.cotrain_ratio and not self.cotrain:
            raise ValueError("--cotrain-ratio needs --cotrain-data")
        self.media = config.cotrain_media or (config.cotrain_data.parent if config.cotrain_data else Path())

    def plan(self) -> SamplePlan:
        return SamplePlan(n_nav=len(self.nav), n_cotrain=len(self.cotrain), cotrain_ratio=self.config.cotrain_ratio,
                          batch_size=self.config.batch_size, seed=self.config.seed)

    def sample_id(self, index: int) -> str:
        if index < len(self.nav):
            return str(self.nav[index].get("id", index))
        return f"cotrain:{self.cotrain[index - len(self.nav)].id}"

    def messages(self, index: int) -> list[dict[str, Any]]:
        c = self.config
        if index < len(self.nav):
            return model_messages(self.nav[index], c.data, budgets_of(c))
        return cotrain_messages(self.cotrain[index - len(self.nav)], self.media, c.current_max_pixels,
                                c.history_max_pixels, c.cotrain_video_frames)


def load_sample(data: Data, processor: Any, index: int) -> dict[str, Any]:
    """One encoded sample (the seam tests watch to see which rank trains on what)."""
    return encode(processor, data.messages(index), budgets_of(data.config))


def accumulation(config: TrainConfig, world: int) -> int:
    """Forwards per rank per optimizer step, so that the global batch is ``batch_size`` for any ``world``."""
    per_step = world * config.micro_batch
    if config.batch_size % per_step:
        raise ValueError(f"the batch of {config.batch_size} does not split into {world} processes x "
                         f"{config.micro_batch} samples per forward; choose a multiple of {per_step}")
    return config.batch_size // per_step


def train(config: TrainConfig, on_step: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Runs to the end (or resumes); returns the loss and lr history and where the checkpoint is.

    The scheduler is not handed to ``accelerator.prepare``: its wrapper steps once per process per
    optimizer step (it assumes per-process batches), which would run the warmup and cosine N times
    too fast. It is stepped here once per optimizer step and saved with the state.
    """
    import torch
    from accelerate import Accelerator
    from transformers import get_constant_schedule_with_warmup, get_cosine_schedule_with_warmup

    from agentvln.services.brain.vlm.loader import load_model, load_processor

    data = Data(config)
    plan = data.plan()
    state_dir = config.out / "trainer-state"
    if (state_dir / "progress.json").exists() and not (state_dir / "custom_checkpoint_0.pkl").exists():
        raise ValueError(f"{state_dir} was saved by an earlier trainer (it holds no scheduler state); "
                         "remove it to start over")
    accelerator = Accelerator()
    world, rank = accelerator.num_processes, accelerator.process_index
    accum = accumulation(config, world)
    log.info("batch %d = %d processes x %d forwards", config.batch_size, world, accum)
    device = "cuda" if accelerator.device.type == "cuda" else "cpu"
    processor = load_processor(config.model)
    model, _ = load_model(config.model, device)
    model.train()
    if config.gradient_checkpointing if config.gradient_checkpointing is not None else device == "cuda":
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    model = trainable(model, config)
    total = config.max_steps or plan.total_steps(config.epochs)
    optimizer = torch.optim.AdamW(param_groups(model, config), lr=config.lr)
    warmup = math.ceil(config.warmup_ratio * total)
    scheduler = (get_cosine_schedule_with_warmup(optimizer, warmup, total) if config.lr_schedule == "cosine"
                 else get_constant_schedule_with_warmup(optimizer, warmup))
    model, optimizer = accelerator.prepare(model, optimizer)
    accelerator.register_for_checkpointing(scheduler)  # saved as custom_checkpoint_0.pkl
    start, history, lrs = 0, [], []
    if (state_dir / "progress.json").exists():
        accelerator.load_state(str(state_dir))
        progress = json.loads((state_dir / "progress.json").read_text())
        start, history, lrs = progress["step"], progress["losses"], progress.get("lrs", [])
        log.info("resuming at step %d of %d", start, total)
    cache: dict[int, dict[str, Any]] = {}

    def sample(index: int) -> dict[str, Any]:
        if not config.cache_encoded:
            return load_sample(data, processor, index)
        if index not in cache:
            cache[index] = load_sample(data, processor, index)
        return cache[index]

    for step, indices in plan.steps(start, total, rank, world):
        lrs.append(scheduler.get_last_lr()[0])
        loss_sum = _accumulate(accelerator, model, (sample(i) for i in indices), accum)
        accelerator.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        history.append(float(accelerator.reduce(loss_sum, reduction="sum")) / config.batch_size)
        if on_step is not None and accelerator.is_main_process:
            on_step(step + 1, total, history[-1])
        if (step + 1) % config.save_every == 0 and step + 1 < total:
            _save_state(accelerator, state_dir, step + 1, history, lrs)
    _save(accelerator, model, processor, config)
    _save_state(accelerator, state_dir, total, history, lrs)
    return {"steps": total, "losses": history, "lrs": lrs, "checkpoint": str(config.out),
            "main": accelerator.is_main_process}


def _accumulate(accelerator: Any, model: Any, samples: Iterator[dict[str, Any]], count: int) -> Any:
    """Backward over this rank's samples of the step; returns the summed loss (a tensor, for ``reduce``).

    Each loss is divided by the rank's count and DDP averages over ranks, so the gradient is the mean
    over the global batch, as in one process; it is all-reduced only on the last backward.
    """
    import torch

    total = torch.zeros((), device=accelerator.device)
    for k, sample in enumerate(samples):  # encoded one at a time: a step's images need not fit in memory
        inputs = {key: v.to(accelerator.device) for key, v in sample.items()}
        with accelerator.no_sync(model) if k < count - 1 else contextlib.nullcontext():
            loss = model(**inputs).loss
            accelerator.backward(loss / count)
        total += loss.detach().float()
    return total


def _save_state(accelerator: Any, state_dir: Path, step: int, history: list[float], lrs: list[float]) -> None:
    state_dir.mkdir(parents=True, exist_ok=True)
    accelerator.save_state(str(state_dir))
    if accelerator.is_main_process:
        (state_dir / "progress.json").write_text(json.dumps({"step": step, "losses": history, "lrs": lrs}))
    accelerator.wait_for_everyone()


def _save(accelerator: Any, model: Any, processor: Any, config: TrainConfig) -> None:
    """A folder the brain's transformers backend loads as is (LoRA merged into the weights)."""
    accelerator.wait_for_everyone()
    if not accelerator.is_main_process:
        return
    model = accelerator.unwrap_model(model)
    if config.lora_rank:
        model = model.merge_and_unload()
    model.save_pretrained(config.out)
    processor.save_pretrained(config.out)
    # the budgets (current/history_max_pixels, max_length) the brain's transformers backend reads back
    (config.out / TRAINING_FILE).write_text(config.model_dump_json(indent=2))

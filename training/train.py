"""Fine-tunes Qwen2.5-VL (or Qwen3-VL) on the chat export of AgentVLN-Instruct.

The paper's recipe: the vision encoder and the multimodal projector (merger) frozen, AdamW, cosine
schedule, peak lr 2e-5, warmup ratio 0.03, effective batch 128 by gradient accumulation, 8 history
frames (the export's). Where the paper is silent, the official code's choices: weight decay only
on matrices (not biases or norms), a separate lr for the embeddings/LM head, loss only on the
assistant response. bf16 and gradient checkpointing on a GPU, fp32 on the CPU; resumable;
multi-GPU by ``accelerate launch`` (the loop runs under an ``Accelerator``); optional LoRA (peft).

The model is loaded and prompted exactly as the brain's transformers backend does: the same loader,
and the chat turn, image budgets and truncation of ``shared/model_input`` (by default the official:
frames at their own size, 4096 tokens); saved as a folder that backend loads as is, with the budgets
in ``agentvln-training.json`` so the brain shows the model what it was trained on.
"""

from __future__ import annotations

import json
import logging
import math
import random
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from agentvln.shared.model_input import (OFFICIAL_MAX_LENGTH, TRAINING_FILE, InputBudgets, ModelInput, fitted,
                                         read_frame, tokenize)
from agentvln.shared.model_input import model_messages as model_input_messages

log = logging.getLogger(__name__)


class TrainConfig(BaseModel):
    model: Path = Field(description="a local Qwen2.5-VL / Qwen3-VL folder (never a hub id)")
    data: Path = Field(description="an `agentvln dataset export --format qwen` folder (train.jsonl + images/)")
    out: Path
    lr: float = Field(default=2e-5, gt=0)
    embedding_lr: float | None = Field(default=None, gt=0, description="embeddings and LM head (default: lr)")
    weight_decay: float = Field(default=0.0, ge=0)
    warmup_ratio: float = Field(default=0.03, ge=0, lt=1)
    batch_size: int = Field(default=128, ge=1, description="effective batch (gradient accumulation)")
    micro_batch: int = Field(default=1, ge=1, le=1, description="samples per forward (1: no padding)")
    epochs: float = Field(default=1.0, gt=0)
    max_steps: int | None = Field(default=None, ge=1, description="optimizer steps (overrides epochs)")
    grad_clip: float = Field(default=1.0, gt=0)
    seed: int = 0
    save_every: int = Field(default=50, ge=1, description="optimizer steps between resumable checkpoints")
    current_max_pixels: int | None = Field(default=None, ge=28 * 28, description="None: full size (the official)")
    history_max_pixels: int | None = Field(default=None, ge=28 * 28, description="None: full size (the official)")
    max_length: int | None = Field(default=OFFICIAL_MAX_LENGTH, ge=64, description="tokens; truncated beyond (official)")
    lora_rank: int | None = Field(default=None, ge=1, le=256, description="train LoRA adapters instead (merged at save)")
    gradient_checkpointing: bool | None = Field(default=None, description="default: on for GPUs")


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
    """Freeze the vision tower and its merger; optionally wrap the language model with LoRA."""
    model.model.visual.requires_grad_(False)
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
    decay, no_decay, embed = [], [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if "embed_tokens" in name or "lm_head" in name:
            embed.append(p)
        elif p.ndim < 2:
            no_decay.append(p)
        else:
            decay.append(p)
    groups = [{"params": decay, "weight_decay": config.weight_decay, "lr": config.lr},
              {"params": no_decay, "weight_decay": 0.0, "lr": config.lr},
              {"params": embed, "weight_decay": 0.0, "lr": config.embedding_lr or config.lr}]
    return [g for g in groups if g["params"]]


def train(config: TrainConfig, on_step: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """Runs to the end (or resumes); returns the loss history and where the checkpoint is."""
    import torch
    from accelerate import Accelerator
    from transformers import get_cosine_schedule_with_warmup

    from agentvln.services.brain.vlm.loader import load_model, load_processor

    records = read_samples(config.data)
    accum = max(1, config.batch_size // config.micro_batch)
    accelerator = Accelerator(gradient_accumulation_steps=accum)
    device = "cuda" if accelerator.device.type == "cuda" else "cpu"
    processor = load_processor(config.model)
    model, _ = load_model(config.model, device)
    model.train()
    if config.gradient_checkpointing if config.gradient_checkpointing is not None else device == "cuda":
        model.gradient_checkpointing_enable()
    model = trainable(model, config)
    total = config.max_steps or max(1, math.ceil(len(records) * config.epochs / accum))
    optimizer = torch.optim.AdamW(param_groups(model, config), lr=config.lr)
    scheduler = get_cosine_schedule_with_warmup(optimizer, math.ceil(config.warmup_ratio * total), total)
    model, optimizer, scheduler = accelerator.prepare(model, optimizer, scheduler)
    state_dir = config.out / "trainer-state"
    step, history = 0, []
    if (state_dir / "progress.json").exists():
        accelerator.load_state(str(state_dir))
        progress = json.loads((state_dir / "progress.json").read_text())
        step, history = progress["step"], progress["losses"]
        log.info("resuming at step %d of %d", step, total)
    for batch_losses in _batches(records, config, processor, accum, step, total):
        losses = []
        for inputs in batch_losses:
            with accelerator.accumulate(model):
                inputs = {k: v.to(accelerator.device) for k, v in inputs.items()}
                loss = model(**inputs).loss
                accelerator.backward(loss)
                if accelerator.sync_gradients:
                    accelerator.clip_grad_norm_(model.parameters(), config.grad_clip)
                optimizer.step()
                scheduler.step()
                optimizer.zero_grad()
                losses.append(float(loss.detach()))
        step += 1
        history.append(sum(losses) / len(losses))
        if on_step is not None:
            on_step(step, total, history[-1])
        if step % config.save_every == 0 and step < total:
            _save_state(accelerator, state_dir, step, history)
    _save(accelerator, model, processor, config)
    _save_state(accelerator, state_dir, step, history)
    return {"steps": step, "losses": history, "checkpoint": str(config.out)}


def _batches(records: list[dict[str, Any]], config: TrainConfig, processor: Any, accum: int, start: int,
             total: int) -> Iterator[list[dict[str, Any]]]:
    """Optimizer step ``start`` .. ``total``: each a list of ``accum`` encoded samples (a seeded order per epoch)."""
    order: list[int] = []
    epoch = 0
    for step in range(total):
        batch = []
        while len(batch) < accum:
            if not order:
                order = list(range(len(records)))
                random.Random(config.seed + epoch).shuffle(order)
                epoch += 1
            batch.append(order.pop())
        if step < start:
            continue
        budgets = budgets_of(config)
        yield [encode(processor, model_messages(records[i], config.data, budgets), budgets) for i in batch]


def _save_state(accelerator: Any, state_dir: Path, step: int, history: list[float]) -> None:
    state_dir.mkdir(parents=True, exist_ok=True)
    accelerator.save_state(str(state_dir))
    (state_dir / "progress.json").write_text(json.dumps({"step": step, "losses": history}))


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

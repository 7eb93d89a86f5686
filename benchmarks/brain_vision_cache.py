"""The transformers backend's vision-feature cache: one policy call with 8 history frames, cache off / cold / warm.

    .venv/bin/python benchmarks/brain_vision_cache.py [--model tiny|wide|both] [--reps 5] [--threads N]

The call is the loop's 9th decision (history = the 8 past frames, then the current one, 640x480
random frames; history at 128x28x28 pixels), timed through ``TransformersPolicy.generate`` on the
same model object, each case in turn within every repetition (medians of wall time, and of the
process's CPU time, which a shared machine disturbs less):

- ``off``: ``vision_cache_frames=0``, the plain processor path (every frame resized, preprocessed, encoded);
- ``cold``: the cache emptied before the call: all 9 frames missed (the cache's own overhead included);
- ``steady``: the cache as the previous decision left it: 2 misses (the new current frame, and the
  previous current frame at the history budget), 7 hits - what every decision of a task meets;
- ``warm``: the same call again, 9 hits (a QD-PCoT round of the tools dialect re-asks with the same images).

Models, random weights, fp32 on the CPU:
- ``tiny``: ``vlm/tiny.py`` (the real architecture, vision hidden 64, 2 blocks; its processor caps every
  frame at 128x28x28, so all 9 frames are 117 tokens); greedy, up to 128 new tokens, and again with 1
  new token (time to the first token: the prepare and prefill the cache acts on; the decode steps
  after it cost the same in every case);
- ``wide``: Qwen2.5-VL-3B's widths (ViT hidden 1280, 16 heads, MLP 3420, window 112, merger to 2048;
  LLM hidden 2048, 16/2 heads, MLP 11008) at 1/8 of the ViT's depth (4 of 32 blocks, the last with full
  attention) and 1/9 of the LLM's (4 of 36 layers), so the ViT : LLM cost split is roughly the 3B's;
  the current frame at 640x480 (391 tokens), history frames 130 tokens each; 8 new tokens forced
  (``min_new_tokens``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

CASES = ("off", "cold", "steady", "warm")


def build(kind: str) -> tuple[Any, Any, int, dict[str, Any]]:
    """(model, processor, max_new_tokens, extra generate options)."""
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from agentvln.services.brain.vlm.loader import ImageOnlyQwen2_5_VLProcessor, load_model, load_processor
    from agentvln.services.brain.vlm.tiny import CHAT_TEMPLATE, SPECIAL, build_tiny_qwen, build_tokenizer

    if kind == "tiny":
        import tempfile

        folder = build_tiny_qwen(Path(tempfile.mkdtemp(prefix="tiny-qwen-")))
        model, _ = load_model(folder, "cpu")
        return model, load_processor(folder), 128, {}
    tokenizer = build_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL}
    config = Qwen2_5_VLConfig(
        text_config={"hidden_size": 2048, "num_hidden_layers": 4, "num_attention_heads": 16, "num_key_value_heads": 2,
                     "intermediate_size": 11008, "vocab_size": ((len(tokenizer) + 63) // 64) * 64,
                     "max_position_embeddings": 32768,
                     "rope_parameters": {"rope_type": "default", "rope_theta": 1e6, "mrope_section": [16, 24, 24]},
                     "tie_word_embeddings": True, "bos_token_id": ids["<|endoftext|>"],
                     "eos_token_id": ids["<|im_end|>"], "pad_token_id": ids["<|endoftext|>"]},
        vision_config={"depth": 4, "hidden_size": 1280, "num_heads": 16, "intermediate_size": 3420, "patch_size": 14,
                       "spatial_merge_size": 2, "temporal_patch_size": 2, "window_size": 112,
                       "fullatt_block_indexes": [3], "out_hidden_size": 2048},
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True)
    torch.manual_seed(0)
    model = Qwen2_5_VLForConditionalGeneration(config).eval()
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    processor = ImageOnlyQwen2_5_VLProcessor(image_processor=Qwen2VLImageProcessorPil(min_pixels=56 * 56,
                                                                                      max_pixels=28 * 28 * 1280),
                                             tokenizer=tokenizer, chat_template=CHAT_TEMPLATE)
    return model, processor, 8, {"min_new_tokens": 8}


def decisions(n: int) -> list[Any]:
    """The loop's first ``n`` decisions' inputs (history sampled as the loop does), over random 640x480 frames."""
    from agentvln.services.brain.backends.base import DecisionInput
    from agentvln.services.brain.dialects.agentvln import PromptBuilder, sample_history

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(n)]
    builder = PromptBuilder()
    out = []
    for i in range(n):
        history = [frames[j] for j in sample_history(i, 8)]
        prompt = builder.build("Walk past the blue sofa and stop at the fridge.", [(320, 400), (100, 380)],
                               len(history))
        out.append(DecisionInput(instruction="", prompt=prompt, images=[*history, frames[i]], frame=None,  # type: ignore[arg-type]
                                 candidates=[], decision=i, client=None))  # type: ignore[arg-type]
    return out


def run(kind: str, reps: int, first_token: bool = False, history_max_pixels: int | None = 128 * 28 * 28
        ) -> dict[str, Any]:
    """The four cases on one model; ``first_token``: stop after one new token (prepare + prefill only);
    ``history_max_pixels`` None: history frames at their own size (the official default)."""
    import torch

    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy
    from agentvln.shared.model_input import InputBudgets

    model, processor, max_new, extra = build(kind)
    if first_token:
        max_new, extra = 1, {}
    for key, value in extra.items():  # forced lengths: the policy's generate passes only max_new_tokens
        setattr(model.generation_config, key, value)
    budgets = InputBudgets(history_max_pixels=history_max_pixels, current_max_pixels=640 * 480)
    cached = TransformersPolicy.from_loaded(model, processor, "cpu", max_new_tokens=max_new, budgets=budgets)
    plain = TransformersPolicy.from_loaded(model, processor, "cpu", max_new_tokens=max_new, budgets=budgets,
                                           vision_cache_frames=0)
    assert cached.vision is not None
    previous, current = decisions(9)[7:]
    assert len(current.images) == 9
    wall: dict[str, list[float]] = {c: [] for c in CASES}
    cpu: dict[str, list[float]] = {c: [] for c in CASES}  # process CPU time: steadier on a shared machine
    calls: dict[str, list[dict[str, Any]]] = {c: [] for c in CASES}
    outputs: dict[str, str] = {}

    def timed(case: str, policy: TransformersPolicy) -> None:
        started, cpu_started = time.perf_counter(), time.process_time()
        outputs[case] = policy.generate(current)
        wall[case].append(time.perf_counter() - started)
        cpu[case].append(time.process_time() - cpu_started)
        calls[case].append(dict(policy.last_call))

    plain.generate(current)  # warm-up (allocator, kernels), untimed
    for _ in range(reps):
        timed("off", plain)
        cached.vision.cache.clear()
        timed("cold", cached)
        cached.vision.cache.clear()
        cached.generate(previous)  # what the previous decision leaves in the cache
        timed("steady", cached)
        timed("warm", cached)
    assert len(set(outputs.values())) == 1, outputs  # the cache never changes the output
    vit = sum(p.numel() for p in model.model.visual.parameters())
    result: dict[str, Any] = {
        "model": kind, "threads": torch.get_num_threads(), "vit_params": vit,
        "llm_params": sum(p.numel() for p in model.parameters()) - vit,
        "visual_tokens": int((cached.model_inputs(current)["input_ids"] == model.config.image_token_id).sum()),
        "new_tokens": calls["off"][-1]["new_tokens"]}
    for case in CASES:
        result[case] = {"wall_ms": 1e3 * statistics.median(wall[case]), "cpu_ms": 1e3 * statistics.median(cpu[case]),
                        "encoded": calls[case][-1]["encoded"],
                        "prepare_ms": 1e3 * statistics.median(c["prepare_s"] for c in calls[case]),
                        "generate_ms": 1e3 * statistics.median(c["generate_s"] for c in calls[case])}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", choices=("tiny", "wide", "both"), default="both")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--history-max-pixels", type=int, default=128 * 28 * 28,
                        help="a history frame's pixel budget (0: its own size, the official default)")
    args = parser.parse_args()
    import logging
    import os

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)

    logging.disable(logging.INFO)  # the policy's per-call log line
    runs = {"tiny": [("tiny", False), ("tiny", True)], "wide": [("wide", False)]}
    for kind, first_token in [r for k in (("tiny", "wide") if args.model == "both" else (args.model,)) for r in runs[k]]:
        r = run(kind, args.reps, first_token, args.history_max_pixels or None)
        print(f"\n{kind}{' (first token only)' if first_token else ''}: ViT {r['vit_params'] / 1e6:.1f} M + LLM "
              f"{r['llm_params'] / 1e6:.1f} M parameters, {r['visual_tokens']} visual tokens, {r['new_tokens']} new "
              f"tokens, {r['threads']} threads, history frames at {args.history_max_pixels or 'their own'} pixels, median "
              f"of {args.reps}; load average {os.getloadavg()[0]:.1f}")
        print(f"{'case':8} {'encoded':>7} {'wall ms':>9} {'prepare':>9} {'generate':>9} {'cpu ms':>9}  "
              "off / case (wall, cpu)")
        for case in CASES:
            c = r[case]
            print(f"{case:8} {c['encoded']:>7} {c['wall_ms']:>9.1f} {c['prepare_ms']:>9.1f} {c['generate_ms']:>9.1f}"
                  f" {c['cpu_ms']:>9.1f}  {r['off']['wall_ms'] / c['wall_ms']:.2f}x, "
                  f"{r['off']['cpu_ms'] / c['cpu_ms']:.2f}x")


if __name__ == "__main__":
    main()

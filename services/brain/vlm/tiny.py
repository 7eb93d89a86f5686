"""A tiny, randomly initialised Qwen2.5-VL of the real architecture, built offline.

No weights can be downloaded on these machines, so the transformers backend (and later the trainer)
is exercised on this model: the real classes, a Qwen-style byte-level BPE tokenizer trained here in
a second, a Qwen2.5-style chat template and an image processor built from arguments
(training/README.md). ``build_tiny_qwen(folder)`` writes a folder that loads exactly like a
real checkpoint; ``build_tiny_qwen3_vl(folder)`` the same for Qwen3-VL (patch 16, deepstack features),
which the vision-feature cache is tested on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
           "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>",
           "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>"]

CHAT_TEMPLATE = (
    "{%- if tools %}{{- '<|im_start|>system\\n' }}"
    "{%- if messages[0]['role'] == 'system' %}{{- messages[0]['content'] + '\\n\\n' }}"
    "{%- else %}{{- 'You are a helpful assistant.\\n\\n' }}{%- endif %}"
    "{{- '# Tools\\n\\nYou may call one or more functions to assist with the user query.\\n\\n<tools>' }}"
    "{%- for tool in tools %}{{- '\\n' }}{{- tool | tojson }}{%- endfor %}"
    "{{- '\\n</tools>\\n\\nFor each function call, return a json object with function name and arguments within "
    "<tool_call></tool_call> XML tags.<|im_end|>\\n' }}"
    "{%- elif messages[0]['role'] != 'system' %}{{- '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}"
    "{%- endif %}"
    "{%- for message in messages %}"
    "{%- if message['role'] == 'system' %}{%- if not tools %}{{- '<|im_start|>system\\n' + message['content'] + "
    "'<|im_end|>\\n' }}{%- endif %}"
    "{%- else %}{{- '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['content'] is string %}{{- message['content'] }}"
    "{%- else %}{%- for part in message['content'] %}"
    "{%- if part['type'] == 'image' %}{{- '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif part['type'] == 'text' %}{{- part['text'] }}{%- endif %}"
    "{%- endfor %}{%- endif %}{{- '<|im_end|>\\n' }}{%- endif %}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}{%- endif %}"
)


def _corpus() -> list[str]:
    words = ["STOP", "<frontiers_coord>", "<target>", "<action>", "FORWARD", "TURN_LEFT", "TURN_RIGHT", "navigate",
             "candidate", "pixel", "move", "measure", "done", "You are an autonomous navigation assistant.",
             "Your task is to walk past the blue sofa and stop at the fridge.", "Where should you go next?",
             "These are your historical observations:", "Now observe:", "Current view:", "the kitchen bedroom"]
    lines = []
    for i in range(400):
        u, v = (i * 37) % 640, (i * 53) % 480
        lines.append(f"<frontiers_coord> ({u}, {v})")
        lines.append(f"<target> ({v}, {u})")
        lines.append(f'{{"name": "planner__navigate", "arguments": {{"candidate": {i % 5}}}}}')
        lines.append(" ".join(words[i % len(words):] + words[:i % len(words)]))
    return lines


def build_tokenizer(corpus: Sequence[str] = (), vocab_size: int = 500):  # noqa: ANN201 - optional imports
    """A byte-level BPE trained on the built-in lines plus ``corpus`` (e.g. a dataset's prompts: a larger
    vocabulary learnt on them makes each prompt far fewer tokens, hence cheaper to train on)."""
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX

    bpe = Tokenizer(models.BPE())
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  special_tokens=SPECIAL[:1])
    bpe.train_from_iterator([*_corpus(), *corpus], trainer)
    state = bpe.model.__getstate__() if hasattr(bpe.model, "__getstate__") else None
    import json

    model_json = json.loads(bpe.to_str())["model"]
    vocab = model_json["vocab"]
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in model_json["merges"]]
    _ = state
    tokenizer = Qwen2Tokenizer(vocab=vocab, merges=merges, unk_token=None, bos_token=None,
                               eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tokenizer.add_special_tokens({"additional_special_tokens": SPECIAL[1:]})
    tokenizer.add_tokens(["<tool_call>", "</tool_call>"])
    tokenizer.chat_template = CHAT_TEMPLATE
    return tokenizer


def _tokens(corpus: Sequence[str] = (), vocab_size: int = 500) -> tuple[Any, dict[str, int], int]:
    """The tokenizer, its special tokens' ids, and the vocabulary size padded to a multiple of 64."""
    tokenizer = build_tokenizer(corpus, vocab_size)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL}
    return tokenizer, ids, ((len(tokenizer) + 63) // 64) * 64


def _write(folder: Path, model_class: Any, config: Any, image_processor: Any, tokenizer: Any,
           ids: dict[str, int], seed: int) -> Path:
    """A seeded random model of ``model_class`` with its processor and tokenizer, saved as one folder."""
    import torch

    from agentvln.services.brain.vlm.loader import ImageOnlyQwen2_5_VLProcessor

    torch.manual_seed(seed)
    model = model_class(config).eval()
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    processor = ImageOnlyQwen2_5_VLProcessor(image_processor=image_processor, tokenizer=tokenizer,
                                             chat_template=CHAT_TEMPLATE)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder


def _mrope_section(half: int) -> list[int]:
    """Qwen2.5-VL's split of a head's rotary half into temporal, height and width parts (16 -> 4, 6, 6)."""
    t = half // 4
    h = (half - t) // 2
    return [t, h, half - t - h]


def build_tiny_qwen(folder: Path, seed: int = 0, hidden_size: int = 128, layers: int = 2,
                    min_pixels: int = 56 * 56, max_pixels: int = 128 * 28 * 28, corpus: Sequence[str] = (),
                    vocab_size: int = 500) -> Path:
    """Write a tiny Qwen2.5-VL checkpoint folder (model, tokenizer, processor, chat template).

    ``hidden_size`` and ``layers`` size the language model; ``min_pixels``/``max_pixels`` are the image
    processor's bounds, saved with the checkpoint, so training and the brain resize frames alike (a
    smaller ``max_pixels`` is fewer visual tokens per frame: what lets an overfit run fit minutes);
    ``corpus`` and ``vocab_size`` train the tokenizer on more text (``build_tokenizer``).
    """
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    tokenizer, ids, vocab = _tokens(corpus, vocab_size)
    config = Qwen2_5_VLConfig(
        text_config={"hidden_size": hidden_size, "num_hidden_layers": layers, "num_attention_heads": 4,
                     "num_key_value_heads": 2, "intermediate_size": 2 * hidden_size, "vocab_size": vocab,
                     "max_position_embeddings": 8192,
                     "rope_parameters": {"rope_type": "default", "rope_theta": 1e6,
                                         "mrope_section": _mrope_section(hidden_size // 4 // 2)},
                     "tie_word_embeddings": True, "bos_token_id": ids["<|endoftext|>"],
                     "eos_token_id": ids["<|im_end|>"], "pad_token_id": ids["<|endoftext|>"]},
        vision_config={"depth": 2, "hidden_size": 64, "num_heads": 2, "intermediate_size": 128, "patch_size": 14,
                       "spatial_merge_size": 2, "temporal_patch_size": 2, "window_size": 112,
                       "fullatt_block_indexes": [1], "out_hidden_size": hidden_size},
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )
    image_processor = Qwen2VLImageProcessorPil(min_pixels=min_pixels, max_pixels=max_pixels)
    return _write(folder, Qwen2_5_VLForConditionalGeneration, config, image_processor, tokenizer, ids, seed)


def build_tiny_qwen3_vl(folder: Path, seed: int = 0) -> Path:
    """Write a tiny Qwen3-VL checkpoint folder: Qwen3-VL's vision tower (patch 16, learned position
    embeddings, deepstack features into the first text layers) and text model, with the same tokenizer,
    template and an image-only processor at Qwen3-VL's patch size."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    tokenizer, ids, vocab = _tokens()
    config = Qwen3VLConfig(
        text_config={"hidden_size": 128, "num_hidden_layers": 3, "num_attention_heads": 4, "num_key_value_heads": 2,
                     "head_dim": 32, "intermediate_size": 256, "vocab_size": vocab, "max_position_embeddings": 8192,
                     "rope_parameters": {"rope_type": "default", "rope_theta": 5e6, "mrope_section": [6, 5, 5],
                                         "mrope_interleaved": True},
                     "bos_token_id": ids["<|endoftext|>"], "eos_token_id": ids["<|im_end|>"],
                     "pad_token_id": ids["<|endoftext|>"]},
        vision_config={"depth": 3, "hidden_size": 64, "num_heads": 2, "intermediate_size": 128, "patch_size": 16,
                       "spatial_merge_size": 2, "temporal_patch_size": 2, "out_hidden_size": 128,
                       "num_position_embeddings": 64, "deepstack_visual_indexes": [0, 1]},
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )
    image_processor = Qwen2VLImageProcessorPil(patch_size=16, merge_size=2, temporal_patch_size=2, min_pixels=64 * 64,
                                               max_pixels=128 * 32 * 32, image_mean=[0.5] * 3, image_std=[0.5] * 3)
    return _write(folder, Qwen3VLForConditionalGeneration, config, image_processor, tokenizer, ids, seed)

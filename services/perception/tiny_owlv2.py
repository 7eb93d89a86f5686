"""A tiny, randomly initialised OWLv2 of the real architecture, built offline.

No detector weights can be downloaded on these machines, so the ``owlv2`` detector is tested on this
model: the real ``Owlv2ForObjectDetection`` with small sizes, a CLIP byte-level BPE tokenizer trained
here in well under a second on the category vocabulary, and the PIL image processor (torchvision does
not work beside the pinned CPU torch). ``build_tiny_owlv2(folder)`` writes a folder that loads the way
a downloaded ``google/owlv2-base-patch16-ensemble`` does (``hub_layout=True``: the hub's file names,
``preprocessor_config.json``, instead of transformers 5's ``processor_config.json``).

Its detections are meaningless: it checks loading, shapes and the pipeline, never accuracy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from agentvln.shared.contracts.vocabulary import COLOUR_WORDS, OBJECT_WORDS

CLIP_SPLIT = r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
"""CLIP's pre-tokenizer pattern (as ``CLIPTokenizer`` builds it)."""

IMAGE_SIZE = 128  # the real base model: 960; 128 / patch 16 = 8 x 8 = 64 boxes
TEXT_POSITIONS = 16  # as the real model: a query is at most 16 tokens, start and end included


def _corpus() -> list[str]:
    words = [w for names in OBJECT_WORDS.values() for w in names] + list(COLOUR_WORDS)
    return [f"a photo of a {w}" for w in words] + [" ".join(words[i:] + words[:i]) for i in range(len(words))]


def build_clip_tokenizer() -> Any:
    """A CLIP tokenizer (lower-cased byte-level BPE, ``</w>`` word ends) trained on the vocabulary.

    The start and end tokens take the two highest ids, as in CLIP's own vocabulary (49406, 49407):
    OWLv2 treats a query whose first id is 0 as padding and masks it, and CLIP's text model pools the
    end token's position.
    """
    from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers, trainers
    from transformers import CLIPTokenizer

    bpe = Tokenizer(models.BPE(end_of_word_suffix="</w>"))
    bpe.normalizer = normalizers.Sequence([normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "),
                                           normalizers.Lowercase()])
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(CLIP_SPLIT), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False)])
    trainer = trainers.BpeTrainer(vocab_size=600, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  end_of_word_suffix="</w>", show_progress=False)
    bpe.train_from_iterator(_corpus(), trainer)
    model = json.loads(bpe.to_str())["model"]
    vocab: dict[str, int] = model["vocab"]
    vocab["<|startoftext|>"], vocab["<|endoftext|>"] = len(vocab), len(vocab) + 1
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in model["merges"]]
    tokenizer = CLIPTokenizer(vocab=vocab, merges=merges, pad_token="!")  # the real one pads with "!" (id 0)
    tokenizer.model_max_length = TEXT_POSITIONS
    return tokenizer


def build_tiny_owlv2(folder: Path, seed: int = 0, hub_layout: bool = False) -> Path:
    """Write a tiny OWLv2 checkpoint folder (model, CLIP tokenizer, image processor); return it.

    Two heads are scaled down, so the random model's outputs have the range a trained one's do: the box
    head's last layer, so that each box starts near its patch's anchor (the box bias OWLv2 adds) -
    unscaled random weights saturate the sigmoid and every box collapses to a corner of the image; and
    the class head's logit shift and scale, so scores spread over about 0.3-0.7 (the cosine similarity
    through a sigmoid) instead of all being 0 or 1, and a score threshold has something to cut.
    """
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2Processor
    from transformers.models.owlv2.image_processing_pil_owlv2 import Owlv2ImageProcessorPil

    tokenizer = build_clip_tokenizer()
    config = Owlv2Config(
        text_config={"vocab_size": len(tokenizer), "hidden_size": 32, "intermediate_size": 64,
                     "num_hidden_layers": 2, "num_attention_heads": 2, "max_position_embeddings": TEXT_POSITIONS,
                     "bos_token_id": tokenizer.bos_token_id, "eos_token_id": tokenizer.eos_token_id,
                     "pad_token_id": tokenizer.pad_token_id},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2,
                       "image_size": IMAGE_SIZE, "patch_size": 16},
        projection_dim=32)
    torch.manual_seed(seed)
    model = Owlv2ForObjectDetection(config).eval()
    with torch.no_grad():
        for layer in (model.box_head.dense2, model.class_head.logit_shift, model.class_head.logit_scale):
            layer.weight.mul_(1e-3)  # the image features are large (no trained layer norms): 1e-2 still scatters boxes
            layer.bias.zero_()
    processor = Owlv2Processor(image_processor=Owlv2ImageProcessorPil(size={"height": IMAGE_SIZE, "width": IMAGE_SIZE}),
                               tokenizer=tokenizer)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    if hub_layout:
        _as_hub_layout(folder)
    return folder


def _as_hub_layout(folder: Path) -> None:
    """Rewrite the processor's files the way the hub's OWLv2 folders hold them (``preprocessor_config.json``)."""
    combined = folder / "processor_config.json"
    image = json.loads(combined.read_text())["image_processor"] | {"processor_class": "Owlv2Processor"}
    (folder / "preprocessor_config.json").write_text(json.dumps(image, indent=2))
    combined.unlink()

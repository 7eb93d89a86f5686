"""Serve a local checkpoint with transformers' OpenAI-compatible server, for the brain's ``openai`` backend.

    python -m agentvln.services.brain.vlm.serve models/agentvln-tiny --host 127.0.0.1 --port 8000 --device cpu

is ``transformers serve models/agentvln-tiny ...`` (same options, ``transformers serve --help``) after
one registration. Without torchvision (this project's CPU stack), ``AutoProcessor`` cannot build
Qwen2.5-VL's processor (its video processor needs torchvision) and quietly returns the bare
tokenizer; the server then takes the model for a text-only LLM and drops every image part of every
request, answering from the text alone. Registering the image-only processor that the brain and
the trainer load (``vlm/loader.py``) for the Qwen2.5-VL config makes the server load that instead,
so it sees the frames. The server needs the ``openai`` package (its request and response types):
the ``[serve]`` extra.
"""

from __future__ import annotations

import sys


def register_image_only_processor() -> None:
    """Make ``AutoProcessor`` resolve the checkpoints' ``ImageOnlyQwen2_5_VLProcessor`` (and Qwen2.5-VL's config)."""
    from transformers import AutoProcessor, Qwen2_5_VLConfig

    from agentvln.services.brain.vlm.loader import ImageOnlyQwen2_5_VLProcessor

    AutoProcessor.register(Qwen2_5_VLConfig, ImageOnlyQwen2_5_VLProcessor, exist_ok=True)


def main(argv: list[str] | None = None) -> int:
    """``transformers serve`` with ``argv`` (the checkpoint folder and the server's options)."""
    from transformers.cli.transformers import main as transformers_main

    register_image_only_processor()
    sys.argv = ["transformers", "serve", *(sys.argv[1:] if argv is None else argv)]
    return int(transformers_main() or 0)


if __name__ == "__main__":
    sys.exit(main())

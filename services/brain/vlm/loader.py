"""Loading a Qwen2.5-VL (or Qwen3-VL) checkpoint from a local folder - never from a hub.

PyPI's torchvision does not work beside the CPU torch these machines use, and without it the stock
processor cannot be built (its video processor needs torchvision): ``AutoProcessor`` is used when torchvision
works (GPU boxes), an image-only processor subclass otherwise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from transformers import Qwen2_5_VLProcessor


class ImageOnlyQwen2_5_VLProcessor(Qwen2_5_VLProcessor):  # noqa: N801 - transformers' naming
    """Qwen2.5-VL's processor without the video processor (which needs torchvision)."""

    def __init__(self, image_processor: Any = None, tokenizer: Any = None, chat_template: str | None = None,
                 **kwargs: Any) -> None:
        super().__init__(image_processor=image_processor, tokenizer=tokenizer, video_processor=None,
                         chat_template=chat_template, **kwargs)


def load_processor(folder: Path) -> Any:
    from transformers.utils import is_torchvision_available

    if is_torchvision_available():
        from transformers import AutoProcessor

        return AutoProcessor.from_pretrained(folder, local_files_only=True)
    return ImageOnlyQwen2_5_VLProcessor.from_pretrained(folder, local_files_only=True)


def load_model(folder: Path, device: str = "auto") -> tuple[Any, str]:
    """The model in bf16 on a GPU when there is one, fp32 on the CPU otherwise."""
    import torch
    from transformers import AutoModelForImageTextToText

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dtype = torch.bfloat16 if device.startswith("cuda") else torch.float32
    model = AutoModelForImageTextToText.from_pretrained(folder, local_files_only=True, dtype=dtype)
    return model.to(device).eval(), device

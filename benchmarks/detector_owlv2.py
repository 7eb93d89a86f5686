"""Cost of one owlv2 ``detect`` on the CPU: the tiny random model the tests use, and (``--full``) a random
model of the real OWLv2-base-patch16 architecture (960 x 960 input; random weights, the same compute).

    .venv/bin/python benchmarks/detector_owlv2.py [--full] [--frames 12]

On simulator frames (640x480) along a walk in ``apt1-000005``: the detector's ``detect`` with the
23-category vocabulary as queries (``detect`` with no labels) and with one label (``measure`` by
label), wall time and this process's CPU time (all threads), split into the processor (resize, pad,
normalise, tokenise), the model's forward, and the rest (scores, NMS, depth masks, measuring); the
splits are wall time, so on a busy machine only the CPU-time column means much. Random weights: the
number of boxes kept differs from a trained model's, which changes only the last part.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.perception.openvocab import OwlV2Detector  # noqa: E402
from agentvln.services.perception.tiny_owlv2 import build_clip_tokenizer, build_tiny_owlv2  # noqa: E402
from agentvln.services.sim.world import SimWorld  # noqa: E402


def frames(n: int) -> list:
    world = SimWorld()
    world.load("apt1-000005")
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        out.append(world.observe())
        world.act("forward", 0.25) if rng.random() < 0.5 else world.act("turn", math.radians(30))
    world.close()
    return out


def build_full(folder: Path) -> Path:
    """A random OWLv2 with the sizes of google/owlv2-base-patch16-ensemble (its config.json), saved as a folder."""
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2Processor
    from transformers.models.owlv2.image_processing_pil_owlv2 import Owlv2ImageProcessorPil

    tokenizer = build_clip_tokenizer()
    config = Owlv2Config(
        text_config={"vocab_size": 49408, "hidden_size": 512, "intermediate_size": 2048, "num_hidden_layers": 12,
                     "num_attention_heads": 8, "max_position_embeddings": 16, "bos_token_id": tokenizer.bos_token_id,
                     "eos_token_id": tokenizer.eos_token_id, "pad_token_id": tokenizer.pad_token_id},
        vision_config={"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12, "num_attention_heads": 12,
                       "image_size": 960, "patch_size": 16},
        projection_dim=512)
    torch.manual_seed(0)
    Owlv2ForObjectDetection(config).eval().save_pretrained(folder)
    Owlv2Processor(image_processor=Owlv2ImageProcessorPil(size={"height": 960, "width": 960}),
                   tokenizer=tokenizer).save_pretrained(folder)
    return folder


def timed(detector: OwlV2Detector, frame, labels: list[str] | None) -> dict[str, float]:
    """One detect, with the processor and the forward timed inside it (wrapped, not re-implemented)."""
    spans: dict[str, float] = {}
    processor, model = detector.processor, detector.model

    def proc(*a, **k):
        t = time.perf_counter()
        out = processor(*a, **k)
        spans["processor"] = time.perf_counter() - t
        return out

    def fwd(*a, **k):
        t = time.perf_counter()
        out = model(*a, **k)
        spans["forward"] = time.perf_counter() - t
        return out

    detector.processor, detector.model = proc, fwd  # type: ignore[assignment]
    detector.processor.tokenizer = processor.tokenizer  # type: ignore[attr-defined]
    detector.model.dtype = model.dtype  # type: ignore[attr-defined]
    try:
        wall, cpu = time.perf_counter(), time.process_time()
        found = detector.detect(frame, None, labels)
        spans["wall"], spans["cpu"] = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        detector.processor, detector.model = processor, model
    spans["rest"] = spans["wall"] - spans["processor"] - spans["forward"]
    spans["objects"] = len(found)
    return spans


def report(name: str, detector: OwlV2Detector, views: list, labels: list[str] | None) -> None:
    timed(detector, views[0], labels)  # warm-up
    runs = [timed(detector, f, labels) for f in views]
    med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    print(f"| {name} | {len(views)} | {med['wall'] * 1e3:.0f} ms | {med['cpu'] * 1e3:.0f} ms | "
          f"{med['processor'] * 1e3:.0f} ms | {med['forward'] * 1e3:.0f} ms | {med['rest'] * 1e3:.0f} ms | "
          f"{med['objects']:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="also the real base architecture (slow on a CPU)")
    parser.add_argument("--frames", type=int, default=12)
    args = parser.parse_args()
    import torch

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), load average {os.getloadavg()[0]:.1f}")
    views = frames(args.frames)
    print("| model | frames | wall | CPU time | processor | forward | rest | objects |\n|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tiny = OwlV2Detector(build_tiny_owlv2(Path(tmp) / "tiny"), device="cpu")
        report("tiny, 23 categories", tiny, views, None)
        report("tiny, one label", tiny, views, ["sofa"])
        if args.full:
            full = OwlV2Detector(build_full(Path(tmp) / "full"), device="cpu")
            few = views[:3]
            report("base architecture, 23 categories", full, few, None)
            report("base architecture, one label", full, few, ["sofa"])


if __name__ == "__main__":
    main()

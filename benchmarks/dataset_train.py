"""Dataset build rate and size, and the tiny model's training step time.

    .venv/bin/python benchmarks/dataset_train.py [--scenes 4] [--per-scene 5] [--steps 20]

Builds AgentVLN-Instruct from train-split expert rollouts (1 worker and 2 workers), reports
samples per minute and bytes per 1,000 samples (JSON + LMDB), exports it (history 8), and times
training steps of the tiny random Qwen2.5-VL (the real architecture) with effective batch 4.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.dataset.build import build  # noqa: E402
from agentvln.dataset.schema import GenerationConfig, samples  # noqa: E402
from agentvln.services.sim.episodes import generate_split  # noqa: E402


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--per-scene", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="agentvln-bench-dataset-"))
    episodes = [e for _, es in generate_split("train", args.scenes, args.per_scene) for e in es]
    config = GenerationConfig(perturbation_rate=0.05)
    rates = {}
    for workers in (1, 2):
        out = tmp / f"w{workers}"
        started = time.perf_counter()
        data = build(out, episodes, config, workers=workers)
        wall = time.perf_counter() - started
        n = sum(len(samples(t)) for t in data["tasks"])
        steps = sum(t["total_steps"] for t in data["tasks"])
        rates[workers] = n / wall * 60
        size = folder_bytes(out) - (out / "exploration_data.json.gz").stat().st_size - (out / "tasks.jsonl").stat().st_size
        print(f"build, {workers} worker(s): {len(episodes)} episodes, {steps} steps, {n} samples in {wall:.1f} s = "
              f"{rates[workers]:.0f} samples/min; {size / n * 1000 / 2**20:.1f} MiB per 1,000 samples "
              f"(JSON {(out / 'exploration_data.json').stat().st_size / n * 1000 / 2**20:.2f} MiB, frames the rest); "
              f"success {sum(t['success'] for t in data['tasks'])}/{len(data['tasks'])}")
    print(f"2 workers / 1 worker: x{rates[2] / rates[1]:.2f} ({os.cpu_count()} cores)")

    from agentvln.dataset.export import export
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen
    from agentvln.training.train import TrainConfig, train

    import json

    chat = tmp / "chat"
    chat.mkdir()
    with (chat / "train.jsonl").open("w") as fh:
        for record in export(tmp / "w1", data, chat, history=8):
            fh.write(json.dumps(record) + "\n")
    tiny = build_tiny_qwen(tmp / "tiny")
    times: list[float] = []
    last = [time.perf_counter()]

    def on_step(step: int, total: int, loss: float) -> None:
        now = time.perf_counter()
        times.append(now - last[0])
        last[0] = now

    result = train(TrainConfig(model=tiny, data=chat, out=tmp / "ckpt", lr=2e-3, batch_size=4, max_steps=args.steps,
                               save_every=10_000, history_max_pixels=128 * 28 * 28), on_step)  # as documented
    times.sort()
    print(f"tiny Qwen2.5-VL training (fp32 CPU, 8 history frames at 128x28x28 px + current 640x480, effective "
          f"batch 4): median {times[len(times) // 2]:.2f} s per optimizer step ({times[len(times) // 2] / 4:.2f} s "
          f"per sample); loss {result['losses'][0]:.2f} -> {result['losses'][-1]:.2f} over {args.steps} steps")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")


if __name__ == "__main__":
    main()

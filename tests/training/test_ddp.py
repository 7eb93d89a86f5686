"""Data parallelism for real: `accelerate launch` with 2 CPU processes (gloo) on a tiny random
Qwen2.5-VL, killed after a saved state and resumed, against the same run in one process."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

from agentvln.training.sampling import SamplePlan  # noqa: E402
from agentvln.training.train import TrainConfig  # noqa: E402
from tests.support import REPO  # noqa: E402
from tests.training.synthetic import chat_export  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
PROBE = Path(__file__).with_name("ddp_probe.py")
N, BATCH, EPOCHS = 8, 4, 3  # 6 optimizer steps; 2 forwards per rank per step with 2 ranks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(tmp: Path, tiny: Path, chat: Path, name: str) -> Path:
    config = TrainConfig(model=tiny, data=chat, out=tmp / name, lr=2e-3, batch_size=BATCH, epochs=EPOCHS,
                         warmup_ratio=0.3, save_every=2, current_max_pixels=64 * 48, history_max_pixels=32 * 28 * 28)
    path = tmp / f"{name}.json"
    path.write_text(config.model_dump_json())
    return path


def _run(cmd: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=REPO)


def _launch_two(config: Path, logs: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """`accelerate launch --num_processes 2 --cpu` starts one process here (accelerate's simple launcher
    expects mpirun for several CPU processes); torchrun-style launching with ACCELERATE_USE_CPU gives gloo."""
    accelerate = Path(sys.executable).with_name("accelerate")
    return _run([str(accelerate), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
                 "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(_free_port()),
                 str(PROBE), str(config), str(logs), *extra], env={"ACCELERATE_USE_CPU": "1"})


def _log(path: Path) -> list[str]:
    return [json.loads(line)["id"] for line in path.read_text().splitlines()]


def test_two_processes_shard_the_batches_and_follow_the_single_process_run(tmp_path: Path) -> None:
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    tiny = build_tiny_qwen(tmp_path / "qwen")
    chat = chat_export(tmp_path / "chat", N)
    single = _run([sys.executable, str(PROBE), str(_config(tmp_path, tiny, chat, "single")), str(tmp_path / "log1")])
    assert single.returncode == 0, single.stderr[-3000:]
    ddp = _config(tmp_path, tiny, chat, "ddp")
    killed = _launch_two(ddp, tmp_path / "log2", "2")  # every rank exits once step 2's state is saved
    assert killed.returncode != 0 and (tmp_path / "ddp" / "trainer-state" / "progress.json").exists(), \
        killed.stderr[-3000:]
    resumed = _launch_two(ddp, tmp_path / "log2")
    assert resumed.returncode == 0, resumed.stderr[-3000:]

    one = json.loads((tmp_path / "single" / "trainer-state" / "progress.json").read_text())
    two = json.loads((tmp_path / "ddp" / "trainer-state" / "progress.json").read_text())
    total = SamplePlan(n_nav=N, batch_size=BATCH).total_steps(EPOCHS)
    assert total == 6 and one["step"] == two["step"] == total
    # one scheduler step per optimizer step: warmup 2 steps, then the cosine down to its end, not past it
    assert two["lrs"] == one["lrs"] and one["lrs"][:3] == [0.0, 1e-3, 2e-3] and one["lrs"][-1] < 0.5e-3
    # gradients averaged over the global batch: the same losses as one process (fp32 reduction order aside)
    assert two["losses"] == pytest.approx(one["losses"], rel=1e-4)

    ranks = [_log(tmp_path / "log2" / f"rank{r}.jsonl") for r in range(2)]
    per_rank = BATCH // 2
    assert [len(r) for r in ranks] == [total * per_rank] * 2  # the resume repeated no step's samples
    steps = [[r[s * per_rank:(s + 1) * per_rank] for r in ranks] for s in range(total)]
    assert all(not set(a) & set(b) for a, b in steps)  # disjoint within each step
    reference = _log(tmp_path / "log1" / "rank0.jsonl")
    for s, (a, b) in enumerate(steps):  # the same global batch as the single process's step s
        assert sorted(a + b) == sorted(reference[s * BATCH:(s + 1) * BATCH])
    for e in range(EPOCHS):  # each epoch covered exactly once
        ids = [i for s in steps[2 * e:2 * e + 2] for r in s for i in r]
        assert sorted(ids) == sorted(f"nav{i}" for i in range(N))

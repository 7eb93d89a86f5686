"""Training sees what the brain sees: train episodes replayed through the real services (sim, perception
with the privileged truth map, planner, brain) with the expert's actions, one decision per saved step,
while the brain records each decision's ``ModelInput``; the same episodes exported for training. Every
exported sample's processor tensors (``input_ids``, ``image_grid_thw``, ``pixel_values``), built by
the trainer, are those the transformers backend builds from the brain's recording.

The budgets are not the defaults (history frames at 64*28*28 pixels): saved in the checkpoint as
``agentvln train`` saves them, and read back by the backend from that folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zenoh

pytest.importorskip("torch")

from agentvln.dataset.schema import ACTIONS, samples  # noqa: E402
from agentvln.shared.model_input import TRAINING_FILE, InputBudgets, ModelInput, read_frame  # noqa: E402
from agentvln.shared.skills import SkillClient  # noqa: E402
from tests.conftest import Network, start_service  # noqa: E402
from tests.support import run_cli, wait_task  # noqa: E402

pytestmark = pytest.mark.timeout(900)  # two dataset rollouts, a few hundred decisions and processor calls, 2 cores
BUDGETS = InputBudgets(history_max_pixels=64 * 28 * 28)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from agentvln.services.sim.episodes import generate_split, save_episodes

    root = tmp_path_factory.mktemp("parity")
    episodes = [e for _, es in generate_split("train", 1, 2) for e in es]
    save_episodes(root / "episodes.json.gz", episodes)
    done = run_cli("dataset", "build", "--episodes", str(root / "episodes.json.gz"), "--out", str(root / "instruct"),
                   "--perturb", "0", timeout=300)
    assert done.returncode == 0, done.stderr
    done = run_cli("dataset", "export", str(root / "instruct"), "--out", str(root / "chat"))
    assert done.returncode == 0, done.stderr
    data = json.loads((root / "instruct" / "exploration_data.json").read_text())
    records = [json.loads(line) for line in (root / "chat" / "train.jsonl").read_text().splitlines()]
    return {"root": root, "data": data, "records": records}


def _replay(task: dict) -> list[str]:
    """The expert's executed action of every saved step, one decision each, then its STOP."""
    return [f"<action> {ACTIONS[a]}" if a else "STOP" for a in task["executed_actions"]]


@pytest.fixture(scope="module")
def recorded(built: dict, network: Network, session: zenoh.Session) -> dict[str, Path]:
    """Each task's recording folder, by the dataset's task id."""
    import asyncio

    from agentvln.shared.skills import SkillClient
    from agentvln.shared.zenoh_session import open_session

    root: Path = built["root"]
    logs = root / "logs"
    logs.mkdir()
    start_service(network, session, "sim", "sim", 6, logs / "sim.log",
                  env={"AGENTVLN_SIM_EPISODES_FILE": str(root / "episodes.json.gz")})
    start_service(network, session, "perception", "perception", 5, logs / "perception.log")
    # the expert's rollout has no recovery behaviours: a replay of its actions must not add any
    start_service(network, session, "planner", "planner", 3, logs / "planner.log",
                  env={"AGENTVLN_PLANNER_RECOVERY_ENABLED": "false"})
    start_service(network, session, "brain", "brain", 4, logs / "brain.log",
                  env={"AGENTVLN_BRAIN_BACKEND": "replay", "AGENTVLN_BRAIN_RECORD_INPUTS": str(root / "recorded"),
                       "AGENTVLN_BRAIN_MAX_DECISIONS": "2000"})

    async def run() -> dict[str, Path]:
        s = open_session(network.settings())
        client = SkillClient(s, network.keys)
        found = {}
        try:
            for task in built["data"]["tasks"]:  # in the export's order: the conjunction draws continue across tasks
                await client.call("sim/reset", {"episode_id": int(task["task_id"])}, timeout=120)
                submitted = await client.call("brain/submit", {
                    "instruction": task["instruction"], "episode_id": task["task_id"],
                    "options": {"replay": _replay(task), "map_source": "truth", "max_steps": task["total_steps"] + 5}},
                    timeout=10)
                done = await wait_task(client, submitted["task_id"], timeout=600)
                assert done["reason"] == "stop" and done["decisions"] == task["total_steps"], done
                found[task["task_id"]] = root / "recorded" / submitted["task_id"]
        finally:
            s.close()
        return found

    return asyncio.run(run())


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model folder with the training budgets saved the way ``agentvln train`` saves them."""
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen
    from agentvln.training.train import TrainConfig, budgets_of

    folder = build_tiny_qwen(tmp_path_factory.mktemp("tiny") / "qwen")
    config = TrainConfig(model=folder, data=folder, out=folder, history_max_pixels=BUDGETS.history_max_pixels)
    assert budgets_of(config) == BUDGETS
    (folder / TRAINING_FILE).write_text(config.model_dump_json())
    return folder


def test_replayed_decisions_get_the_exported_samples_inputs(built: dict, recorded: dict[str, Path],
                                                             checkpoint: Path) -> None:
    import torch

    from agentvln.services.brain.backends.base import DecisionInput
    from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy
    from agentvln.training.train import encode, model_messages

    policy = TransformersPolicy(checkpoint, device="cpu", vision_cache_frames=0)
    assert policy.input_budgets == BUDGETS  # read back from the checkpoint folder
    chat: Path = built["root"] / "chat"
    by_id = {r["id"]: r for r in built["records"]}
    compared = 0
    for task in built["data"]["tasks"]:
        folder = recorded[task["task_id"]]
        for sample in samples(task):
            record = by_id[f"{task['scene_id']}/{task['task_id']}/{sample['step']}"]
            exported = ModelInput.model_validate(record["model_input"])
            seen = ModelInput.model_validate_json((folder / f"decision_{sample['step']:04d}.json").read_text())
            # the recorded quantities: the instruction verbatim, int-truncated candidates, the same prompt
            assert (seen.instruction, seen.candidates, seen.prompt) == (
                exported.instruction, exported.candidates, exported.prompt), record["id"]
            frames = [read_frame(folder / ref) for ref in seen.frames]
            assert len(frames) == len(exported.frames)
            for mine, theirs in zip(frames, exported.frames, strict=True):
                assert np.array_equal(mine, read_frame(chat / theirs)), (record["id"], theirs)
            brain = policy.model_inputs(DecisionInput(
                instruction=seen.instruction, prompt=seen.prompt, images=frames, frame=None,  # type: ignore[arg-type]
                candidates=[], decision=sample["step"], client=None))  # type: ignore[arg-type]
            trainer = encode(policy.processor, model_messages(record, chat, BUDGETS), BUDGETS)
            n = brain["input_ids"].shape[1]
            assert torch.equal(brain["input_ids"], trainer["input_ids"][:, :n]), record["id"]
            assert bool((trainer["labels"][:, :n] == -100).all()) and bool((trainer["labels"][:, n:] != -100).any())
            assert torch.equal(brain["image_grid_thw"], trainer["image_grid_thw"]), record["id"]
            assert torch.equal(brain["pixel_values"], trainer["pixel_values"]), record["id"]
            compared += 1
    assert compared == len(built["records"]) >= 10


async def test_the_brain_keeps_the_instruction_verbatim(client: SkillClient, recorded: dict[str, Path]) -> None:
    """Officially the instruction goes in as given ('... the door. .' where ours once read '... the door..')."""
    task = await client.call("brain/submit", {"instruction": "Walk to the door. ", "options": {"replay": ["STOP"]}},
                             timeout=10)
    await wait_task(client, task["task_id"])
    assert (await client.call("brain/get", {"task_id": task["task_id"]}, timeout=10))["instruction"] == \
        "Walk to the door. "
    folder = next(iter(recorded.values())).parent / task["task_id"]
    inp = ModelInput.model_validate_json((folder / "decision_0000.json").read_text())
    assert "Your task is to Walk to the door. . Where" in inp.prompt

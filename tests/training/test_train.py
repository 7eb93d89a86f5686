"""Fine-tuning a tiny random Qwen2.5-VL (the real architecture, built offline) on a built dataset:
the loss falls, only language-model weights change, it resumes, and the checkpoint drives the brain."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import zenoh

pytest.importorskip("torch")

from safetensors.torch import load_file  # noqa: E402

from agentvln.shared.skills import SkillClient  # noqa: E402
from tests.conftest import Network, start_service  # noqa: E402
from tests.support import run_cli, wait_task  # noqa: E402


# pytest-timeout counts fixture setup: whichever test the shuffle puts first also pays for building the
# tiny model and the 30-step training run (minutes on a loaded 2-core machine), not only the default 120 s
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def chat(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    built = run_cli("dataset", "build", "--out", str(root / "instruct"), "--scenes", "1", "--per-scene", "2",
                    timeout=300)
    assert built.returncode == 0, built.stderr
    exported = run_cli("dataset", "export", str(root / "instruct"), "--out", str(root / "chat"), "--history", "2")
    assert exported.returncode == 0, exported.stderr
    return root / "chat"


@pytest.fixture(scope="module")
def trained(tiny: Path, chat: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ckpt") / "agentvln-tiny"
    done = run_cli("train", "--model", str(tiny), "--data", str(chat), "--out", str(out), "--lr", "2e-3",
                   "--batch-size", "2", "--max-steps", "30", "--save-every", "10", timeout=600)
    assert done.returncode == 0, done.stderr
    return out


def _weights(folder: Path) -> dict:
    return load_file(str(next(folder.glob("*.safetensors"))))


def test_the_loss_falls_and_only_the_language_model_changes(trained: Path, tiny: Path) -> None:
    losses = json.loads((trained / "trainer-state" / "progress.json").read_text())["losses"]
    assert len(losses) == 30
    assert sum(losses[-5:]) / 5 < 0.6 * sum(losses[:5]) / 5, losses
    before, after = _weights(tiny), _weights(trained)
    vision = [k for k in before if k.startswith("visual.")]  # the checkpoint layout: visual.*, model.* (the LM)
    language = [k for k in before if k.startswith("model.")]
    assert vision and language
    assert all(before[k].equal(after[k]) for k in vision)  # the encoder and the merger stay frozen
    assert sum(not before[k].equal(after[k]) for k in language) > len(language) // 2


def test_training_resumes_from_its_state(trained: Path, chat: Path, tiny: Path, tmp_path: Path) -> None:
    resumed = tmp_path / "resumed"  # a copy: the module's other tests read the 30-step run, in any order
    shutil.copytree(trained, resumed)
    done = run_cli("train", "--model", str(tiny), "--data", str(chat), "--out", str(resumed), "--lr", "2e-3",
                   "--batch-size", "2", "--max-steps", "33", timeout=300)
    assert done.returncode == 0, done.stderr
    progress = json.loads((resumed / "trainer-state" / "progress.json").read_text())
    assert progress["step"] == 33 and len(progress["losses"]) == 33


def test_bad_training_inputs_are_refused(tmp_path: Path, tiny: Path) -> None:
    (tmp_path / "train.jsonl").write_text('{"messages": []}\n')
    done = run_cli("train", "--model", str(tiny), "--data", str(tmp_path), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "not a chat record" in done.stderr
    done = run_cli("train", "--model", str(tmp_path), "--data", str(tmp_path), "--out", str(tmp_path / "o"))
    assert done.returncode == 2


async def test_the_checkpoint_drives_the_brain_through_an_episode(trained: Path, network: Network,
                                                                  session: zenoh.Session, client: SkillClient,
                                                                  tmp_path_factory: pytest.TempPathFactory) -> None:
    logs = tmp_path_factory.mktemp("stack")
    start_service(network, session, "sim", "sim", 6, logs / "sim.log")
    start_service(network, session, "perception", "perception", 5, logs / "perception.log")
    start_service(network, session, "planner", "planner", 3, logs / "planner.log")
    start_service(network, session, "brain", "brain", 5, logs / "brain.log",
                  env={"AGENTVLN_BRAIN_BACKEND": "transformers", "AGENTVLN_BRAIN_MODEL_PATH": str(trained)})
    task = await client.call("brain/submit", {"instruction": "walk to the sofa and stop",
                                              "options": {"max_steps": 6}}, timeout=10)
    done = await wait_task(client, task["task_id"], timeout=240)
    assert not (done["reason"] or "").startswith("error"), done
    assert done["decisions"] >= 1
    events = await client.call("brain/events", {"task_id": task["task_id"]}, timeout=10)
    assert events["events"][0]["data"]["backend"] == "transformers"


def test_lora_trains_adapters_and_saves_a_plain_merged_checkpoint(tiny: Path, chat: Path, tmp_path: Path) -> None:
    out = tmp_path / "lora"
    done = run_cli("train", "--model", str(tiny), "--data", str(chat), "--out", str(out), "--lr", "5e-3",
                   "--batch-size", "2", "--max-steps", "6", "--lora-rank", "4", timeout=300)
    assert done.returncode == 0, done.stderr
    before, after = _weights(tiny), _weights(out)
    assert set(after) == set(before)  # merged: no adapter tensors left, the brain loads it as is
    assert all(before[k].equal(after[k]) for k in before if k.startswith("visual."))
    changed = [k for k in before if k.startswith("model.") and not before[k].equal(after[k])]
    assert changed and all(k.endswith("proj.weight") for k in changed)  # only where the adapters were


def test_samples_are_rebuilt_from_their_model_input_and_other_records_get_the_same_budgets(tmp_path: Path) -> None:
    """An export record's turn comes from its ``model_input`` (the brain's code); another tool's chat
    record has its image files fitted to the same budgets (history frames, then the current one last)."""
    import cv2
    import numpy as np

    from agentvln.shared.model_input import InputBudgets, ModelInput
    from agentvln.training.train import model_messages

    for name in ("h.png", "c.png"):
        cv2.imwrite(str(tmp_path / name), np.full((480, 640, 3), 7, np.uint8))
    budgets = InputBudgets(history_max_pixels=64 * 28 * 28)
    inp = ModelInput(instruction="Go. ", prompt="Seen: <image>. Now: <image>.", history=["h.png"], current="c.png")
    plain = [{"role": "user", "content": [{"type": "text", "text": "Seen: "}, {"type": "image", "image": "h.png"},
                                          {"type": "text", "text": ". Now: "}, {"type": "image", "image": "c.png"},
                                          {"type": "text", "text": "."}]},
             {"role": "assistant", "content": "STOP"}]
    for record in ({"id": "a", "messages": plain, "model_input": inp.model_dump()}, {"id": "b", "messages": plain}):
        messages = model_messages(record, tmp_path, budgets)
        images = [c["image"] for c in messages[0]["content"] if c["type"] == "image"]
        assert images[0].size[0] * images[0].size[1] <= 64 * 28 * 28 and images[1].size == (640, 480)
        assert [c.get("text") for c in messages[0]["content"]] == ["Seen: ", None, ". Now: ", None, "."]
        assert messages[-1] == {"role": "assistant", "content": "STOP"}
    with pytest.raises(ValueError, match="cannot read image"):
        model_messages({"id": "c", "messages": plain, "model_input": {**inp.model_dump(), "current": "gone.png"}},
                       tmp_path, budgets)

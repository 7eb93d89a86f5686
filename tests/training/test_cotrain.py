"""Co-training on LLaVA-format QA (the paper mixes in LLaVA-Video-178K): records are checked, images
and video frames land where ``<image>`` stood, only the last answer is trained, and `agentvln train`
mixes them in at the asked fraction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from agentvln.training.cotrain import cotrain_messages, read_cotrain, video_frames  # noqa: E402
from agentvln.training.train import Data, TrainConfig, encode  # noqa: E402
from tests.support import run_cli  # noqa: E402
from tests.training.synthetic import chat_export, llava_file, video  # noqa: E402

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def llava(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return llava_file(tmp_path_factory.mktemp("llava"), 3)


def _images(messages: list[dict]) -> list[np.ndarray]:
    return [np.asarray(c["image"]) for m in messages if isinstance(m["content"], list) for c in m["content"]
            if c["type"] == "image"]


def test_an_image_sample_becomes_the_chat_with_the_image_at_its_placeholder(llava: Path) -> None:
    records = read_cotrain(llava)
    messages = cotrain_messages(records[0], llava.parent, 64 * 48, 32 * 28 * 28, 8)
    assert [m["role"] for m in messages] == ["user", "assistant", "user", "assistant"]  # multi-turn kept
    assert messages[0]["content"][0]["type"] == "image"
    assert messages[0]["content"][1] == {"type": "text", "text": "What colour dominates?"}
    assert messages[-1] == {"role": "assistant", "content": "Yes, very."}
    (image,) = _images(messages)
    assert image.shape[0] * image.shape[1] <= 64 * 48  # the budget applies


def test_a_video_enters_as_uniformly_sampled_frames(llava: Path, tmp_path: Path) -> None:
    clip = read_cotrain(llava)[-1]
    frames = _images(cotrain_messages(clip, llava.parent, 64 * 48, 64 * 48, 5))
    # frame k of the generated clip is filled with 10*k; linspace(0, 19, 5) -> 0, 5, 10, 14, 19
    assert [round(float(f.mean()) / 10) for f in frames] == [0, 5, 10, 14, 19]
    folder = tmp_path / "frames"
    folder.mkdir()
    from PIL import Image

    for k in range(6):
        Image.fromarray(np.full((8, 8, 3), 10 * k, np.uint8)).save(folder / f"{k:03d}.png")
    assert [int(f[0, 0, 0]) for f in video_frames(folder, 3)] == [0, 20, 50]  # linspace(0, 5, 3) rounded
    video(tmp_path / "short.avi", 2)
    assert len(video_frames(tmp_path / "short.avi", 8)) == 2  # never more frames than the clip has


def test_only_the_last_answer_is_trained(llava: Path, tiny: Path) -> None:
    from agentvln.services.brain.vlm.loader import load_processor

    processor = load_processor(tiny)
    encoded = encode(processor, cotrain_messages(read_cotrain(llava)[0], llava.parent, 64 * 48, 64 * 48, 8))
    labels = encoded["labels"][0]
    trained = processor.tokenizer.decode(labels[labels != -100])
    assert trained.startswith("Yes, very.") and "Grey" not in trained


@pytest.mark.parametrize(("record", "message"), [
    ({"id": 1, "conversations": [{"from": "gpt", "value": "x"}, {"from": "human", "value": "y"}]}, "starts with"),
    ({"id": 1, "conversations": [{"from": "human", "value": "a"}]}, "at least 2"),
    ({"id": 1, "conversations": [{"from": "human", "value": "a"}, {"from": "human", "value": "b"},
                                 {"from": "gpt", "value": "c"}]}, "alternate"),
    ({"id": 1, "image": "a.jpg", "video": "b.mp4",
      "conversations": [{"from": "human", "value": "a"}, {"from": "gpt", "value": "b"}]}, "both"),
])
def test_malformed_records_are_refused_with_their_number(tmp_path: Path, record: dict, message: str) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps({"conversations": [{"from": "human", "value": "q"}, {"from": "gpt", "value": "a"}]})
                    + "\n" + json.dumps(record) + "\n")
    with pytest.raises(ValueError, match=f"record 2 .*{message}|record 2 has {message}"):
        read_cotrain(path)


def test_a_missing_image_names_its_sample(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps([{"id": "gone", "image": "nope.jpg", "conversations": [
        {"from": "human", "value": "<image>\nq"}, {"from": "gpt", "value": "a"}]}]))
    with pytest.raises(ValueError, match="co-training sample gone"):
        cotrain_messages(read_cotrain(path)[0], tmp_path, 100, 100, 8)


def test_the_mix_draws_the_ratio_of_each_epoch(tmp_path: Path, llava: Path) -> None:
    chat = chat_export(tmp_path / "chat", 12)
    config = TrainConfig(model=tmp_path, data=chat, out=tmp_path / "o", cotrain_data=llava, cotrain_ratio=0.25,
                         batch_size=4)
    data = Data(config)
    plan = data.plan()
    assert plan.cotrain_per_epoch() == 4 and plan.epoch_size() == 16  # 4 / 16 = 0.25
    ids = [data.sample_id(i) for i in plan.epoch(0)]
    assert sum(i.startswith("cotrain:") for i in ids) == 4
    with pytest.raises(ValueError, match="needs --cotrain-data"):
        Data(TrainConfig(model=tmp_path, data=chat, out=tmp_path / "o", cotrain_ratio=0.5))


def test_agentvln_train_mixes_cotraining_in(tiny: Path, llava: Path, tmp_path: Path) -> None:
    chat = chat_export(tmp_path / "chat", 6)
    out = tmp_path / "ckpt"
    # 6 navigation + 2 co-training samples (0.25 of 8) per epoch, batch 4, 1 epoch: 2 steps
    done = run_cli("train", "--model", str(tiny), "--data", str(chat), "--out", str(out), "--lr", "1e-3",
                   "--batch-size", "4", "--epochs", "1", "--cotrain-data", str(llava), "--cotrain-ratio", "0.25",
                   timeout=480)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("2 steps")
    progress = json.loads((out / "trainer-state" / "progress.json").read_text())
    assert len(progress["losses"]) == 2 and all(np.isfinite(progress["losses"]))

"""``dataset/recorded.py``: a brain recording becomes chat samples; a broken recording is refused by name.

The whole path (the oracle through the services, then train and deploy) is
tests/integration/test_overfit_deploy.py; here recordings are written the way the brain writes them.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from agentvln.dataset.recorded import recorded_tasks, samples_of, successful_episodes
from agentvln.shared.model_input import ModelInput, read_frame
from agentvln.training.train import read_samples

PROMPT = "Your task is to go. These are your historical observations: <image>. Now observe: <image>."


def _recording(root: Path, task_id: str = "abc", answers: tuple[str, ...] = ("<frontiers_coord> (10, 20)", "STOP"),
               dialect: str = "agentvln") -> Path:
    folder = root / task_id
    (folder / "frames").mkdir(parents=True)
    for seq in range(len(answers) + 1):
        cv2.imwrite(str(folder / f"frames/{seq:08d}.png"), np.full((6, 8, 3), seq, np.uint8))
    for n, answer in enumerate(answers):
        inp = ModelInput(dialect=dialect, instruction="go", candidates=[(10, 20)], prompt=PROMPT,  # type: ignore[arg-type]
                         history=[f"frames/{n:08d}.png"], current=f"frames/{n + 1:08d}.png")
        (folder / f"decision_{n:04d}.json").write_text(inp.model_dump_json())
        (folder / f"decision_{n:04d}.output.txt").write_text(answer)
    (folder / "task.json").write_text(json.dumps({"task_id": task_id, "episode_id": "7", "instruction": "go"}))
    return folder


def test_each_recorded_decision_is_a_sample_with_its_frames_and_the_expert_s_answer(tmp_path: Path) -> None:
    _recording(tmp_path / "rec")
    out = tmp_path / "chat"
    [(folder, task)] = recorded_tasks(tmp_path / "rec")
    samples = list(samples_of(folder, task, out))
    assert [(s["id"], s["mode"], s["messages"][-1]["content"]) for s in samples] == [
        ("7/0", "waypoint", "<frontiers_coord> (10, 20)"), ("7/1", "stop", "STOP")]
    inp = ModelInput.model_validate(samples[1]["model_input"])
    assert inp.frames == ["images/7/00000001.png", "images/7/00000002.png"] and inp.prompt == PROMPT
    assert np.array_equal(read_frame(out / inp.current), np.full((6, 8, 3), 2, np.uint8))
    (out / "train.jsonl").write_text("".join(json.dumps(s) + "\n" for s in samples))
    assert len(read_samples(out)) == 2  # what agentvln train reads


def test_a_decision_without_its_answer_ends_the_task_s_samples(tmp_path: Path) -> None:
    folder = _recording(tmp_path / "rec")
    (folder / "decision_0001.output.txt").unlink()  # the run was cut off while the policy answered
    [(folder, task)] = recorded_tasks(tmp_path / "rec")
    assert [s["id"] for s in samples_of(folder, task, tmp_path / "chat")] == ["7/0"]


def test_an_episode_recorded_twice_keeps_its_newest_attempt(tmp_path: Path) -> None:
    """A resumed expert run records the cut-off episode again, under a new task id."""
    import os

    old = _recording(tmp_path / "rec", task_id="zzz-cut-off", answers=("<action> FORWARD",))
    os.utime(old / "task.json", (1_000_000, 1_000_000))
    _recording(tmp_path / "rec", task_id="aaa-rerun")
    assert [f.name for f, _ in recorded_tasks(tmp_path / "rec")] == ["aaa-rerun"]


@pytest.mark.parametrize(("damage", "says"), [
    (lambda f: (f / "task.json").write_text('{"task_id": 3}'), "not a recorded task"),
    (lambda f: (f / "decision_0000.json").write_text("{}"), "not a recorded model input"),
    (lambda f: (f / "decision_0000.output.txt").write_text("I would rather not"), "not in the official grammar"),
    (lambda f: (f / "decision_0000.json").write_text(
        ModelInput(dialect="agentvln", instruction="go", candidates=[], prompt=PROMPT, history=["../../secret.png"],
                   current="frames/00000001.png").model_dump_json()), "outside the recording"),
])
def test_a_broken_recording_is_refused_saying_which_file(tmp_path: Path, damage, says: str) -> None:  # noqa: ANN001
    folder = _recording(tmp_path / "rec")
    damage(folder)
    with pytest.raises(ValueError, match=says):
        for folder_, task in recorded_tasks(tmp_path / "rec"):
            list(samples_of(folder_, task, tmp_path / "chat"))
    assert not (tmp_path / "secret.png").exists()


def test_a_tools_recording_is_refused(tmp_path: Path) -> None:
    _recording(tmp_path / "rec", dialect="tools")
    [(folder, task)] = recorded_tasks(tmp_path / "rec")
    with pytest.raises(ValueError, match="tools recording"):
        list(samples_of(folder, task, tmp_path / "chat"))


def test_the_expert_s_successes_come_from_the_run_s_results(tmp_path: Path) -> None:
    (tmp_path / "results.json").write_text(json.dumps({"episodes": [
        {"episode_id": "1", "metrics": {"sr": 1.0}}, {"episode_id": "2", "metrics": {"sr": 0.0}},
        {"episode_id": "3", "metrics": None}]}))
    assert successful_episodes(tmp_path / "results.json") == {"1": True, "2": False, "3": False}


@pytest.mark.parametrize(("args", "says"), [
    (["--execution", "fast"], "unknown execution 'fast'"),
    (["--map-source", "lidar"], "unknown map source 'lidar'"),
    (["--conjunctions", "never"], "unknown conjunctions 'never'"),
])
def test_record_refuses_bad_options_before_running_anything(tmp_path: Path, args: list[str], says: str) -> None:
    from tests.support import run_cli

    done = run_cli("dataset", "record", "--episodes", str(tmp_path / "e.json"), "--out", str(tmp_path / "o"), *args)
    assert done.returncode == 2 and says in done.stderr and not (tmp_path / "o").exists(), done.stderr


def test_record_of_a_missing_episode_file_fails_saying_so(tmp_path: Path) -> None:
    from tests.support import run_cli

    done = run_cli("dataset", "record", "--episodes", str(tmp_path / "none.json"), "--out", str(tmp_path / "o"),
                   timeout=120)
    assert done.returncode == 1 and "the expert run failed" in done.stderr, done.stderr
    assert "none.json" in done.stderr and not (tmp_path / "o" / "train.jsonl").exists()

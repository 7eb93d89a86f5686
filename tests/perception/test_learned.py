"""The learned detector: ``agentvln perception train``'s pipeline on a tiny configuration (seconds), the
checkpoint folder's checks, components to detections, and the train / val_unseen scene split.

A tiny run learns little: these tests check the pipeline and the rules (what is rendered from which
split, what loads, what is refused), never the quality; the IoU of a real run is in docs/benchmarks.md."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

pytest.importorskip("torch")

from agentvln.services.perception.learned import (CONFIG, VERSION, WEIGHTS, LearnedDetector,  # noqa: E402
                                                  check_checkpoint, components)
from agentvln.services.perception.settings import PerceptionSettings  # noqa: E402
from agentvln.services.perception.state import load_detector  # noqa: E402
from agentvln.services.sim.episodes import SPLIT_SCENE_SEED0  # noqa: E402
from agentvln.training import detector as T  # noqa: E402

TINY = dict(train_scenes=2, frames_per_scene=3, val_scenes=1, val_frames_per_scene=2, epochs=1, batch=4,
            width=4, input_width=32, input_height=24, threads=1, seed=3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("learned") / "ck"
    table = T.train_detector(T.TrainConfig(out=out, **TINY))
    return out, table


def test_the_tiny_run_writes_a_folder_that_loads(trained: tuple[Path, dict]) -> None:
    folder, table = trained
    assert {p.name for p in folder.iterdir()} == {CONFIG, WEIGHTS, "iou.json"}
    config = check_checkpoint(folder)
    assert config.version == VERSION and config.categories[0] == "background" and "sofa" in config.categories
    assert config.trained["train_frames"] == 6 and config.trained["seed"] == 3
    assert json.loads((folder / "iou.json").read_text()) == table
    assert table["frames"] == 2 and table["split"] == "val_unseen" and len(table["losses"]) == 1
    assert set(table["per_category"]) == set(config.categories)
    for row in table["per_category"].values():
        assert row["iou"] is None or 0.0 <= row["iou"] <= 1.0
    assert sum(r["pixels"] for r in table["per_category"].values()) == 2 * 32 * 24


def test_detect_on_a_rendered_frame(trained: tuple[Path, dict]) -> None:
    """With threshold 0 every component of the argmax image is a detection, scored and measured."""
    from agentvln.services.sim.world import SimWorld

    detector = LearnedDetector(trained[0], threshold=0.0, min_area=1)
    world = SimWorld()
    try:
        world.load("apt1-500000")
        frame = world.observe()
    finally:
        world.close()
    assert frame.instance is None  # the learned detector is given no instance ids
    found = detector.detect(frame, None)
    probs = detector.probabilities(frame.rgb, frame.depth)
    assert probs.shape == (24, 24, 32) and np.allclose(probs.sum(axis=0), 1.0, atol=1e-4)
    expected = components(probs, detector.config.categories, 0.0, 1)
    assert len(found) == min(len(expected), detector.max_objects) or len(found) < len(expected)  # some lack depth
    for d in found:
        assert d.source == "learned" and d.instance is None and 0.0 <= (d.score or -1) <= 1.0
        assert d.label in detector.config.categories[1:] and d.depth > 0 and math.isfinite(d.distance)
    assert [d.distance for d in found] == sorted(d.distance for d in found)


def test_components_score_and_threshold() -> None:
    probs = np.zeros((3, 10, 10), np.float32)
    probs[0] = 1.0
    probs[:, 1:3, 1:3] = np.array([0.1, 0.9, 0.0])[:, None, None]  # a confident 2x2 of category 1
    probs[:, 6:9, 6:9] = np.array([0.35, 0.0, 0.65])[:, None, None]  # a doubtful 3x3 of category 2
    probs[:, 0, 9] = np.array([0.0, 1.0, 0.0])  # a single pixel
    found = components(probs, ["background", "sofa", "chair"], 0.5, 2)
    assert [(label, int(mask.sum()), round(score, 2)) for label, mask, score in found] == [("sofa", 4, 0.9),
                                                                                       ("chair", 9, 0.65)]
    assert [f[0] for f in components(probs, ["background", "sofa", "chair"], 0.7, 2)] == ["sofa"]


def test_bad_folders_are_refused_by_the_settings(trained: tuple[Path, dict], tmp_path: Path) -> None:
    def refused(path: Path | None) -> str:
        env = {"detector": "learned", "detector_model_path": path}
        with pytest.raises(ValidationError) as err:
            PerceptionSettings(**{k: v for k, v in env.items() if v is not None})
        return str(err.value)

    assert "needs detector_model_path" in refused(None)
    # compose passes an unset AGENTVLN_PERCEPTION_DETECTOR_MODEL_PATH as "": no folder, not the working directory
    with pytest.raises(ValidationError, match="needs detector_model_path"):
        PerceptionSettings(detector="learned", detector_model_path=" ")
    assert PerceptionSettings(detector_model_path="").detector_model_path is None
    assert "is not a folder" in refused(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "has no config.json" in refused(empty)
    old = tmp_path / "old"
    shutil.copytree(trained[0], old)
    raw = json.loads((old / CONFIG).read_text())
    (old / CONFIG).write_text(json.dumps(raw | {"version": VERSION + 1}))
    assert f"version {VERSION + 1} checkpoint" in refused(old)
    (old / CONFIG).write_text(json.dumps(raw | {"categories": ["sofa", "chair"]}))
    assert "categories[0] must be 'background'" in refused(old)
    (old / CONFIG).write_text(json.dumps(raw))
    (old / WEIGHTS).unlink()
    assert "has no model.pt" in refused(old)
    settings = PerceptionSettings(detector="learned", detector_model_path=trained[0])
    assert settings.detector == "learned"


def test_weights_that_do_not_fit_stop_the_load(trained: tuple[Path, dict], tmp_path: Path) -> None:
    """The settings' check passes (the files are there); loading says the weights do not fit, at start-up."""
    wide = tmp_path / "wide"
    shutil.copytree(trained[0], wide)
    raw = json.loads((wide / CONFIG).read_text())
    (wide / CONFIG).write_text(json.dumps(raw | {"width": 8}))
    settings = PerceptionSettings(detector="learned", detector_model_path=wide)
    with pytest.raises(ValueError, match="does not load into the network"):
        load_detector(settings.detector, settings)
    (wide / WEIGHTS).write_bytes(b"not a torch file")
    (wide / CONFIG).write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="does not load into the network"):
        load_detector(settings.detector, settings)


def test_val_scenes_are_never_rendered_for_training(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Every scene the training frames come from is a train scene; the val_unseen scenes are rendered
    only for the IoU table (spied on: the scene generator and the frames the checkpoint is fitted on)."""
    from agentvln.services.sim import generator

    rendered: list[tuple[str, int]] = []
    fitted: list[list[str]] = []
    real_generate, real_render, real_config = generator.generate, T.render_frames, T.checkpoint_config
    phase = {"split": ""}

    def render(split: str, *args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        phase["split"] = split
        return real_render(split, *args, **kwargs)

    def generate(seed: int):  # noqa: ANN202
        rendered.append((phase["split"], seed))
        return real_generate(seed)

    def config(cfg, frames, extra):  # noqa: ANN001, ANN202
        fitted.append(frames.scenes)
        return real_config(cfg, frames, extra)

    monkeypatch.setattr(generator, "generate", generate)
    monkeypatch.setattr(T, "render_frames", render)
    monkeypatch.setattr(T, "checkpoint_config", config)
    table = T.train_detector(T.TrainConfig(out=tmp_path / "ck", **TINY | {"train_scenes": 3, "frames_per_scene": 1}))
    val0 = SPLIT_SCENE_SEED0["val_unseen"]
    assert [s for split, s in rendered if split == "train"] == [0, 1, 2]
    assert [s for split, s in rendered if split == "val_unseen"] == [val0]
    assert len(fitted) == 1 and set(fitted[0]) == {"apt1-000000", "apt1-000001", "apt1-000002"}
    assert not set(fitted[0]) & set(table["val_scenes"]) and table["val_scenes"] == [f"apt1-{val0:06d}"]
    assert max(T.scene_seeds("train", 5000)) < val0  # the most train scenes the options allow stay below val_unseen
    with pytest.raises(ValidationError):
        T.TrainConfig(out=tmp_path, train_scenes=5001)

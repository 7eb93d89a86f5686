"""The owlv2 detector on a tiny random OWLv2 built offline: loading rules, settings, queries, thresholds,
box-to-mask, bad input. The random weights make the detections meaningless: these tests check the
structure and the pipeline (shapes, types, what the settings do), never what is found."""

from __future__ import annotations

import json
import math
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

pytest.importorskip("torch")
pytest.importorskip("transformers")

from agentvln.services.perception import skills as S  # noqa: E402
from agentvln.services.perception.detect import Detection, QueryRejected  # noqa: E402
from agentvln.services.perception.openvocab import OwlV2Detector, box_mask, label_for, nms  # noqa: E402
from agentvln.services.perception.settings import PerceptionSettings  # noqa: E402
from agentvln.services.perception.state import PerceptionState, load_detector  # noqa: E402
from agentvln.services.sim.navigation import NavGrid  # noqa: E402
from agentvln.services.sim.world import SimWorld  # noqa: E402
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame  # noqa: E402
from agentvln.shared.skills import SkillError  # noqa: E402
from tests.perception.helpers import box_room  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny model as a download of the real one is laid out (preprocessor_config.json, ...)."""
    from agentvln.services.perception.tiny_owlv2 import build_tiny_owlv2

    return build_tiny_owlv2(tmp_path_factory.mktemp("owlv2") / "tiny-owlv2", hub_layout=True)


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    scene = box_room(6.0, 4.0, furniture=[("sofa", 4.6, 2.0, 1)])
    w.use(scene, NavGrid(scene), 1.5, 2.0, 0.0)
    yield w
    w.close()


@pytest.fixture(scope="module")
def detector(tiny: Path) -> OwlV2Detector:
    return OwlV2Detector(tiny, device="cpu", threshold=0.0, nms_iou=1.0, max_objects=200, mask="box")


def settings(tiny: Path, **changes) -> PerceptionSettings:
    return PerceptionSettings(detector="owlv2", detector_model_path=tiny, detector_device="cpu", **changes)


def flat_frame(width: int, height: int, depth: float = 2.0, rgb: int = 0) -> RGBDFrame:
    """A camera at 1.25 m looking along +x at a wall ``depth`` metres away (the simulator's camera pose)."""
    return RGBDFrame(seq=1, stamp=0.0, intrinsics=CameraIntrinsics(width=width, height=height, fx=max(width, 2) / 2,
                                                                   fy=max(width, 2) / 2, cx=(width - 1) / 2,
                                                                   cy=(height - 1) / 2),
                     pose=Pose(position=(0.0, 0.0, 1.25), orientation=(0.5, -0.5, 0.5, -0.5)),
                     rgb=np.full((height, width, 3), rgb, np.uint8), depth=np.full((height, width), depth, np.float32))


# -- the settings and the folder ------------------------------------------------------------------

def test_the_settings_check_the_folder_at_start(tiny: Path, tmp_path: Path) -> None:
    assert settings(tiny).detector_model_path == tiny
    with pytest.raises(ValidationError, match="needs detector_model_path"):
        PerceptionSettings(detector="owlv2")
    with pytest.raises(ValidationError, match="is not a folder .*never downloaded.*huggingface-cli download"):
        PerceptionSettings(detector="owlv2", detector_model_path="google/owlv2-base-patch16-ensemble")
    with pytest.raises(ValidationError, match="has no config.json"):
        settings(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "qwen2_5_vl"}))
    with pytest.raises(ValidationError, match="holds a 'qwen2_5_vl' model, not OWLv2"):
        settings(tmp_path)
    broken = tmp_path / "no-weights"
    shutil.copytree(tiny, broken)
    (broken / "model.safetensors").unlink()
    (broken / "tokenizer.json").unlink()
    with pytest.raises(ValidationError, match=r"missing weights .*, the tokenizer"):
        settings(broken)
    with pytest.raises(ValidationError, match="exactly one"):
        settings(tiny, detector_prompt="a photo")
    with pytest.raises(ValidationError, match="detector_mask"):
        settings(tiny, detector_mask="polygon")


def test_it_loads_from_the_folder_alone(tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No network: every connection attempt fails, and both file layouts (the hub's and transformers 5's) load."""
    def refuse(*args, **kwargs):
        raise AssertionError(f"a network connection was attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    from agentvln.services.perception.tiny_owlv2 import build_tiny_owlv2

    for folder in (tiny, build_tiny_owlv2(tmp_path / "v5-layout", seed=1)):
        found = load_detector("owlv2", settings(folder))
        assert isinstance(found, OwlV2Detector) and found.device == "cpu" and found.name == "owlv2"
        assert type(found.processor.image_processor).__name__ == "Owlv2ImageProcessorPil"  # no torchvision here
    import os

    assert os.environ["HF_HUB_OFFLINE"] == "1"


def test_a_folder_that_does_not_load_stops_the_start(tiny: Path, tmp_path: Path) -> None:
    broken = tmp_path / "corrupt"
    shutil.copytree(tiny, broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    s = settings(broken)  # the cheap check passes: the files are there
    with pytest.raises(ValueError, match="detector 'owlv2' cannot be loaded"):
        load_detector("owlv2", s)
    with pytest.raises(ValueError, match="cannot be loaded"):
        PerceptionState(s, None)


# -- what a detect returns --------------------------------------------------------------------------

def test_detections_have_the_shape_and_types_the_skills_need(world: SimWorld, tiny: Path) -> None:
    frame = world.observe()
    found = OwlV2Detector(tiny, device="cpu", threshold=0.0, max_objects=7).detect(frame, None, None)
    assert 1 <= len(found) <= 7
    vocabulary = set(label_for(w) for w in OwlV2Detector(tiny, device="cpu").labels)
    for d in found:
        assert isinstance(d, Detection) and d.source == "owlv2" and d.instance is None and d.label in vocabulary
        u0, v0, u1, v1 = d.box
        assert 0 <= u0 <= u1 < 640 and 0 <= v0 <= v1 < 480 and d.pixels > 0
        assert isinstance(d.score, float) and 0.0 <= d.score <= 1.0
        assert math.isfinite(d.depth) and d.depth > 0 and all(math.isfinite(c) for c in d.world)
        assert u0 <= d.pixel[0] <= u1 and v0 <= d.pixel[1] <= v1
    assert [d.distance for d in found] == sorted(d.distance for d in found)  # nearest first, as the simulator's


def test_the_threshold_keeps_exactly_the_boxes_that_score_enough(world: SimWorld, detector: OwlV2Detector) -> None:
    """With no suppression and box masks, each box on valid depth scoring >= the threshold is one detection."""
    frame = world.observe()
    prompts = [p for p, _ in detector._queries(detector.labels)]
    _, scores, _ = detector._infer(frame.rgb, prompts)
    on_image = np.sort(scores[scores >= 0])
    assert len(on_image) > 10 and on_image[0] < on_image[-1]  # a spread to cut (the builder's scaled heads)
    try:
        for threshold in (0.0, float(np.median(on_image)), float(on_image[-1]) + 1e-6):
            detector.threshold = threshold
            found = detector.detect(frame, None, None)
            assert len(found) == int((on_image >= threshold).sum())
            assert all(d.score >= round(threshold, 4) - 1e-4 for d in found)
    finally:
        detector.threshold = 0.0


def test_nms_and_max_objects(world: SimWorld, tiny: Path) -> None:
    frame = world.observe()
    every = OwlV2Detector(tiny, device="cpu", threshold=0.0, nms_iou=1.0, max_objects=200).detect(frame, None, None)
    tight = OwlV2Detector(tiny, device="cpu", threshold=0.0, nms_iou=0.01, max_objects=200).detect(frame, None, None)
    assert len(tight) < len(every)
    for i, a in enumerate(tight):  # what is kept does not overlap another box of its label
        for b in tight[i + 1:]:
            if a.label == b.label:
                assert _iou(a.box, b.box) <= 0.01
    assert len(OwlV2Detector(tiny, device="cpu", threshold=0.0, max_objects=3).detect(frame, None, None)) == 3


def _iou(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0]) + 1
    h = min(a[3], b[3]) - max(a[1], b[1]) + 1
    inter = max(w, 0) * max(h, 0)
    area = [(x[2] - x[0] + 1) * (x[3] - x[1] + 1) for x in (a, b)]
    return inter / (sum(area) - inter)


def test_nms_by_hand() -> None:
    boxes = np.array([[0, 0, 9, 9], [1, 1, 10, 10], [0, 0, 9, 9], [50, 50, 59, 59]])
    scores = np.array([0.5, 0.9, 0.8, 0.1])
    classes = np.array(["sofa", "sofa", "chair", "sofa"])
    assert nms(boxes, scores, classes, 0.5).tolist() == [1, 2, 3]  # box 0 overlaps the better sofa 1
    assert nms(boxes, scores, classes, 1.0).tolist() == [1, 2, 0, 3]


# -- queries ----------------------------------------------------------------------------------------

def test_labels_become_queries_and_categories(detector: OwlV2Detector) -> None:
    assert detector._queries(["couch", "Red  Mug", "chairs", "coffee_table"]) == [
        ("a photo of a couch", "sofa"), ("a photo of a red mug", "red mug"), ("a photo of a chairs", "chair"),
        ("a photo of a coffee table", "coffee_table")]
    assert len(detector.labels) == 23 and detector.labels[2] == "coffee table"  # the category vocabulary
    for bad, why in [([""], "empty label"), (["   "], "empty label"),
                     (["an extremely long description of a very particular kind of chair"], "too long"),
                     (["sofa"] * 101, "at most 100")]:
        with pytest.raises(QueryRejected, match=why):
            detector._queries(bad)


def test_asked_labels_are_the_prompt_and_name_the_detections(world: SimWorld, detector: OwlV2Detector) -> None:
    found = detector.detect(world.observe(), None, ["couch", "red mug"])
    assert found and {d.label for d in found} <= {"sofa", "red mug"}


def test_a_configured_vocabulary_is_checked_at_start(tiny: Path) -> None:
    assert OwlV2Detector(tiny, device="cpu", labels=["door", "stairs"]).labels == ["door", "stairs"]
    with pytest.raises(QueryRejected, match="too long"):
        OwlV2Detector(tiny, device="cpu", labels=["a " * 20])


# -- boxes to masks --------------------------------------------------------------------------------

def test_depth_masks_cut_the_object_out_of_its_box() -> None:
    """A 2 m object in front of a 4 m wall, and a second 2 m thing touching the box's corner: the depth
    mask is the object's pixels exactly; the box mask is the whole box."""
    frame = flat_frame(160, 120, depth=4.0)
    frame.depth[40:80, 50:100] = 2.0  # the object
    frame.depth[28:33, 38:43] = 2.0  # something else at its depth, inside the box's corner
    frame.depth[60, 70] = np.nan  # a hole in the object's depth
    box = (38, 28, 111, 91)  # the detector's box: the object with a margin
    mask, window = box_mask(frame, box, "depth", 0.5)
    truth = np.zeros(frame.depth.shape, bool)
    truth[40:80, 50:100] = True
    truth[60, 70] = False
    full = np.zeros_like(truth)
    full[window] = mask
    assert (full == truth).all()
    boxed, _ = box_mask(frame, box, "box", 0.5)
    assert boxed.shape == (64, 74) and boxed.sum() == 64 * 74 - 1
    nothing = flat_frame(16, 12, depth=np.nan)
    assert box_mask(nothing, (0, 0, 15, 11), "depth", 0.5) is None


# -- bad input --------------------------------------------------------------------------------------

@pytest.mark.parametrize("frame", [flat_frame(1, 1), flat_frame(640, 480, rgb=255), flat_frame(3, 4),
                                   flat_frame(64, 48, depth=np.nan), flat_frame(64, 48, depth=0.0)],
                         ids=["1x1", "blank", "3x4", "no-depth", "zero-depth"])
def test_odd_frames_give_lists_not_errors(detector: OwlV2Detector, frame: RGBDFrame) -> None:
    found = detector.detect(frame, None, None)
    assert isinstance(found, list)
    if not np.isfinite(frame.depth).any() or not (frame.depth > 0).any():
        assert found == []  # nothing can be placed without depth


async def test_the_skills_answer_bad_labels_clearly(world: SimWorld, tiny: Path) -> None:
    state = PerceptionState(settings(tiny, detector_threshold=0.0), None)
    state.latest, state.latest_at = world.observe(), math.inf
    ctx = type("Ctx", (), {"state": state})()
    result = await S.detect(S.DetectRequest(labels=["sofa"]), ctx)
    assert result.detector == "owlv2" and result.objects and all(o.label == "sofa" for o in result.objects)
    assert all(o.score is not None and 0 <= o.score <= 1 for o in result.objects)
    with pytest.raises(SkillError) as refused:
        await S.detect(S.DetectRequest(labels=[""]), ctx)
    assert refused.value.code == "invalid_input" and "empty label" in refused.value.detail
    answer = await S.measure(S.MeasureRequest(label="a " * 20), ctx)
    assert not answer.answered and "too long" in answer.answer
    answer = await S.measure(S.MeasureRequest(label="couch"), ctx)
    assert answer.answered and answer.label == "sofa" and answer.distance > 0

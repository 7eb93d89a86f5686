"""The perception skills in-process (no network): detector choice, bad intrinsics, which frame a pixel means."""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest

from agentvln.shared.contracts.body import ObserveRequest
from pydantic import ValidationError

from agentvln.services.perception import skills as S
from agentvln.services.perception.settings import PerceptionSettings
from agentvln.services.perception.state import PerceptionState, load_detector
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.world import SimWorld
from agentvln.shared.messages import CameraIntrinsics, RGBDFrame
from agentvln.shared.skills import SkillError, SkillReplyError
from tests.perception.helpers import box_room


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    scene = box_room(6.0, 4.0, furniture=[("sofa", 4.6, 2.0, 1)])
    w.use(scene, NavGrid(scene), 1.5, 2.0, 0.0)
    yield w
    w.close()


def make_state(detector: str = "sim-instances", frame: RGBDFrame | None = None) -> PerceptionState:
    state = PerceptionState(PerceptionSettings(detector=detector), None)
    if frame is not None:  # as if the body had just published it
        state.latest, state.latest_at = frame, time.monotonic() + 3600
    return state


def ctx(state: PerceptionState) -> SimpleNamespace:
    return SimpleNamespace(state=state)


class RealBody:
    """A body's skill client that, like services/robot, has no instance ids to give."""

    async def call(self, skill: str, request: ObserveRequest, *, output: type, timeout: float = 10) -> object:
        assert request.instances, "only an instances request should reach the body here"
        raise SkillReplyError(skill, "no_instances", "a real camera has no instance ids (they are a simulator stand-in)")


# -- the detector setting ---------------------------------------------------------------------------

def test_the_detector_setting_is_checked_at_start() -> None:
    assert PerceptionSettings().detector == "sim-instances"
    assert PerceptionSettings(detector="none").detector == "none"
    assert PerceptionSettings(detector="tests.perception.helpers:CentreDetector").detector.endswith(":CentreDetector")
    with pytest.raises(ValidationError, match="sim-instances, none, owlv2, learned or module:Class"):
        PerceptionSettings(detector="grounding dino")
    with pytest.raises(ValueError, match="cannot be imported"):
        load_detector("tests.perception.no_such_module:Detector")
    with pytest.raises(ValueError, match="cannot be imported"):
        load_detector("tests.perception.helpers:NoSuchClass")
    with pytest.raises(ValueError, match="does not implement"):
        load_detector("types:SimpleNamespace")


async def test_no_detector_gives_a_clear_reply_not_an_exception(world: SimWorld) -> None:
    state = make_state("none", world.observe())
    with pytest.raises(SkillError) as exc:
        await S.detect(S.DetectRequest(), ctx(state))
    assert exc.value.code == "no_detector" and "detector = none" in exc.value.detail
    answer = await S.measure(S.MeasureRequest(label="sofa"), ctx(state))
    assert not answer.answered and answer.answer.startswith("I cannot answer: no object detector is configured")
    asked = await S.measure(S.MeasureRequest(question="How many meters away is the sofa in front of me?"), ctx(state))
    assert not asked.answered and asked.kind == "object"


async def test_the_simulator_detector_on_a_real_body_says_so(world: SimWorld) -> None:
    state = make_state("sim-instances", world.observe())
    state.client = RealBody()  # type: ignore[assignment]
    with pytest.raises(SkillError) as exc:
        await S.detect(S.DetectRequest(), ctx(state))
    assert exc.value.code == "no_detector" and "needs a simulator body" in exc.value.detail
    answer = await S.measure(S.MeasureRequest(label="sofa"), ctx(state))
    assert not answer.answered and "needs a simulator body" in answer.answer


async def test_the_simulator_detector_on_a_frame_without_instance_ids(world: SimWorld, monkeypatch) -> None:
    state = make_state("sim-instances")
    frame = world.observe()  # no instance ids

    async def fresh(instances: bool = False):
        return frame, None

    monkeypatch.setattr(state, "fresh_frame", fresh)
    with pytest.raises(SkillError) as exc:
        await S.detect(S.DetectRequest(), ctx(state))
    assert exc.value.code == "no_detector" and "instance ids" in exc.value.detail


async def test_a_plugged_in_detector_works_without_instance_ids(world: SimWorld) -> None:
    """module:Class in the setting: the body is never asked for instance ids (there is no body at all here)."""
    state = make_state("tests.perception.helpers:CentreDetector", world.observe())
    assert state.client is None
    found = await S.detect(S.DetectRequest(), ctx(state))
    assert found.detector == "test-centre" and [o.label for o in found.objects] == ["sofa"]
    sofa = found.objects[0]
    assert sofa.instance is None and sofa.box == (300, 220, 339, 259) and sofa.pixels == 1600
    answer = await S.measure(S.MeasureRequest(label="couch"), ctx(state))  # a synonym of what it found
    assert answer.answered and answer.distance == pytest.approx(sofa.distance) and answer.label == "sofa"
    assert (await S.detect(S.DetectRequest(labels=["bed"]), ctx(state))).objects == []


async def test_a_failing_detector_is_reported(world: SimWorld) -> None:
    state = make_state("tests.perception.helpers:BrokenDetector", world.observe())
    with pytest.raises(SkillError) as exc:
        await S.detect(S.DetectRequest(), ctx(state))
    assert exc.value.code == "detector_failed" and "CUDA out of memory" in exc.value.detail
    answer = await S.measure(S.MeasureRequest(label="sofa"), ctx(state))
    assert not answer.answered and "RuntimeError" in answer.answer


# -- non-finite intrinsics --------------------------------------------------------------------------

@pytest.mark.parametrize("bad", [{"cx": math.nan}, {"cy": math.inf}, {"fx": math.inf}, {"fy": -math.inf},
                                 {"fx": math.nan}])
async def test_non_finite_intrinsics_are_refused_and_the_map_is_untouched(world: SimWorld, bad: dict) -> None:
    good = world.observe()
    k = good.intrinsics.model_dump() | bad
    with pytest.raises(ValidationError, match="finite"):
        CameraIntrinsics(**k)
    with pytest.raises(ValidationError, match="finite"):
        RGBDFrame.model_validate(good.model_dump() | {"intrinsics": k})
    # A frame that skipped validation (model_construct) still cannot reach the map.
    state = make_state()
    turned = world.observe()
    await S.perceive(S.PerceiveRequest(frame=turned), ctx(state))
    before, frames = state.map.logodds.copy(), state.map.frames
    sneaky = good.model_copy(update={"intrinsics": CameraIntrinsics.model_construct(**k), "seq": good.seq + 100})
    with pytest.raises(SkillError) as exc:
        await S.perceive(S.PerceiveRequest(frame=sneaky), ctx(state))
    assert exc.value.code == "bad_frame" and "intrinsics" in exc.value.detail
    assert state.map.frames == frames and np.array_equal(state.map.logodds, before)


# -- which frame a pixel refers to -------------------------------------------------------------------

async def test_pixels_refer_to_the_frame_they_name_not_the_last_frame_mapped(world: SimWorld) -> None:
    state = make_state()
    decided = world.observe()
    await S.perceive(S.PerceiveRequest(frame=decided), ctx(state))
    world.act("turn", math.radians(90))
    try:
        later = world.observe()
        async with state.lock:
            state.integrate(later)  # the background mapping folds in a frame the brain has not seen
        assert state.current is later
        p = await S.pixel_to_world(S.PixelRequest(u=320, v=240, frame_seq=decided.seq), ctx(state))
        assert p.frame_seq == decided.seq
        wall = await S.measure(S.MeasureRequest(pixel=(320, 240), frame_seq=decided.seq), ctx(state))
        assert wall.world[0] == pytest.approx(p.world[0]) and wall.world[0] > 4.0  # the sofa / east wall, not north
        with pytest.raises(SkillError, match="frame 99999 is not among the last 8 perceived") as refused:
            await S.pixel_to_world(S.PixelRequest(u=320, v=240, frame_seq=99_999), ctx(state))
        assert refused.value.code == "stale_frame"
    finally:
        world.act("turn", math.radians(-90))


async def test_only_the_last_perceived_frames_are_held(world: SimWorld) -> None:
    state = make_state()
    state.settings = state.settings.model_copy(update={"perceived_frames": 2})
    frames = [world.observe() for _ in range(3)]
    frames = [f.model_copy(update={"seq": 100 + i}) for i, f in enumerate(frames)]
    for f in frames:
        await S.perceive(S.PerceiveRequest(frame=f), ctx(state))
    assert list(state.perceived) == [101, 102]
    with pytest.raises(SkillError, match=r"held: 101\.\.102") as refused:
        await S.pixel_to_world(S.PixelRequest(u=320, v=240, frame_seq=100), ctx(state))
    assert refused.value.code == "stale_frame"

"""The perception service as a process beside the simulator: skills, visual prompts, bad input."""

from __future__ import annotations

import asyncio
import base64
import math

import cv2
import numpy as np
import pytest
import zenoh

from agentvln.shared.codec import Encoding
from agentvln.shared.messages import CandidateWaypoint
from agentvln.shared.skills import SkillClient, SkillInputRejected, SkillReplyError
from tests.conftest import Network, start_service
from tests.support import Proc


@pytest.fixture(scope="module")
def services(network: Network, session: zenoh.Session, tmp_path_factory) -> tuple[Proc, Proc]:
    logs = tmp_path_factory.mktemp("perception")
    sim = start_service(network, session, "sim", "sim", 6, logs / "sim.log", env={"AGENTVLN_SIM_SCENE": "apt1-000002"})
    perception = start_service(network, session, "perception", "perception", 5, logs / "perception.log")
    return sim, perception


pytestmark = pytest.mark.usefixtures("services")


async def test_perceive_returns_visible_candidates_with_an_overlay(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    reply = await client.call("perception/perceive", {"overlay": True, "overlay_format": "png"}, timeout=30)
    candidates = [CandidateWaypoint.model_validate(c) for c in reply["candidates"]]
    assert 1 <= len(candidates) <= 5 and reply["image_size"] == [640, 480]
    assert reply["coordinates"] == "[" + ", ".join(f"({int(c.pixel[0])}, {int(c.pixel[1])})" for c in candidates) + "]"
    image = cv2.imdecode(np.frombuffer(reply["overlay"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    u, v = (int(round(p)) for p in candidates[0].pixel)
    assert tuple(image[v, u - 7]) == (40, 200, 60)  # the marker is drawn where the candidate is (beside its number)


async def test_perceive_over_json_with_the_truth_source(client: SkillClient) -> None:
    reply = await client.call("perception/perceive", {"source": "truth", "overlay": True}, encoding=Encoding.JSON,
                              timeout=30)
    assert reply["source"] == "truth" and all(c["source"] == "truth" for c in reply["candidates"] if c["source"] != "path")
    assert base64.b64decode(reply["overlay"])[:2] == b"\xff\xd8"  # a JPEG


async def test_the_map_grows_and_resets_with_the_episode(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    for _ in range(6):
        await client.call("perception/perceive", {}, timeout=30)
        await client.call("sim/act", {"turn": 60}, timeout=20)
    grown = await client.call("perception/map", {"raw": True}, timeout=30)
    assert grown["explored_m2"] > 5 and grown["frames"] >= 6 and grown["png"][:4] == b"\x89PNG"
    cost = grown["costmap"]
    assert cost["dtype"] == "uint8" and cost["shape"] == list(grown["shape"])
    grid = np.frombuffer(grown["grid"]["data"], np.uint8).reshape(grown["grid"]["shape"])
    costs = np.frombuffer(cost["data"], np.uint8).reshape(cost["shape"])
    assert ((grid == 2) == (costs == 254)).all() and ((grid == 0) == (costs == 255)).all()
    await client.call("sim/reset", {"scene_id": "apt1-000007"}, timeout=20)
    await asyncio.sleep(0.5)  # the body's state announces the new scene
    fresh = await client.call("perception/map", {}, timeout=30)
    assert fresh["frames"] <= 1 and fresh["explored_m2"] < grown["explored_m2"]  # a new map, maybe one frame in


async def test_measure_and_pixel_to_world(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    await client.call("perception/perceive", {}, timeout=30)
    floor = await client.call("perception/pixel_to_world", {"u": 320, "v": 460}, timeout=30)
    assert floor["method"] == "depth" and abs(floor["world"][2]) < 0.02
    assert floor["distance"] == pytest.approx(1.25 * 224.0664 / (460 - 239.5), rel=0.02)
    answer = await client.call("perception/measure", {"question": "How much free space is ahead?"}, timeout=30)
    assert answer["answered"] and answer["kind"] == "free_space"
    nope = await client.call("perception/measure", {"question": "What is the meaning of life?"}, timeout=30)
    assert not nope["answered"] and "I can answer" in nope["answer"]
    detected = await client.call("perception/detect", {}, timeout=30)
    assert detected["detector"] == "sim-instances" and detected["objects"]
    label = detected["objects"][0]["label"]
    measured = await client.call("perception/measure", {"label": label}, timeout=30)
    assert measured["answered"] and measured["distance"] == pytest.approx(detected["objects"][0]["distance"], rel=0.05)
    unknown = await client.call("perception/measure", {"label": "dragon"}, timeout=30)
    assert not unknown["answered"] and "cannot see a dragon" in unknown["answer"]


async def test_pixels_refer_to_the_frame_they_name(client: SkillClient) -> None:
    """The brain's pixel is in the image it was shown, even after the body moved and the map took new frames."""
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    decided = await client.call("perception/perceive", {}, timeout=30)
    before = await client.call("perception/map", {}, timeout=30)
    await client.call("sim/act", {"turn": 90}, timeout=20)  # the sim publishes the new view; it gets mapped
    for _ in range(50):
        if (await client.call("perception/map", {}, timeout=30))["frames"] > before["frames"]:
            break
        await asyncio.sleep(0.1)
    else:
        pytest.fail("the frame published after the turn was not mapped")
    point = await client.call("perception/pixel_to_world", {"u": 320, "v": 460, "frame_seq": decided["frame_seq"]},
                              timeout=30)
    assert point["frame_seq"] == decided["frame_seq"]
    now = await client.call("perception/pixel_to_world", {"u": 320, "v": 460}, timeout=30)  # no frame named
    assert now["frame_seq"] > decided["frame_seq"] and now["world"] != point["world"]  # the body's latest view
    with pytest.raises(SkillReplyError) as refused:
        await client.call("perception/pixel_to_world", {"u": 320, "v": 460, "frame_seq": decided["frame_seq"] + 10**6},
                          timeout=30)
    assert refused.value.code == "stale_frame"


async def test_perceive_by_number_maps_the_frame_the_brain_observed(client: SkillClient) -> None:
    """The brain observes colour only and names the frame: perception maps it from the topic, or fetches it."""
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    seen = (await client.call("sim/observe", {"depth": False}, timeout=30))["frame"]
    assert "depth" not in seen and seen["rgb"]["shape"] == [480, 640, 3]
    perceived = await client.call("perception/perceive", {"frame_seq": seen["seq"]}, timeout=30)
    assert perceived["frame_seq"] == seen["seq"] and perceived["candidates"]
    # instance ids make the simulator render again, and observe publishes nothing: the topic never carried
    # this frame, so perception asks the body for it by number
    unpublished = (await client.call("sim/observe", {"instances": True}, timeout=30))["frame"]
    assert unpublished["seq"] > seen["seq"]
    again = await client.call("perception/perceive", {"frame_seq": unpublished["seq"]}, timeout=30)
    assert again["frame_seq"] == unpublished["seq"] and again["candidates"] == perceived["candidates"]
    for skill, request_ in [("perception/perceive", {"frame_seq": unpublished["seq"] + 10**6}),
                            ("sim/observe", {"seq": unpublished["seq"] + 10**6})]:
        with pytest.raises(SkillReplyError) as refused:
            await client.call(skill, request_, timeout=30)
        assert refused.value.code == "stale_frame" and str(unpublished["seq"] + 10**6) in refused.value.detail
    with pytest.raises(SkillInputRejected, match="instances come with the depth frame"):
        await client.call("sim/observe", {"instances": True, "depth": False}, timeout=30)


def _depth(metres: float) -> dict:
    return {"dtype": "float32", "shape": [3, 4], "data": base64.b64encode(np.full((3, 4), metres, np.float32).tobytes()).decode()}


def _bad_frame(**changes) -> dict:
    frame = {"seq": 1, "stamp": 0.0, "intrinsics": {"width": 4, "height": 3, "fx": 2, "fy": 2, "cx": 1.5, "cy": 1},
             "pose": {"position": [0, 0, 1.25], "orientation": [0.5, -0.5, 0.5, -0.5]},
             "rgb": {"dtype": "uint8", "shape": [3, 4, 3], "data": base64.b64encode(bytes(36)).decode()},
             "depth": {"dtype": "float32", "shape": [3, 4], "data": base64.b64encode(bytes(48)).decode()}}
    frame.update(changes)
    return frame


@pytest.mark.parametrize(("request_", "error"), [
    ({"frame": _bad_frame(rgb={"dtype": "uint8", "shape": [3, 4], "data": base64.b64encode(bytes(12)).decode()})},
     "invalid_input"),
    ({"frame": _bad_frame(depth={"dtype": "float64", "shape": [3, 4], "data": base64.b64encode(bytes(96)).decode()})},
     "invalid_input"),
    ({"frame": _bad_frame(pose={"position": [0, 0, 1], "orientation": [0, 0, 0, 0]})}, "invalid_input"),
    ({"frame": _bad_frame(depth={"dtype": "float32", "shape": [3, 4],
                                 "data": base64.b64encode(np.full((3, 4), -1, np.float32).tobytes()).decode()})},
     "bad_frame"),
    ({"source": "lidar"}, "invalid_input"),
    # non-finite intrinsics, with depth that would otherwise be mapped (fx = inf once changed 76 cells)
    ({"frame": _bad_frame(intrinsics={"width": 4, "height": 3, "fx": 2, "fy": 2, "cx": math.nan, "cy": 1},
                          depth=_depth(2.0))}, "invalid_input"),
    ({"frame": _bad_frame(intrinsics={"width": 4, "height": 3, "fx": math.inf, "fy": 2, "cx": 1.5, "cy": 1},
                          depth=_depth(2.0))}, "invalid_input"),
])
async def test_bad_frames_are_refused_and_the_map_is_kept(client: SkillClient, services, request_: dict,
                                                          error: str) -> None:
    before = await client.call("perception/map", {}, timeout=30)
    with pytest.raises(SkillReplyError) as exc:
        await client.call("perception/perceive", request_, encoding=Encoding.JSON, timeout=30)
    assert exc.value.code == error
    after = await client.call("perception/map", {}, timeout=30)
    assert after["frames"] == before["frames"] and after["explored_m2"] == before["explored_m2"]
    assert all(p.alive() for p in services)


async def test_nan_depth_frames_are_used_not_refused(client: SkillClient) -> None:
    nan = np.full((3, 4), np.nan, np.float32)
    frame = _bad_frame(depth={"dtype": "float32", "shape": [3, 4], "data": base64.b64encode(nan.tobytes()).decode()})
    reply = await client.call("perception/perceive", {"frame": frame}, encoding=Encoding.JSON, timeout=30)
    assert reply["candidates"] == []


@pytest.mark.parametrize(("request_", "code"), [
    ({"u": 5000, "v": 3}, "pixel_out_of_image"),
    ({"u": "x", "v": 3}, "invalid_input"),
])
async def test_bad_pixels(client: SkillClient, request_: dict, code: str) -> None:
    await client.call("perception/perceive", {}, timeout=30)
    with pytest.raises(SkillReplyError) as exc:
        await client.call("perception/pixel_to_world", request_, encoding=Encoding.JSON, timeout=30)
    assert exc.value.code == code


async def test_describe_lists_the_qd_pcot_skill(client: SkillClient) -> None:
    described = await client.describe("perception/measure")
    assert "question" in described.input_schema["properties"] and described.tau.value == "perception"
    with pytest.raises(SkillInputRejected):
        await client.call("perception/measure", {"direction": "up"}, timeout=30)

"""The planner as a process, driving the simulator through the perception map."""

from __future__ import annotations

import asyncio
import json
import math

import pytest
import zenoh

from agentvln.shared.codec import Encoding
from agentvln.shared.skills import SkillClient, SkillReplyError
from tests.conftest import Network, start_service
from tests.support import Proc

POSES = [("apt1-000002", None), ("apt1-000005", None), ("apt1-000009", None), ("apt1-500001", None)]


@pytest.fixture(scope="module")
def services(network: Network, session: zenoh.Session, tmp_path_factory) -> list[Proc]:
    logs = tmp_path_factory.mktemp("planner")
    return [start_service(network, session, "sim", "sim", 6, logs / "sim.log"),
            start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            start_service(network, session, "planner", "planner", 3, logs / "planner.log")]


pytestmark = pytest.mark.usefixtures("services")


async def _truth(client: SkillClient) -> dict:
    return await client.call("sim/truth", {}, timeout=20)


async def test_navigating_to_perceived_candidates_reaches_them(client: SkillClient) -> None:
    tried = reached = collisions = 0
    for scene, _ in POSES:
        start = await client.call("sim/reset", {"scene_id": scene}, timeout=20)
        pose = {"x": start["state"]["x"], "y": start["state"]["y"], "yaw": start["state"]["yaw"]}
        first = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
        for candidate in first["candidates"]:
            await client.call("sim/reset", {"scene_id": scene, "pose": pose}, timeout=20)
            again = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
            assert [c["world"] for c in again["candidates"]] == [c["world"] for c in first["candidates"]]
            result = await client.call("planner/navigate", {"candidate": candidate["id"]}, timeout=120)
            tried += 1
            reached += result["reason"] == "reached"
            collisions += result["collisions"]
            if result["reason"] == "reached":
                truth = await _truth(client)
                assert math.dist(truth["position"], candidate["world"][:2]) <= 0.3 + 1e-6
    assert tried >= 8
    assert reached / tried >= 0.95, (reached, tried)
    assert collisions == 0


async def test_a_world_point_goal_and_move(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    moved = await client.call("planner/move", {"action": "left", "count": 4}, timeout=30)
    assert moved["executed"] == 4 and moved["turned"] == pytest.approx(60.0) and moved["reason"] == "done"
    fwd = await client.call("planner/move", {"action": "forward", "count": 2}, timeout=30)
    assert fwd["executed"] == 2 and fwd["moved"] + 0.25 * fwd["collisions"] <= 0.5 + 1e-6


async def test_unreachable_goals_end_quickly_without_moving(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    before = await _truth(client)
    grid = await client.call("perception/map", {"raw": True, "png": False}, timeout=30)
    ox, oy = grid["origin"]
    corner = (ox + 0.1, oy + 0.1)  # inside the map's bounds, far outside the apartment: unknown, unreachable
    result = await client.call("planner/navigate", {"point": list(corner)}, timeout=60)
    assert result["reason"] in ("no_path", "blocked") and result["steps"] <= 12
    if result["reason"] == "no_path":
        assert (await _truth(client))["position"] == before["position"]


@pytest.mark.parametrize(("request_", "code"), [
    ({"point": [1e6, 1e6]}, "goal_outside_map"),
    ({"candidate": 99}, "unknown_candidate"),
    ({"candidate": 0, "point": [1, 1]}, "invalid_input"),
    ({}, "invalid_input"),
    ({"point": ["a", 1]}, "invalid_input"),
])
async def test_bad_goals_are_refused_and_the_body_does_not_move(client: SkillClient, request_: dict, code: str) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    before = await _truth(client)
    with pytest.raises(SkillReplyError) as exc:
        await client.call("planner/navigate", request_, encoding=Encoding.JSON, timeout=30)
    assert exc.value.code == code
    assert (await _truth(client))["position"] == before["position"]


def test_nan_goal_is_refused(session: zenoh.Session, network: Network) -> None:
    replies = list(session.get(network.keys.skill("planner", "navigate"), payload=b'{"point": [NaN, 1]}', timeout=20))
    assert json.loads(replies[0].err.payload.to_bytes())["error"] == "invalid_input"


async def test_a_goal_on_an_obstacle_is_refused(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    grid = await client.call("perception/map", {"raw": True, "png": False}, timeout=30)
    import numpy as np

    cost = np.frombuffer(grid["costmap"]["data"], np.uint8).reshape(grid["costmap"]["shape"])
    r, c = np.argwhere(cost == 254)[0]
    point = [grid["origin"][0] + (c + 0.5) * grid["resolution"], grid["origin"][1] + (r + 0.5) * grid["resolution"]]
    with pytest.raises(SkillReplyError) as exc:
        await client.call("planner/navigate", {"point": point}, timeout=30)
    assert exc.value.code == "goal_in_obstacle"


async def test_a_pixel_on_an_object_docks_beside_it(client: SkillClient) -> None:
    """Local target localization: the VLM points at the object; the planner docks next to it."""
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    seen = (await client.call("perception/detect", {}, timeout=30))["objects"]
    grid = await client.call("perception/map", {"raw": True, "png": False}, timeout=30)
    import numpy as np

    cost = np.frombuffer(grid["costmap"]["data"], np.uint8).reshape(grid["costmap"]["shape"])

    def lethal(world: list[float]) -> bool:
        col = int((world[0] - grid["origin"][0]) / grid["resolution"])
        row = int((world[1] - grid["origin"][1]) / grid["resolution"])
        return 0 <= row < cost.shape[0] and 0 <= col < cost.shape[1] and cost[row, col] >= 253

    on_obstacle = [d for d in seen if d["distance"] < 4.0 and lethal(d["world"])]
    assert on_obstacle, seen
    target = on_obstacle[0]
    result = await client.call("planner/navigate", {"pixel": target["pixel"]}, timeout=60)
    assert result["reason"] == "reached", result
    docked = result["goal"]
    assert 0 < np.hypot(docked[0] - target["world"][0], docked[1] - target["world"][1]) <= 1.0 + grid["resolution"]
    assert not lethal(docked)


async def _start_long_navigation(client: SkillClient) -> tuple[asyncio.Task, list]:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    far = max(perceived["candidates"], key=lambda c: c["distance"])
    assert far["distance"] > 2.0
    events: list = []
    task = asyncio.create_task(client.call("planner/navigate", {"candidate": far["id"]}, timeout=120,
                                           on_progress=events.append))
    for _ in range(100):
        if len(events) >= 2:
            break
        await asyncio.sleep(0.05)
    return task, events


async def test_stop_cancels_within_one_step(client: SkillClient) -> None:
    task, events = await _start_long_navigation(client)
    steps_then = events[-1].data["step"]
    stopped = await client.call("planner/stop", {}, timeout=10)
    result = await asyncio.wait_for(task, 10)
    assert stopped["stopped"] and result["reason"] == "cancelled"
    assert result["steps"] <= steps_then + 2  # the step in flight finishes, no more


async def test_estop_halts_and_latches(client: SkillClient) -> None:
    task, events = await _start_long_navigation(client)
    steps_then = events[-1].data["step"]
    await client.call("planner/stop", {"estop": "engage"}, timeout=10)
    try:
        result = await asyncio.wait_for(task, 10)
        assert result["reason"] == "estop" and result["steps"] <= steps_then + 2
        for skill, request_ in (("planner/navigate", {"point": [1.0, 1.0]}), ("planner/move", {"action": "left"}),
                                ("sim/act", {"action": "left"})):
            with pytest.raises(SkillReplyError) as exc:
                await client.call(skill, request_, timeout=10)
            assert exc.value.code == "estop"
    finally:
        await client.call("planner/stop", {"estop": "release"}, timeout=10)
        await asyncio.sleep(0.3)
    assert (await client.call("planner/move", {"action": "left"}, timeout=10))["executed"] == 1


async def test_one_motion_at_a_time(client: SkillClient) -> None:
    task, _ = await _start_long_navigation(client)
    try:
        with pytest.raises(SkillReplyError) as exc:
            await client.call("planner/move", {"action": "left"}, timeout=10)
        assert exc.value.code == "busy"
    finally:
        await client.call("planner/stop", {}, timeout=10)
        await asyncio.wait_for(task, 10)


async def test_a_client_side_cancel_stops_navigation(client: SkillClient) -> None:
    task, events = await _start_long_navigation(client)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await asyncio.sleep(0.5)
    moving = await _truth(client)
    await asyncio.sleep(0.5)
    assert (await _truth(client))["steps"] == moving["steps"]  # nothing drives the body any more

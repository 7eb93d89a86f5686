"""The planner in velocity mode (how it drives a real robot), against the simulator's `drive`."""

from __future__ import annotations

import asyncio
import json
import math
import time

import pytest
import zenoh

from agentvln.shared.skills import SkillClient, SkillReplyError
from tests.conftest import Network, start_service
from tests.integration.test_planner_service import assert_clear_of, restart_planner, zone_across_a_route

PLANNER_ENV = {"AGENTVLN_PLANNER_BODY_MODE": "velocity", "AGENTVLN_PLANNER_CONTROL_HZ": "10"}


@pytest.fixture(scope="module")
def services(network: Network, session: zenoh.Session, tmp_path_factory):
    logs = tmp_path_factory.mktemp("velocity")
    return [start_service(network, session, "sim", "sim", 6, logs / "sim.log",
                          env={"AGENTVLN_SIM_DEADMAN_S": "0.5", "AGENTVLN_SIM_PUBLISH_FRAMES": "true"}),
            start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            start_service(network, session, "planner", "planner", 3, logs / "planner.log", env=PLANNER_ENV)]


pytestmark = pytest.mark.usefixtures("services")


async def test_velocity_navigation_reaches_candidates(client: SkillClient) -> None:
    reached = tried = collisions = 0
    results = []
    for scene in ("apt1-000002", "apt1-500001"):
        await client.call("sim/reset", {"scene_id": scene}, timeout=20)
        perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
        for candidate in perceived["candidates"][:2]:
            result = await client.call("planner/navigate", {"point": candidate["world"][:2]}, timeout=120)
            tried += 1
            results.append(result)
            reached += result["reason"] == "reached"
            collisions += result["collisions"]
            await client.call("perception/perceive", {}, timeout=30)
    assert tried >= 3 and reached == tried and collisions == 0, results
    assert all(r["replan_failures"] == 0 for r in results), results


async def test_the_velocity_step_budget_is_a_distance(client: SkillClient) -> None:
    """max_steps means max_steps x forward_step metres travelled (not 10 Hz control ticks)."""
    task = await _far_navigation(client, max_steps=4)
    result = await asyncio.wait_for(task, 60)
    assert result["reason"] == "steps_exhausted" and "1.00 m budget" in result["detail"], result
    assert 1.0 <= result["path_length"] <= 1.0 + 0.4 ** 2 / (2 * 0.5) + 0.1  # plus the ramp down
    assert result["steps"] > 4 * 2  # far more control ticks than "steps"


async def test_stop_halts_a_velocity_body(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    far = max(perceived["candidates"], key=lambda c: c["distance"])
    task = asyncio.create_task(client.call("planner/navigate", {"waypoint": far}, timeout=120))
    await asyncio.sleep(1.5)
    await client.call("planner/stop", {}, timeout=10)
    result = await asyncio.wait_for(task, 10)
    assert result["reason"] == "cancelled"
    await asyncio.sleep(0.3)
    a = (await client.call("sim/truth", {}, timeout=20))["position"]
    await asyncio.sleep(0.6)
    b = (await client.call("sim/truth", {}, timeout=20))["position"]
    assert math.dist(a, b) < 0.01  # commanded to zero, and the deadman agrees


async def _far_navigation(client: SkillClient, events: list | None = None, **extra: int) -> asyncio.Task:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    far = max(perceived["candidates"], key=lambda c: c["distance"])
    return asyncio.create_task(client.call("planner/navigate", {"waypoint": far, **extra}, timeout=120,
                                           on_progress=events.append if events is not None else None))


async def test_the_map_grows_and_replans_succeed_while_driving(client: SkillClient) -> None:
    """The body publishes frames while it drives (drive_frame_hz), so perception's map follows it and the
    planner's replans (every replan_every ticks, beside the control loop) plan on a fresh map."""
    events: list = []
    task = await _far_navigation(client, events)
    frames = (await client.call("perception/map", {"png": False}, timeout=30))["frames"]
    result = await asyncio.wait_for(task, 120)
    grown = (await client.call("perception/map", {"png": False}, timeout=30))["frames"] - frames
    seconds = result["steps"] / 10
    assert result["reason"] == "reached", result
    assert seconds > 2 and grown >= seconds * 2  # frames at ~5 Hz while driving, none of them from perceive
    assert result["replans"] >= result["steps"] // 4 // 2 and result["replan_failures"] == 0
    assert len([e for e in events if "plan" in e.data]) >= 2


async def test_estop_halts_velocity_navigation_and_latches(client: SkillClient, session: zenoh.Session,
                                                           network: Network) -> None:
    task = await _far_navigation(client)
    await asyncio.sleep(1.5)
    moving = (await client.call("sim/observe", {}, timeout=20))["state"]
    assert moving["v"] != 0.0 or moving["omega"] != 0.0
    session.put(network.keys.estop, json.dumps({"engaged": True}), encoding="application/json")  # the key itself
    try:
        result = await asyncio.wait_for(task, 10)
        assert result["reason"] == "estop", result
        a = (await client.call("sim/truth", {}, timeout=20))["position"]
        await asyncio.sleep(0.6)
        b = (await client.call("sim/truth", {}, timeout=20))["position"]
        assert a == b  # stopped, and nothing drives it any more
        for skill, request_ in (("planner/navigate", {"point": [1.0, 1.0]}), ("planner/move", {"action": "left"}),
                                ("sim/drive", {"v": 0.2, "omega": 0.0})):
            with pytest.raises(SkillReplyError) as exc:
                await client.call(skill, request_, timeout=10)
            assert exc.value.code == "estop"
    finally:
        session.put(network.keys.estop, json.dumps({"engaged": False}), encoding="application/json")
        await asyncio.sleep(0.3)
    assert (await client.call("sim/drive", {"v": 0.0, "omega": 0.0}, timeout=10))["v"] == 0.0


@pytest.mark.last
async def test_velocity_navigation_keeps_out_of_keepout_zones(client: SkillClient, services, network: Network,
                                                              session: zenoh.Session, tmp_path) -> None:  # noqa: ANN001
    """Last: restarts the planner with a zone across its route; pure pursuit cuts corners, and the
    plan's margin and the braking check keep the disc out of the zone all the same."""
    start = await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    pose = {k: start["state"][k] for k in ("x", "y", "yaw")}
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    grid = await client.call("perception/map", {"raw": True, "png": False}, timeout=30)
    goals = [tuple(c["world"][:2]) for c in sorted(perceived["candidates"], key=lambda c: -c["distance"])]
    zone, goal = zone_across_a_route(grid, (pose["x"], pose["y"]), goals)
    services[2] = restart_planner(network, session, services[2], tmp_path / "planner-keepout.log",
                                  {**PLANNER_ENV, "AGENTVLN_PLANNER_KEEPOUT": json.dumps([zone])})
    await client.call("sim/reset", {"scene_id": "apt1-000002", "pose": pose}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    events: list = []
    result = await client.call("planner/navigate", {"point": list(goal)}, timeout=120, on_progress=events.append)
    assert result["reason"] == "reached" and result["collisions"] == 0, result
    plans = [e.data["plan"] for e in events if "plan" in e.data]
    assert len(plans) >= 2
    for plan in plans[1:]:
        assert_clear_of(zone, plan, "a replan")
    walked = (await client.call("sim/truth", {"trajectory": True}, timeout=20))["trajectory"]
    assert_clear_of(zone, walked, "the body's trajectory")


async def test_the_velocity_stream_moves_the_body_and_drops_what_a_hostile_peer_puts(
        client: SkillClient, session: zenoh.Session, network: Network, services) -> None:
    """The stream anyone on the network can put on: garbage and non-finite commands never move the body."""
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    key = network.keys.body_velocity
    start = (await client.call("sim/truth", {}, timeout=20))["position"]
    for bad in (b"not json", b'{"v": 1e999, "omega": 0, "seq": 1}', b'{"v": "fast", "omega": 0, "seq": 2}',
                b'{"v": 0.3, "omega": 0}', b"[" * 10_000):
        session.put(key, bad)
    await asyncio.sleep(0.6)  # more than the deadman: whatever slipped through would have moved it by now
    assert (await client.call("sim/truth", {}, timeout=20))["position"] == start
    began = time.monotonic()
    for seq in range(8):  # 0.8 s of a valid 10 Hz stream (longer on a busy machine: measured)
        session.put(key, json.dumps({"v": 0.3, "omega": 0.0, "seq": seq}))
        await asyncio.sleep(0.1)
    streamed = time.monotonic() - began
    moved = (await client.call("sim/truth", {}, timeout=20))["position"]
    assert 0.1 < math.dist(moved, start) <= 0.3 * (streamed + 0.5 + 0.3)  # + the deadman + three late ticks
    await asyncio.sleep(1.0)  # the deadman stops it once the stream goes quiet
    stopped = (await client.call("sim/truth", {}, timeout=20))["position"]
    await asyncio.sleep(0.5)
    assert (await client.call("sim/truth", {}, timeout=20))["position"] == stopped
    assert services[0].alive() and "malformed velocity command" in services[0].output()

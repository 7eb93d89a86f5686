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
            result = await client.call("planner/navigate", {"waypoint": candidate}, timeout=120)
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
    # unknown space, and a point goal (not a frontier): no passable cell near it, so no plan at all
    assert result["reason"] == "no_path" and result["steps"] == 0, result
    assert "goal_snap" in result["detail"] and result["path_length"] == 0.0
    assert (await _truth(client))["position"] == before["position"]


async def test_replans_follow_the_growing_map(client: SkillClient) -> None:
    """Each primitive publishes a frame, perception maps it, and every replan_every steps the planner plans
    again on the grown map: the map's frames grow, replans succeed, and the plans change."""
    task, events = await _start_long_navigation(client)
    frames_before = (await client.call("perception/map", {"png": False}, timeout=30))["frames"]
    result = await asyncio.wait_for(task, 120)
    frames_after = (await client.call("perception/map", {"png": False}, timeout=30))["frames"]
    assert result["steps"] >= 8 and result["replans"] >= result["steps"] // 4 - 1 and result["replan_failures"] == 0
    assert frames_after >= frames_before + result["steps"] // 2  # (perception maps the newest frame it has)
    plans = [e.data["plan"] for e in events if "plan" in e.data]
    assert len(plans) >= 2 and any(p != plans[0] for p in plans[1:])


@pytest.mark.parametrize(("request_", "code"), [
    ({"point": [1e6, 1e6]}, "goal_outside_map"),
    ({"candidate": 0}, "invalid_input"),  # ids are the brain's; the planner takes the waypoint itself
    ({"point": [1, 1], "frame_seq": 3}, "invalid_input"),
    ({"pixel": [320, 400]}, "invalid_input"),  # a pixel without the frame it is in
    ({"pixel": [320, 400], "frame_seq": 999_999}, "stale_frame"),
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
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    seen = (await client.call("perception/detect", {}, timeout=30))["objects"]  # the body has not moved since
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
    result = await client.call("planner/navigate", {"pixel": target["pixel"], "frame_seq": perceived["frame_seq"]},
                               timeout=60)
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
    task = asyncio.create_task(client.call("planner/navigate", {"waypoint": far}, timeout=120,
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


# -- keep-out zones (last: these restart the planner with AGENTVLN_PLANNER_KEEPOUT set) ----------------

RADIUS = 0.18  # the planner's robot_radius (and the simulator's agent_radius)


def _grid_of(reply: dict):  # noqa: ANN202
    import numpy as np

    from agentvln.services.planner.search import Grid

    cost = np.frombuffer(reply["costmap"]["data"], np.uint8).reshape(reply["costmap"]["shape"])
    return Grid(cost=cost, resolution=reply["resolution"], origin=tuple(reply["origin"]))


def zone_across_a_route(map_reply: dict, start: tuple[float, float],
                        goals: list[tuple[float, float]]) -> tuple[list[tuple[float, float]], tuple[float, float]]:
    """A 0.4 m square keep-out zone on the planner's route to one of ``goals`` that still leaves a way
    around it, and that goal."""
    from types import SimpleNamespace

    from agentvln.services.planner.search import KeepOut
    from agentvln.services.planner.settings import PlannerSettings
    from agentvln.services.planner.skills import _plan

    grid = _grid_of(map_reply)
    settings = PlannerSettings()
    for goal in goals:
        direct = _plan(SimpleNamespace(settings=settings, keepout=KeepOut([])), grid, start, goal, False)  # type: ignore[arg-type]
        if isinstance(direct, str):
            continue
        pts = [start, *direct]
        length = sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False))
        for fraction in (0.5, 0.35, 0.65):
            along, at = fraction * length, None
            for a, b in zip(pts, pts[1:], strict=False):
                if along <= math.dist(a, b):
                    t = along / max(math.dist(a, b), 1e-9)
                    at = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
                    break
                along -= math.dist(a, b)
            if at is None:
                continue
            zone = [(at[0] - 0.2, at[1] - 0.2), (at[0] + 0.2, at[1] - 0.2), (at[0] + 0.2, at[1] + 0.2),
                    (at[0] - 0.2, at[1] + 0.2)]
            zones = KeepOut([zone], RADIUS, settings.keepout_margin)
            if zones.distance(start) < 1.0 or zones.distance(goal) < 1.0:
                continue
            around = _plan(SimpleNamespace(settings=settings, keepout=zones), grid, start, goal, False)  # type: ignore[arg-type]
            if isinstance(around, list) and around[-1] == goal:
                return zone, goal
    raise AssertionError("no route with room for a keep-out zone beside it")


def restart_planner(network: Network, session: zenoh.Session, old: Proc, log, env: dict[str, str]) -> Proc:  # noqa: ANN001
    from tests.conftest import live_skill_count
    from tests.support import wait_for

    old.stop()
    wait_for(lambda: live_skill_count(session, network.keys, "planner") == 0, 20, "the old planner to leave")
    return start_service(network, session, "planner", "planner", 3, log, env=env)


def assert_clear_of(zone: list[tuple[float, float]], points: list, what: str) -> float:
    from agentvln.services.planner.search import KeepOut

    zones = KeepOut([zone], RADIUS)
    pts = [tuple(p[:2]) for p in points]
    least = min(zones.segment_distance(a, b) for a, b in zip(pts, pts[1:], strict=False)) if len(pts) > 1 \
        else zones.distance(pts[0])
    assert least >= RADIUS, f"{what} comes {least:.3f} m from the zone: the disc (radius {RADIUS}) would overlap it"
    return least


async def test_keepout_zones_are_never_entered(client: SkillClient, services: list[Proc], network: Network,
                                               session: zenoh.Session, tmp_path) -> None:
    """A zone put across the route the planner takes without it: the plans (replans included) and the
    body's trajectory keep the disc out of it; a goal inside it is refused; `move` stops before it."""
    start = await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    pose = {k: start["state"][k] for k in ("x", "y", "yaw")}
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    grid = await client.call("perception/map", {"raw": True, "png": False}, timeout=30)
    goals = [tuple(c["world"][:2]) for c in sorted(perceived["candidates"], key=lambda c: -c["distance"])]
    zone, goal = zone_across_a_route(grid, (pose["x"], pose["y"]), goals)
    services[2] = restart_planner(network, session, services[2], tmp_path / "planner-keepout.log",
                                  {"AGENTVLN_PLANNER_KEEPOUT": json.dumps([zone])})
    try:
        await _keep_out(client, pose, zone, goal)
    finally:  # the module's other tests, in whatever order they run, get a planner without the zone
        services[2] = restart_planner(network, session, services[2], tmp_path / "planner.log", {})


async def _keep_out(client: SkillClient, pose: dict, zone: list[tuple[float, float]], goal: tuple) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002", "pose": pose}, timeout=20)
    await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    events: list = []
    result = await client.call("planner/navigate", {"point": list(goal)}, timeout=120, on_progress=events.append)
    assert result["reason"] == "reached" and result["collisions"] == 0, result
    plans = [e.data["plan"] for e in events if "plan" in e.data]
    assert len(plans) >= 2 and result["replans"] >= 1
    assert_clear_of(zone, [(pose["x"], pose["y"]), *plans[0]], "the first plan")
    for plan in plans[1:]:
        assert_clear_of(zone, plan, "a replan")
    walked = (await client.call("sim/truth", {"trajectory": True}, timeout=20))["trajectory"]
    assert_clear_of(zone, walked, "the body's trajectory")

    centre = (sum(x for x, _ in zone) / 4, sum(y for _, y in zone) / 4)
    before = (await _truth(client))["position"]
    with pytest.raises(SkillReplyError) as exc:
        await client.call("planner/navigate", {"point": list(centre)}, timeout=30)
    assert exc.value.code == "goal_in_keepout" and "keep-out" in exc.value.detail
    assert (await _truth(client))["position"] == before

    # facing the zone from 0.6 m (edge to centre), `move forward` stops before the disc would touch it
    from agentvln.services.planner.search import KeepOut

    zones = KeepOut([zone], RADIUS)
    clear = [p for p in walked if 0.55 <= zones.distance(tuple(p[:2])) <= 0.75]
    assert clear, "the walk never passed 0.55-0.75 m from the zone"
    x, y = clear[0][:2]
    yaw = math.atan2(centre[1] - y, centre[0] - x)
    await client.call("sim/reset", {"scene_id": "apt1-000002", "pose": {"x": x, "y": y, "yaw": yaw}}, timeout=20)
    await asyncio.sleep(0.3)  # the planner has the new body state
    moved = await client.call("planner/move", {"action": "forward", "count": 6}, timeout=30)
    assert moved["reason"] == "keepout" and moved["executed"] < 6, moved
    walked = (await client.call("sim/truth", {"trajectory": True}, timeout=20))["trajectory"]
    assert_clear_of(zone, walked, "the move")

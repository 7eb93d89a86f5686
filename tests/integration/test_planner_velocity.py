"""The planner in velocity mode (how it drives a real robot), against the simulator's `drive`."""

from __future__ import annotations

import asyncio
import math

import pytest
import zenoh

from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service


@pytest.fixture(scope="module")
def services(network: Network, session: zenoh.Session, tmp_path_factory):
    logs = tmp_path_factory.mktemp("velocity")
    return [start_service(network, session, "sim", "sim", 6, logs / "sim.log",
                          env={"AGENTVLN_SIM_DEADMAN_S": "0.5", "AGENTVLN_SIM_PUBLISH_FRAMES": "true"}),
            start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            start_service(network, session, "planner", "planner", 3, logs / "planner.log",
                          env={"AGENTVLN_PLANNER_BODY_MODE": "velocity", "AGENTVLN_PLANNER_MAX_STEPS": "600",
                               "AGENTVLN_PLANNER_CONTROL_HZ": "10"})]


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


async def test_stop_halts_a_velocity_body(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    far = max(perceived["candidates"], key=lambda c: c["distance"])
    task = asyncio.create_task(client.call("planner/navigate", {"candidate": far["id"]}, timeout=120))
    await asyncio.sleep(1.5)
    await client.call("planner/stop", {}, timeout=10)
    result = await asyncio.wait_for(task, 10)
    assert result["reason"] == "cancelled"
    await asyncio.sleep(0.3)
    a = (await client.call("sim/truth", {}, timeout=20))["position"]
    await asyncio.sleep(0.6)
    b = (await client.call("sim/truth", {}, timeout=20))["position"]
    assert math.dist(a, b) < 0.01  # commanded to zero, and the deadman agrees

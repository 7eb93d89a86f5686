"""The official execution mode end to end: a brain with ``execution: official`` on the replay backend
drives the real sim, perception and planner (services/brain/README.md, "Execution modes")."""

from __future__ import annotations

import pytest
import zenoh

from agentvln.shared.contracts.brain import DecisionRecord, EventList, MoveCall, NavigateCall
from agentvln.shared.contracts.planner import MoveRequest
from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service
from tests.support import wait_task


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, tmp_path_factory) -> dict:
    logs = tmp_path_factory.mktemp("official")
    return {
        "sim": start_service(network, session, "sim", "sim", 6, logs / "sim.log"),
        "perception": start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
        "planner": start_service(network, session, "planner", "planner", 3, logs / "planner.log"),
        "brain": start_service(network, session, "brain", "brain", 4, logs / "brain.log",
                               env={"AGENTVLN_BRAIN_BACKEND": "replay", "AGENTVLN_BRAIN_EXECUTION": "official"}),
    }


pytestmark = pytest.mark.usefixtures("stack")


async def test_official_execution_of_sequences_out_of_image_pixels_and_the_stop_rule(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=30)
    near_floor = "<target> (320, 470)"  # about 1.2 m ahead on the floor: each bounded navigate gets near it
    script = ["<action> TURN_LEFT FORWARD FORWARD",  # executed whole: left 1, forward 2
              "<frontiers_coord> (320, 900)",  # below the image: the official floor-ray back-projection
              near_floor, near_floor, near_floor,  # three close targets: drive to the last and STOP
              "<action> TURN_RIGHT TURN_RIGHT"]  # never asked for
    task = await client.call("brain/submit", {"instruction": "Turn, go ahead and stop on the floor in front.",
                                              "options": {"replay": script}}, timeout=10)
    done = await wait_task(client, task["task_id"], timeout=300)
    reply = await client.call("brain/events", {"task_id": task["task_id"]}, output=EventList, timeout=30)
    records = [e.data for e in reply.events if e.kind == "decision"]
    assert all(isinstance(r, DecisionRecord) and r.execution and r.execution.mode == "official" for r in records)
    assert done["state"] == "succeeded" and done["reason"] == "stop", (done, [r.execution for r in records])
    assert done["decisions"] == 5 and [r.raw for r in records] == script[:5]
    sequence = records[0].execution
    assert [c.call.arguments for c in sequence.calls if isinstance(c.call, MoveCall)][:2] == [
        MoveRequest(action="left", count=1), MoveRequest(action="forward", count=2)]
    below = records[1].execution
    assert below.goal_source == "floor_ray" and isinstance(below.calls[0].call, NavigateCall)
    assert below.calls[0].call.arguments.point is not None
    for record in records[1:]:  # the model is asked again after plan_interval primitives at most
        for c in record.execution.calls:
            if c.why != "stop_rule" and isinstance(c.call, NavigateCall):
                assert c.call.arguments.max_steps == 4 and c.call.arguments.goal_radius == 0.5
    rule = records[-1].execution.stop_rule
    assert rule is not None and rule.fired and rule.arrived and len(rule.points) == 3
    assert [len(r.execution.stop_rule.points) for r in records] == [0, 0, 1, 2, 3]  # a waypoint is no target
    assert [r.execution.stop_rule.fired for r in records] == [False] * 4 + [True]
    assert records[-1].execution.calls[-1].why == "stop_rule"
    assert all(getattr(c.result, "plan", None) is None and getattr(c.result, "state", None) is None
               for r in records for c in r.execution.calls)  # slim: the event's result keeps the first whole

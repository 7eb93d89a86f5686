"""The brain with the transformers backend (a tiny random Qwen2.5-VL) through the whole loop."""

from __future__ import annotations

import asyncio
import time

import pytest
import zenoh

from agentvln.shared.messages import TaskEvent
from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service




@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, tmp_path_factory) -> dict:
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    model = build_tiny_qwen(tmp_path_factory.mktemp("tiny-qwen"))
    logs = tmp_path_factory.mktemp("brain-tf")
    env = {"AGENTVLN_BRAIN_BACKEND": "transformers", "AGENTVLN_BRAIN_MODEL_PATH": str(model),
           "AGENTVLN_BRAIN_DEVICE": "cpu", "AGENTVLN_BRAIN_MAX_DECISIONS": "3"}
    return {"sim": start_service(network, session, "sim", "sim", 6, logs / "sim.log"),
            "perception": start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            "planner": start_service(network, session, "planner", "planner", 3, logs / "planner.log"),
            "brain": start_service(network, session, "brain", "brain", 4, logs / "brain.log", env=env)}


pytestmark = pytest.mark.usefixtures("stack")


async def test_a_task_runs_decisions_with_the_tiny_model(client: SkillClient, session: zenoh.Session,
                                                         network: Network) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    events: list[TaskEvent] = []
    sub = session.declare_subscriber(network.keys.all_task_events,
                                     lambda s: events.append(TaskEvent.model_validate_json(s.payload.to_bytes())))
    try:
        await asyncio.sleep(0.3)
        task = await client.call("brain/submit", {"instruction": "Walk past the sofa and stop by the plant."},
                                 timeout=10)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            done = await client.call("brain/get", {"task_id": task["task_id"]}, timeout=10)
            if done["state"] not in ("queued", "running"):
                break
            await asyncio.sleep(0.3)
        await asyncio.sleep(0.3)
    finally:
        sub.undeclare()
    assert done["decisions"] >= 1 and done["reason"] in ("stop", "budget: decisions")
    decisions = [e for e in events if e.task_id == task["task_id"] and e.kind == "decision"]
    assert decisions and all(isinstance(e.data["raw"], str) for e in decisions)
    assert all(e.data["latency"]["policy_s"] > 0 for e in decisions)  # the model really ran
    assert all(e.data["parsed"]["kind"] in {"stop", "waypoint", "target", "actions", "unknown", "fail"}
               for e in decisions)

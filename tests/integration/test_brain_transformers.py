"""The brain with the transformers backend (a tiny random Qwen2.5-VL) through the whole loop."""

from __future__ import annotations


import pytest
import zenoh

from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service
from tests.support import TaskEvents, wait_task




@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, tmp_path_factory) -> dict:
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    model = build_tiny_qwen(tmp_path_factory.mktemp("tiny-qwen"))
    logs = tmp_path_factory.mktemp("brain-tf")
    env = {"AGENTVLN_BRAIN_BACKEND": "transformers", "AGENTVLN_BRAIN_MODEL_PATH": str(model),
           "AGENTVLN_BRAIN_DEVICE": "cpu", "AGENTVLN_BRAIN_MAX_DECISIONS": "3", "AGENTVLN_BRAIN_VISION_CACHE_FRAMES": "7"}
    return {"sim": start_service(network, session, "sim", "sim", 6, logs / "sim.log"),
            "perception": start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            "planner": start_service(network, session, "planner", "planner", 3, logs / "planner.log"),
            "brain": start_service(network, session, "brain", "brain", 4, logs / "brain.log", env=env)}


pytestmark = pytest.mark.usefixtures("stack")


async def test_a_task_runs_decisions_with_the_tiny_model(client: SkillClient, session: zenoh.Session,
                                                         network: Network) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    with TaskEvents(session, network.keys, network.settings()) as events:
        task = await client.call("brain/submit", {"instruction": "Walk past the sofa and stop by the plant."},
                                 timeout=10)
        done = await wait_task(client, task["task_id"])
    assert done["decisions"] >= 1 and done["reason"] in ("stop", "budget: decisions")
    decisions = [e for e in events if e.task_id == task["task_id"] and e.kind == "decision"]
    assert decisions and all(isinstance(e.data.raw, str) for e in decisions)
    assert all(e.data.latency.policy_s > 0 for e in decisions)  # the model really ran
    calls = [e.data.policy_call for e in decisions]
    assert all(c.cache.max_frames == 7 for c in calls)  # the setting reaches the backend
    assert calls[0].encoded == calls[0].images == 1
    if len(calls) >= 3:  # the oldest history frame was encoded (at the history budget) the decision before
        assert calls[2].encoded < calls[2].images and calls[2].cache.hits >= 1, calls
    assert all(e.data.parsed.kind in {"stop", "waypoint", "target", "actions", "unknown", "fail"}
               for e in decisions)

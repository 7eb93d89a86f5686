"""The brain as a process over the whole stack: oracle and replay tasks, events, queue, cancel, failures."""

from __future__ import annotations

import asyncio

import signal
from pathlib import Path

import pytest
import zenoh

from agentvln.services.sim.episodes import generate_split, save_episodes
from agentvln.shared.skills import SkillClient, SkillInputRejected, SkillReplyError
from tests.conftest import Network, start_service
from tests.support import TaskEvents, wait_task


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("episodes") / "val_unseen.json.gz"
    eps = [e for _, es in generate_split("val_unseen", 3, 2) for e in es]
    save_episodes(path, eps)
    return path, eps


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, episodes, tmp_path_factory) -> dict:
    logs = tmp_path_factory.mktemp("brain")
    return {
        "sim": start_service(network, session, "sim", "sim", 6, logs / "sim.log",
                             env={"AGENTVLN_SIM_EPISODES_FILE": str(episodes[0])}),
        "perception": start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
        "planner": start_service(network, session, "planner", "planner", 3, logs / "planner.log"),
        "brain": start_service(network, session, "brain", "brain", 4, logs / "brain.log",
                               env={"AGENTVLN_BRAIN_BACKEND": "oracle"}),
    }


pytestmark = pytest.mark.usefixtures("stack")




async def test_the_oracle_brain_completes_episodes(client: SkillClient, episodes, session: zenoh.Session,
                                                   network: Network) -> None:
    _, eps = episodes
    successes = 0
    with TaskEvents(session, network.keys, network.settings()) as events:
        for episode in eps:
            await client.call("sim/reset", {"episode_id": episode.episode_id}, timeout=20)
            task = await client.call("brain/submit", {"instruction": episode.instruction.instruction_text,
                                                      "episode_id": str(episode.episode_id)}, timeout=10)
            done = await wait_task(client, task["task_id"])
            truth = await client.call("sim/truth", {}, timeout=20)
            successes += done["state"] == "succeeded" and done["reason"] == "stop" and truth["within_success"]
    assert successes >= len(eps) - 1, successes
    mine = [e for e in events if e.task_id == task["task_id"]]
    assert [e.seq for e in mine] == list(range(len(mine)))
    assert mine[0].kind == "state" and mine[0].message == "started" and mine[-1].message == "stop"
    decisions = [e for e in mine if e.kind == "decision"]
    assert decisions and all(e.data.raw and e.data.parsed and e.data.latency for e in decisions)
    assert all(e.data.call and e.data.result for e in decisions[:-1])  # each moved, and said how it went
    assert decisions[-1].data.parsed.kind == "stop" and decisions[-1].data.call is None


async def test_the_rules_brain_looks_around_and_explores(client: SkillClient, episodes, session: zenoh.Session,
                                                        network: Network) -> None:
    _, eps = episodes
    with TaskEvents(session, network.keys, network.settings()) as events:
        await client.call("sim/reset", {"episode_id": eps[0].episode_id}, timeout=20)
        task = await client.call("brain/submit", {"instruction": eps[0].instruction.instruction_text,
                                                  "options": {"backend": "rules", "max_steps": 120}}, timeout=10)
        done = await wait_task(client, task["task_id"])
    assert done["reason"] in ("stop", "budget: steps"), done["reason"]
    raws = [e.data.raw for e in events if e.task_id == task["task_id"] and e.kind == "decision"]
    assert raws[:6] == ["<action> TURN_LEFT TURN_LEFT TURN_LEFT TURN_LEFT"] * 6 or raws[-1] == "STOP"


async def test_replayed_outputs_drive_every_stage(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    script = ["<action> TURN_LEFT TURN_LEFT", "complete nonsense", "<frontiers_coord> (1, 1)", "STOP"]
    task = await client.call("brain/submit", {"instruction": "Look around, then stop.", "options": {"replay": script}},
                             timeout=10)
    done = await wait_task(client, task["task_id"])
    assert done["state"] == "succeeded" and done["decisions"] == 4
    assert done["steps"] >= 3  # two turns and the fallback FORWARD, plus whatever navigate did


async def test_tasks_queue_and_cancel(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    long = ["<action> TURN_LEFT"] * 200
    first = await client.call("brain/submit", {"instruction": "spin", "options": {"replay": long}}, timeout=10)
    second = await client.call("brain/submit", {"instruction": "stop", "options": {"replay": ["STOP"]}}, timeout=10)
    await asyncio.sleep(1.0)
    assert (await client.call("brain/get", {"task_id": second["task_id"]}, timeout=10))["state"] == "queued"
    # a queued task has no events yet, and is still known (the gateway's catch-up asks for them)
    waiting = await client.call("brain/events", {"task_id": second["task_id"]}, timeout=10)
    assert waiting["task"]["state"] == "queued" and waiting["events"] == []
    await client.call("brain/cancel", {"task_id": first["task_id"]}, timeout=10)
    assert (await wait_task(client, first["task_id"]))["state"] == "cancelled"
    assert (await wait_task(client, second["task_id"]))["state"] == "succeeded"
    listed = await client.call("brain/list", {}, timeout=10)
    assert {first["task_id"], second["task_id"]} <= {t["task_id"] for t in listed["tasks"]}


@pytest.mark.parametrize(("skill", "request_", "code"), [
    ("brain/submit", {"instruction": ""}, "invalid_input"),
    ("brain/submit", {"instruction": "  \n "}, "invalid_input"),  # blank: refused (a real one is kept verbatim)
    ("brain/submit", {}, "invalid_input"),
    ("brain/get", {"task_id": "nope"}, "unknown_task"),
    ("brain/cancel", {"task_id": "nope"}, "unknown_task"),
])
async def test_bad_requests(client: SkillClient, skill: str, request_: dict, code: str) -> None:
    with pytest.raises((SkillReplyError, SkillInputRejected)) as exc:
        await client.call(skill, request_, timeout=10)
    assert exc.value.code == code


async def test_a_skill_dying_mid_task_ends_it_and_the_brain_serves_on(client: SkillClient, stack: dict,
                                                                     network: Network, session: zenoh.Session,
                                                                     tmp_path: Path) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    task = await client.call("brain/submit", {"instruction": "spin", "options": {"replay": ["<action> TURN_LEFT"] * 300}},
                             timeout=10)
    while (await client.call("brain/get", {"task_id": task["task_id"]}, timeout=10))["decisions"] < 2:
        await asyncio.sleep(0.1)  # killed mid-task: after the brain has moved the body through the planner
    stack["planner"].popen.send_signal(signal.SIGKILL)
    from tests.conftest import live_skill_count
    from tests.support import wait_for

    def new_planner() -> None:
        stack["planner"].stop()
        wait_for(lambda: live_skill_count(session, network.keys, "planner") == 0, 20, "the killed planner to leave")
        stack["planner"] = start_service(network, session, "planner", "planner", 3, tmp_path / "planner.log")

    try:
        done = await wait_task(client, task["task_id"], timeout=60)
        assert done["state"] == "failed" and "planner/move" in done["reason"] and "did not answer" in done["reason"]
        after = await client.call("brain/submit", {"instruction": "stop", "options": {"replay": ["STOP"]}}, timeout=10)

        async def told() -> list[str]:
            got = await client.call("brain/events", {"task_id": after["task_id"]}, timeout=10)
            return [e["message"] for e in got["events"]]

        async with asyncio.timeout(30):  # no planner: the next task waits for one instead of failing at once
            while not any(m.startswith("waiting for planner/navigate") for m in await told()):
                await asyncio.sleep(0.1)
        new_planner()
        assert (await wait_task(client, after["task_id"]))["state"] == "succeeded"
        assert any(m.startswith("services live after") for m in await told())
        assert stack["brain"].alive()
    finally:  # a planner again for the module's other tests, whichever run after this one
        if not stack["planner"].alive():
            new_planner()

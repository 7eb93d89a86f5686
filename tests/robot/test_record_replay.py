"""A simulator episode recorded to MCAP replays through the full stack, and the brain decides the same.

Real processes throughout: router, sim, perception, planner, rules brain and `agentvln record`;
then the same services on `agentvln replay` (step mode) instead of the sim.
"""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agentvln.services.robot.mcap_log import McapRecorder, mcap_summary, read_mcap
from agentvln.services.robot.recording import Topics, write_frame
from agentvln.services.sim.episodes import generate_split, save_episodes
from agentvln.shared.contracts.body import BodyCommand
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame
from agentvln.shared.skills import SkillClient, SkillReplyError
from tests.conftest import Network, start_service
from tests.support import AGENTVLN, TaskEvents, run_cli, wait_for, wait_task

MAX_STEPS = 100  # primitives: several decisions, waypoints among them; keeps the test short


def _decisions(events: list, task_id: str) -> list[tuple[str, str]]:
    return [(e.data.stage, e.data.raw) for e in events if e.task_id == task_id and e.kind == "decision"]


async def _run_task(client: SkillClient, session: zenoh.Session, network: Network, instruction: str,
                    episode_id: str) -> tuple[dict, list[tuple[str, str]]]:
    with TaskEvents(session, network.keys, network.settings()) as events:
        task = await client.call("brain/submit", {"instruction": instruction, "episode_id": episode_id,
                                                  "options": {"max_steps": MAX_STEPS}}, timeout=10)
        done = await wait_task(client, task["task_id"], timeout=240)
    return done, _decisions(events, task["task_id"])


def _stack(network: Network, session: zenoh.Session, logs: Path, body: str, tag: str) -> list:
    env = {"AGENTVLN_PERCEPTION_BODY": body, "AGENTVLN_PLANNER_BODY": body, "AGENTVLN_BRAIN_BODY": body,
           "AGENTVLN_BRAIN_BACKEND": "rules"}
    return [
        start_service(network, session, "perception", "perception", 5, logs / f"perception-{tag}.log", env=env),
        start_service(network, session, "planner", "planner", 3, logs / f"planner-{tag}.log", env=env),
        start_service(network, session, "brain", "brain", 5, logs / f"brain-{tag}.log", env=env),
    ]


async def test_a_recorded_episode_replays_with_the_same_decisions(network: Network, session: zenoh.Session,
                                                                  client: SkillClient, tmp_path: Path) -> None:
    episodes = tmp_path / "episodes.json.gz"
    eps = [e for _, es in generate_split("val_unseen", 1, 1) for e in es]
    save_episodes(episodes, eps)
    episode = eps[0]
    instruction, episode_id = episode.instruction.instruction_text, str(episode.episode_id)
    recording = tmp_path / "episode.mcap"

    sim = start_service(network, session, "sim", "sim", 6, tmp_path / "sim.log",
                        env={"AGENTVLN_SIM_EPISODES_FILE": str(episodes), "AGENTVLN_SIM_PUBLISH_INSTANCES": "1"})
    await client.call("sim/reset", {"episode_id": episode.episode_id}, timeout=20)
    services = _stack(network, session, tmp_path, "sim", "live")
    recorder = network.start([AGENTVLN, "record", str(recording)], tmp_path / "record.log")
    wait_for(lambda: "recording" in recorder.output() or not recorder.alive(), 20, "the recorder to start")
    await client.call("sim/reset", {"episode_id": episode.episode_id}, timeout=20)  # a first frame + categories
    live, live_decisions = await _run_task(client, session, network, instruction, episode_id)
    assert recorder.stop(signal.SIGINT) == 0, recorder.output()
    for proc in [*services, sim]:
        proc.stop()
    assert len(live_decisions) >= 3 and any(stage == "global" for stage, _ in live_decisions), live_decisions

    summary = mcap_summary(recording)
    for topic in (Topics.COLOR, Topics.DEPTH, Topics.CAMERA_INFO, Topics.INSTANCES, Topics.TF, Topics.ODOM,
                  Topics.FRAME, Topics.BODY_COMMAND, Topics.TASK_EVENTS, Topics.CATEGORIES):
        assert summary.topics.get(topic) is not None and summary.topics[topic].count > 0, topic
    recorded_events = [m.json() for m in read_mcap(recording, [Topics.TASK_EVENTS])]
    assert any(e["event"].get("kind") == "decision" for e in recorded_events)

    replay = network.start([AGENTVLN, "replay", str(recording)], tmp_path / "replay.log")
    wait_for(lambda: _live(session, network, "replay") >= 5 or not replay.alive(), 30, "the replay body")
    services = _stack(network, session, tmp_path, "replay", "replay")
    done, replay_decisions = await _run_task(client, session, network, instruction, episode_id)
    status = await client.call("replay/status", {}, timeout=5)
    assert replay_decisions == live_decisions
    assert status["divergences"] == 0, status
    assert status["commands_replayed"] >= len(live_decisions) - 1, status
    assert status["commands_replayed"] == status["commands_recorded"] or done["reason"] == live["reason"]
    for proc in services:
        proc.stop()
    replay.stop()


def _live(session: zenoh.Session, network: Network, service: str) -> int:
    replies = session.liveliness().get(f"{network.keys.prefix}/alive/{service}/**", timeout=1.0)
    return sum(1 for r in replies if r.ok is not None)


def test_replay_refuses_what_is_not_a_recording(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    result = run_cli("replay", str(junk), timeout=30)
    assert result.returncode == 1 and "cannot replay" in result.stderr and "Traceback" not in result.stderr
    info = run_cli("replay", str(junk), "--info", timeout=30)
    assert info.returncode == 2 and "Traceback" not in info.stderr


async def test_replay_steps_through_recorded_commands_and_rejects_bad_requests(
        network: Network, session: zenoh.Session, client: SkillClient, tmp_path: Path) -> None:
    path = tmp_path / "three.mcap"
    k = CameraIntrinsics.from_hfov(64, 48, 90)
    with McapRecorder(path) as rec:
        rec.write_json(Topics.BODY_COMMAND, 1, BodyCommand(seq=1, stamp=99.0, kind="act", request={"action": "left"},
                                                           result={"moved": 0, "turned": 15, "collided": False}),
                       "agentvln.BodyCommand")  # before the first frame: already part of it
        for i in range(3):
            frame = RGBDFrame(seq=i + 1, stamp=100.0 + i, intrinsics=k, pose=Pose(position=(i * 0.25, 0.0, 1.25)),
                              rgb=np.full((48, 64, 3), i, np.uint8), depth=np.ones((48, 64), np.float32))
            write_frame(rec, frame, 10 + 10 * i)
            if i < 2:
                rec.write_json(Topics.BODY_COMMAND, 15 + 10 * i, BodyCommand(
                    seq=i + 2, stamp=100.5 + i, kind="act", request={"action": "forward"},
                    result={"moved": 0.25, "turned": 0.0, "collided": i == 1}), "agentvln.BodyCommand")
    proc = network.start([AGENTVLN, "replay", str(path)], tmp_path / "three.log")
    wait_for(lambda: _live(session, network, "replay") >= 5 or not proc.alive(), 30, "the replay body")
    got = await client.call("replay/observe", {}, timeout=5)
    assert got["frame"]["seq"] == 1
    first = await client.call("replay/act", {"action": "forward"}, timeout=5)
    assert first["moved"] == 0.25 and not first["collided"]
    assert (await client.call("replay/observe", {}, timeout=5))["frame"]["seq"] == 2
    assert (await client.call("replay/observe", {"seq": 1}, timeout=5))["frame"]["seq"] == 1  # the one before
    assert "depth" not in (await client.call("replay/observe", {"depth": False}, timeout=5))["frame"]
    with pytest.raises(SkillReplyError) as err:
        await client.call("replay/observe", {"seq": 3}, timeout=5)  # not reached yet
    assert err.value.code == "stale_frame"
    second = await client.call("replay/act", {"action": "left"}, timeout=5)  # not what was recorded
    assert second["collided"]  # the recorded body's answer, whatever was asked
    status = await client.call("replay/status", {}, timeout=5)
    assert (status["frame"], status["commands_replayed"], status["divergences"]) == (2, 3, 1), status
    with pytest.raises(SkillReplyError) as err:
        await client.call("replay/act", {"action": "forward"}, timeout=5)
    assert err.value.code == "end_of_recording"
    rewound = await client.call("replay/seek", {"frame": 0}, timeout=5)
    assert rewound["frame"] == 0 and rewound["divergences"] == 0
    for bad, code in (({"frame": 5}, "bad_frame"), ({"frame": -1}, None)):
        with pytest.raises(SkillReplyError) as err:
            await client.call("replay/seek", bad, timeout=5)
        assert code is None or err.value.code == code
    with pytest.raises(SkillReplyError) as err:
        await client.call("replay/observe", {"instances": True}, timeout=5)
    assert err.value.code == "no_instances"
    assert proc.alive()
    proc.stop()

"""AgentVLN-Instruct from expert rollouts: schema v3 on disk, the official contract, audit, the chat
export round-tripping through the brain's parsers, resuming."""

from __future__ import annotations

import copy
import gzip
import json
from pathlib import Path

import cv2
import lmdb
import numpy as np
import pytest

from agentvln.dataset.schema import COLUMNS, VISIBILITY_MAP, output_mode, samples, validate
from agentvln.services.brain.dialects.agentvln import parse
from agentvln.services.brain.dialects.tools import parse_tool_call
from tests.support import run_cli

# the module's dataset is built in the first test's setup (up to its own 300 s bound): on a loaded
# machine that outlasts the suite's 120 s per test
pytestmark = pytest.mark.timeout(420)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dataset") / "instruct"
    done = run_cli("dataset", "build", "--out", str(out), "--scenes", "1", "--per-scene", "3", "--perturb", "0.1",
                   timeout=300)
    assert done.returncode == 0, done.stderr
    return out


def load(out: Path) -> dict:
    return json.loads((out / "exploration_data.json").read_text())


def test_schema_v3_on_disk(dataset: Path) -> None:
    data = load(dataset)
    assert data["schema_version"] == 3 and data["visibility_map"] == VISIBILITY_MAP
    assert {"waypoint_radius_m", "stop_radius_m", "trajectory_sample_interval_m", "actuation_noise_factor"} <= \
        data["generation_config"].keys()
    assert json.loads(gzip.decompress((dataset / "exploration_data.json.gz").read_bytes())) == data
    task = data["tasks"][0]
    assert {"scene_id", "task_id", "instruction", "total_steps", "goal_world", "termination_reason", "success",
            "final_geodesic_distance", "floors", *COLUMNS} <= task.keys()
    assert all(len(task[c]) == task["total_steps"] for c in COLUMNS)
    env = lmdb.open(str(dataset / f"{task['scene_id']}.lmdb"), readonly=True, lock=False)
    with env.begin() as txn:
        keys = [k.decode() for k, _ in txn.cursor()]
        jpeg = txn.get(f"{task['task_id']}/rgb/step_0000".encode())
    env.close()
    assert f"{task['task_id']}/rgb/step_{task['total_steps'] - 1:04d}" in keys
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (480, 640, 3)


def test_the_expert_succeeds_and_the_contract_holds(dataset: Path) -> None:
    data = load(dataset)
    assert all(t["success"] and t["termination_reason"] == "reached_goal" for t in data["tasks"])
    assert validate(data) == []
    assert run_cli("dataset", "validate", str(dataset)).returncode == 0
    perturbed = sum(sum(t["perturbed"]) for t in data["tasks"])
    assert perturbed > 0  # off-path perturbations happened, so self-correction samples exist


def test_validate_catches_contract_violations(dataset: Path, tmp_path: Path) -> None:
    data = load(dataset)
    broken = copy.deepcopy(data)
    t = broken["tasks"][0]
    t["actions"][0] = 7
    t["trajectory_pixel"].append(None)
    broken["tasks"][1]["actions"][-1] = 1  # a success without its STOP
    errors = validate(broken)
    assert any("column lengths differ" in e for e in errors) and any("exactly one STOP" in e for e in errors)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(broken))
    done = run_cli("dataset", "validate", str(path))
    assert done.returncode == 1 and "contract violation" in done.stderr
    path.write_text("{not json")
    assert run_cli("dataset", "validate", str(path)).returncode == 2


def test_audit_counts_match_the_labels(dataset: Path) -> None:
    data = load(dataset)
    modes: dict[str, int] = {}
    for task in data["tasks"]:
        for s in samples(task):
            modes[s["mode"]] = modes.get(s["mode"], 0) + 1
    done = run_cli("dataset", "audit", str(dataset))
    report = json.loads(done.stdout)
    assert report["modes"] == modes and report["samples"] == sum(modes.values())
    assert modes["stop"] == len(data["tasks"]) and modes.get("waypoint", 0) + modes.get("target", 0) > 0
    assert 0.5 <= report["candidate_recall_at_5"] <= 1.0 and report["label_conflicts"] == 0


def test_stage_routing_and_chunks() -> None:
    def task(actions: list, endpoint: list, pixel: list, cand: list) -> dict:
        n = len(actions)
        return {"actions": actions, "floor_transition": [False] * n, "trajectory_is_endpoint": endpoint,
                "trajectory_pixel": pixel, "trajectory_status": [0 if p else 1 for p in pixel],
                "expert_candidate_indices": cand, "pixel_coords": [[[5, 5]]] * n, "visibility_status": [[0]] * n}

    t = task([2, 2, 2, 2, 2, 1, 1, 0], [False] * 6 + [True, False], [None] * 6 + [[3, 4], None],
             [None] * 5 + [0, 0, None])
    assert [output_mode(t, i) for i in range(8)] == ["action"] * 5 + ["waypoint", "target", "stop"]
    assert [(s["mode"], len(s.get("actions", []))) for s in samples(t)] == [
        ("action", 4), ("action", 1), ("waypoint", 0), ("target", 0), ("stop", 0)]


@pytest.mark.parametrize("dialect", ["agentvln", "tools"])
def test_the_chat_export_round_trips_through_the_brains_parsers(dataset: Path, tmp_path: Path, dialect: str) -> None:
    out = tmp_path / dialect
    done = run_cli("dataset", "export", str(dataset), "--out", str(out), "--dialect", dialect)
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]
    data = load(dataset)
    questions = 0  # the tools dialect exports a QD-PCoT sample as two records: the question, then the answer
    if dialect == "tools":
        questions = sum(1 for t in data["tasks"] for s in samples(t)
                        if s["mode"] == "target" and (t.get("qd_pcot") or [None] * (s["step"] + 1))[s["step"]])
    assert len(records) == sum(len(samples(t)) for t in data["tasks"]) + questions
    assert sum(r["mode"] == "question" for r in records) == questions
    for r in records:
        user, answer = r["messages"][-2], r["messages"][-1]["content"]
        images = [c["image"] for c in user["content"] if c["type"] == "image"]
        assert 1 <= len(images) <= 9 and all((out / p).is_file() for p in images)
        if dialect == "agentvln":
            kind = parse(answer).kind
            assert kind == {"stop": "stop", "target": "target", "waypoint": "waypoint", "action": "actions"}[r["mode"]]
        elif r["mode"] == "question":
            assert parse_tool_call(answer).skill.startswith("perception/")
        else:
            call = parse_tool_call(answer)
            assert call.skill == ("done" if r["mode"] == "stop" else
                                  "planner/move" if r["mode"] == "action" else "planner/navigate")


def test_a_rerun_resumes(dataset: Path) -> None:
    before = (dataset / "tasks.jsonl").read_text()
    done = run_cli("dataset", "build", "--out", str(dataset), "--scenes", "1", "--per-scene", "3", "--perturb", "0.1",
                   timeout=120)
    assert done.returncode == 0 and "resuming: 3 of 3 tasks already built" in done.stderr
    assert (dataset / "tasks.jsonl").read_text() == before


def test_qd_pcot_rounds_under_ambiguity_export_as_question_then_answer(tmp_path: Path) -> None:
    """Train episode 8 (scene apt1-000002) ends at one of two plants in view: the expert asks first."""
    from agentvln.services.sim.episodes import generate_split, save_episodes

    (episode,) = [e for _, es in generate_split("train", 3, 3) for e in es if e.episode_id == 8]
    source = tmp_path / "one.json.gz"
    save_episodes(source, [episode])
    built = run_cli("dataset", "build", "--episodes", str(source), "--out", str(tmp_path / "ds"), timeout=300)
    assert built.returncode == 0, built.stderr
    task = load(tmp_path / "ds")["tasks"][0]
    rounds = [q for q in task["qd_pcot"] if q]
    assert len(task["qd_pcot"]) == task["total_steps"] and rounds
    assert rounds[0]["skill"] == "perception/measure" and "I see 2" in rounds[0]["answer"]
    exported = run_cli("dataset", "export", str(tmp_path / "ds"), "--out", str(tmp_path / "chat"), "--dialect", "tools")
    assert exported.returncode == 0, exported.stderr
    records = [json.loads(line) for line in (tmp_path / "chat" / "train.jsonl").read_text().splitlines()]
    i = next(k for k, r in enumerate(records) if r["mode"] == "question")
    ask, answer = records[i], records[i + 1]
    assert parse_tool_call(ask["messages"][-1]["content"]).skill == "perception/measure"
    assert "Perception answered: " + rounds[0]["answer"] in answer["messages"][-2]["content"][-1]["text"]
    final = parse_tool_call(answer["messages"][-1]["content"])
    assert final.skill == "planner/navigate" and final.arguments["pixel"] == rounds[0]["pixel"]


def test_a_parallel_build_over_scenes_gives_the_same_tasks(tmp_path: Path, dataset: Path) -> None:
    """Two worker processes, each owning a scene (spawned, never forked: GL state does not survive a fork)."""
    out = tmp_path / "parallel"
    done = run_cli("dataset", "build", "--out", str(out), "--scenes", "2", "--per-scene", "1", "--workers", "2",
                   "--perturb", "0.1", timeout=300)
    assert done.returncode == 0, done.stderr
    data = load(out)
    assert sorted(t["scene_id"] for t in data["tasks"]) == ["apt1-000000", "apt1-000001"]
    assert validate(data) == [] and all(t["success"] for t in data["tasks"])
    assert (out / "apt1-000000.lmdb").is_dir() and (out / "apt1-000001.lmdb").is_dir()
    same = load(dataset)["tasks"][0]  # the serial build of scene 0's first episode
    mine = next(t for t in data["tasks"] if t["task_id"] == same["task_id"])
    assert mine["actions"] == same["actions"]  # seeded: the same rollout in a worker process

"""``agentvln eval --connect`` over robots on two hosts; one host dies mid-episode.

Three network namespaces (tests/eval_hosts.py, tests/netns.py): "eval" runs a router and ``agentvln eval``; "body-a" and
"body-b" each run a router (``agentvln router --connect`` to the evaluator's, over a veth) and a
whole robot - sim, perception, planner and brain - under its own ``AGENTVLN_ROBOT``. The brain sits
with its body so that a decision's calls stay on the body's host; only ``sim/reset``, ``brain/*`` and
``sim/truth`` cross the link. No sim is told of any episode file: ``sim/reset`` carries the episode.

Once body-b has moved a few times in its first episode (its body states, watched from the
evaluator's host), every process of body-b is killed (SIGKILL, as a host losing power). The
evaluator must notice (the routers' lease is 500 ms), queue that episode again for body-a, and end
with every episode recorded once; the re-run one names body-b in ``reruns``. The records equal a
single-host run of the same episodes (oracle backend: deterministic) field for field, except who ran
them, how long it took and the sim's frame numbers (``EXCLUDED``, ``UNSHARED``).

Needs root for the namespaces (CI runs as root); skipped, saying why, elsewhere.
"""

from __future__ import annotations

import json
import math
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.eval_hosts import LEASE_MS, Bodies, env
from tests.netns import AGENTVLN, PYTHON, unavailable
from tests.robot_split import json_lines
from tests.support import wait_for

pytestmark = [pytest.mark.skipif(unavailable() is not None, reason=str(unavailable())), pytest.mark.slow,
              pytest.mark.timeout(900)]  # ten services to start, then two runs of six short episodes on a busy machine

ROBOTS = ("body-a", "body-b")
EPISODES = 6
ACTS = 8  # body-b's states seen: its first reset and a few acts (a task under way; an episode here is ~50 acts)
EXCLUDED = {"robot", "reruns", "wall_s"}  # who ran it, and its time
MAP = ("--map-source", "truth")
"""The planner on the sim's navigability grid: with the map built from depth, what the planner sees depends on
how far perception's background mapping has got when it plans (timing), and one of five comparisons here differed
by a step; the grid makes the oracle's episodes a function of the episode alone."""
UNSHARED = {"latency", "seconds", "frame_seq"}
"""In the decision log: each decision's latencies and each recovery behaviour's time (timing), and the frame
numbers the brain's calls name (the sim counts frames over its life: they depend on what it ran before)."""


def _episodes(path: Path) -> list[Any]:
    """The EPISODES shortest of two scenes' episodes (quick runs), saved where only the evaluator reads them."""
    from agentvln.services.sim.episodes import generate_split, save_episodes

    found = [e for _, es in generate_split("val_unseen", 2, 5) for e in es]
    chosen = sorted(found, key=lambda e: sum(math.dist(a, b) for a, b in zip(e.reference_path, e.reference_path[1:],
                                                                             strict=False)))[:EPISODES]
    save_episodes(path, chosen)
    return chosen


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bodies]:
    bodies = Bodies(logs=tmp_path_factory.mktemp("evalhosts"), count=len(ROBOTS))
    try:
        bodies.build()
        assert tuple(bodies.robots) == ROBOTS
        yield bodies
    finally:
        assert bodies.close() == [], "namespaces left behind"


def _records(out: Path) -> dict[str, dict[str, Any]]:
    return {e["episode_id"]: e for e in json.loads((out / "results.json").read_text())["episodes"]}


def _comparable(record: dict[str, Any]) -> dict[str, Any]:
    kept = {k: v for k, v in record.items() if k not in EXCLUDED}
    kept["decision_log"] = _untimed(record["decision_log"])
    return kept


def _untimed(value: Any) -> Any:
    """``value`` without its UNSHARED keys, at any depth."""
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in UNSHARED}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Where two JSON values differ, as ``path: a != b`` (a readable failure, not a dump of both)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{where}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{where}[{i}]")]
    return [] if a == b else [f"{where}: {str(a)[:200]} != {str(b)[:200]}"]


def _ended_on(out: Path, robot: str) -> bool:
    path = out / "episodes.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return any(f'"robot":"{robot}"' in line for line in lines)  # a line being written may be cut: no parsing


def test_a_lost_host_s_episode_is_run_again_and_the_records_equal_a_single_host_run(
        hosts: Bodies, tmp_path: Path) -> None:
    logs = hosts.logs
    episodes = _episodes(tmp_path / "episodes.json.gz")
    out = tmp_path / "across"
    evaluator = hosts.evaluator
    states = logs / "body-b-states.jsonl"
    watcher = evaluator.start([PYTHON, "-m", "tests.netns_probe", "watch"], states, env("body-b"))
    wait_for(lambda: '"ready"' in watcher.output(), 120, "the body-b watcher", interval=0.1)
    run = evaluator.start(hosts.eval_args(tmp_path / "episodes.json.gz", out, extra=MAP), logs / "eval.log",
                          {"AGENTVLN_ZENOH_LEASE_MS": LEASE_MS})
    wait_for(lambda: len(json_lines(states)) >= ACTS or not run.alive(), 600, "body-b to act in an episode",
             interval=0.05)
    assert run.alive() and not _ended_on(out, "body-b"), run.output()[-3000:]
    for proc in reversed(hosts.procs["body-b"]):  # the whole host: brain, planner, perception, sim, router
        proc.stop(signal.SIGKILL)
    watcher.stop()
    wait_for(lambda: not run.alive(), 600, "the evaluation to end", interval=0.5)
    assert run.stop() == 0, run.output()[-3000:]

    across = _records(out)
    assert sorted(across) == sorted(str(e.episode_id) for e in episodes)
    rerun = [r for r in across.values() if r["reruns"]]
    assert [r["reruns"] for r in rerun] == [["body-b"]] and rerun[0]["robot"] == "body-a", rerun
    assert "robot body-b was lost" in run.output()
    summary = json.loads((out / "results.json").read_text())["summary"]
    assert summary["reruns"] == 1 and set(summary["robots"]) == {"body-a"}, summary  # body-b finished none

    # the same episodes on one host, the services started by eval itself; in the evaluator's namespace, whose
    # loopback is its own (no other stack on this machine can take the stack's port)
    single = tmp_path / "single"
    done = evaluator.run([AGENTVLN, "eval", "--episodes", str(tmp_path / "episodes.json.gz"), "--brain", "oracle",
                          "--out", str(single), "--plots", "0", *MAP], timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert all(r["outcome"] == "stop" for r in _records(single).values()), done.stderr[-3000:]
    alone = _records(single)
    assert sorted(alone) == sorted(across)
    differing = {key: _differences(_comparable(across[key]), _comparable(alone[key])) for key in across}
    assert not any(differing.values()), differing
    assert all(r["outcome"] == "stop" for r in across.values()), [r["outcome"] for r in across.values()]
    lost = next(line for line in run.output().splitlines() if "lost during" in line)
    print(f"{lost} (after {len(json_lines(states))} body states)")
    print(f"across hosts: {summary['last_invocation']} per robot {summary['robots']}; "
          f"single host: {json.loads((single / 'results.json').read_text())['summary']['last_invocation']}")

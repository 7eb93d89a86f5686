"""Two hosts on an emulated link: the robot split of docs/deployment.md, and what a bad link does to it.

"robot" (body, perception, planner) and "server" (brain, gateway) are network
namespaces, each with its own router; the routers are joined over a 100 Mbit/s veth with 5 ms
added each way (tests/robot_split.py). Needs root for the namespaces (CI runs as root); skipped,
saying why, elsewhere.

The faults happen in the middle of a ``navigate`` (the planner drives the body by velocity): the
link is cut for 5 s, or one side's router is killed and started again. Each time the robot side
must stop the body within 1 s (the brain's commander token vanishes when the robot's router loses
the link: the routers' lease is 500 ms), the task must end with its reason, no service may die, and
once the link is back the next task must succeed with nothing restarted.
"""

from __future__ import annotations

import time
from datetime import datetime
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netns import Shape, unavailable
from tests.robot_split import Split, json_lines
from tests.support import wait_for

pytestmark = [pytest.mark.skipif(unavailable() is not None, reason=str(unavailable())), pytest.mark.slow,
              pytest.mark.timeout(600)]  # the split's start (about a minute here) and up to four tasks

STOP_WITHIN_S = 1.0
CUT_S = 5.0
MOVING_V = 0.05  # m/s: a velocity drive under way (navigate), not a discrete act


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Split]:
    logs = tmp_path_factory.mktemp("multihost")
    split = Split(logs=logs, shape=Shape(rate_mbit=100, delay_ms=5), deadman_s=5.0)
    try:
        split.build()
        split.start_services()
        yield split
    finally:
        assert split.close() == [], "namespaces left behind"


def _succeeds(split: Split, tries: int = 3, backend: str | None = None) -> dict:
    """A task succeeds, nothing failing on the way. Callers pass the oracle backend: the rules brain's
    success on one episode is its policy's luck (in one CI run it ran out of steps three times
    in a row), not the system's. Even the oracle over a real-time velocity planner does not drive the
    same way twice, so another try is allowed after a budget; a task that ends in an error is not."""
    ends = []
    for _ in range(tries):
        task = split.task(backend=backend)["task"]
        ends.append(f"{task['state']}: {task.get('reason')} ({task.get('decisions')} decisions, "
                    f"{task.get('steps')} steps)")
        if task["state"] == "succeeded":
            return task
        assert task["state"] == "failed" and str(task.get("reason")).startswith("budget"), ends
    raise AssertionError(f"no task succeeded in {tries} tries: {ends}")


FRAME_BYTES = 640 * 480 * 3 + 640 * 480 * 4  # an observe reply: RGB and float32 depth (plus a little)


def test_a_task_runs_to_its_end_across_the_link(split: Split) -> None:
    # the link is the shaped one: a call across pays the relay's delay both ways (2 x 5 ms at least),
    # and a frame its bandwidth (no shared memory between the two hosts' routers)
    tiny = split.probe(split.server, "rtt", "--skill", "planner/navigate", "--describe", "-n", "10")
    assert tiny["min_ms"] >= 10.0, tiny
    frame = split.probe(split.server, "rtt", "--skill", "sim/observe", "-n", "3")
    assert frame["min_ms"] >= 0.8 * FRAME_BYTES * 8 / 100e6 * 1000, frame
    task = _succeeds(split, backend="oracle")
    # the default brain across the link too: it must end on its own terms (its STOP or a budget), never in an
    # error; whether it finds this goal is its success rate (docs/benchmarks.md), not the link's, so not asserted
    rules = split.task()["task"]
    assert rules["state"] == "succeeded" or str(rules.get("reason")).startswith("budget"), rules
    assert split.dead() == []
    print(f"across the link: a tiny call {tiny['median_ms']:.1f} ms, a frame {frame['median_ms']:.0f} ms; "
          f"the oracle's task {task['finished'] - task['started']:.1f} s ({task['decisions']} decisions); "
          f"the rules brain's {rules['state']} ({rules.get('reason')}, {rules.get('decisions')} decisions)")


def _drive_then(split: Split, logs: Path, name: str, fault, restore) -> tuple[float, float, dict, list[dict]]:  # noqa: ANN001
    """Start a task, wait for a velocity drive, run ``fault`` (its time is the cut), then ``restore``
    after CUT_S. Returns (fault time: monotonic and wall clock, the task's final line, the body
    states seen on the robot)."""
    body_log, task_log = logs / f"body-{name}.jsonl", logs / f"task-{name}.jsonl"
    watcher = split.watch_body(body_log)
    runner = split.start_task(task_log)
    try:
        def moving() -> bool:
            if any("ended" in line for line in json_lines(task_log)):
                raise AssertionError(f"the task ended before a drive: {json_lines(task_log)[-1]}")
            return any(s.get("v", 0) > MOVING_V for s in json_lines(body_log))

        wait_for(moving, 180, "the body to drive (a navigate under way)", interval=0.05)
        cut, cut_wall = time.monotonic(), time.time()
        fault()
        time.sleep(max(0.0, cut + CUT_S - time.monotonic()))
        restore()
        wait_for(lambda: any("ended" in line for line in json_lines(task_log)), 120, "the task to end")
    finally:
        runner.stop()
        watcher.stop()
    return cut, cut_wall, json_lines(task_log)[-1], [s for s in json_lines(body_log) if "t" in s]


def _stopped_in_log(split: Split, cut_wall: float) -> float:
    """The robot's router is down, so no watcher hears body/state: the body's own log says when it
    stopped for its commander (the deadman is 5 s here, so nothing else stops it within 1 s)."""
    for line in split.services["sim"].output().splitlines():
        if "stopping:" not in line:
            continue
        stamp = datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
        if stamp >= cut_wall - 0.002:  # the log's millisecond resolution
            return stamp - cut_wall
    raise AssertionError(f"the body never logged a stop after the fault:\n{split.services['sim'].output()[-3000:]}")


def _stopped_within(cut: float, states: list[dict]) -> float:
    after = [s for s in states if s["t"] >= cut]
    stop = next((s for s in after if abs(s["v"]) < 1e-6 and abs(s["omega"]) < 1e-6), None)
    assert stop is not None, f"the body never stopped after the fault: {after[-3:]}"
    # no drive resumed while the link was down: the body stays stopped until the brain is back
    assert all(abs(s["v"]) < 1e-6 for s in after if stop["t"] < s["t"] < cut + CUT_S), "the body moved again"
    return stop["t"] - cut


def _ended_with_reason(final: dict, cut: float) -> str:
    """The task failed for the fault (the brain lost the skill it was calling), soon, and says so."""
    task = final["task"]
    assert task["state"] == "failed", task
    reason = task.get("reason") or ""
    # the brain lost the skill it was calling, or (its own router gone) the gateway lost the brain
    assert reason.startswith("error: ") and ("did not answer" in reason or "went away" in reason), \
        f"not the link's loss: {reason!r}"
    assert final["ended"] - cut < CUT_S + 30, "the task outlived the fault by far"
    return reason


def test_a_cut_link_stops_the_body_and_the_next_task_succeeds(split: Split, tmp_path: Path) -> None:
    assert split.link is not None
    link = split.link
    cut, _, final, states = _drive_then(split, tmp_path, "cut", lambda: link.set_up(False), lambda: link.set_up(True))
    took = _stopped_within(cut, states)
    assert took <= STOP_WITHIN_S, f"the body stopped {took:.2f} s after the cut"
    message = _ended_with_reason(final, cut)
    print(f"cut: body stopped after {took:.3f} s; task ended {final['ended'] - cut:.2f} s after the cut: {message}")
    assert split.dead() == []
    split.wait_across()
    _succeeds(split, backend="oracle")  # the system works again: a deterministic brain, not the rules one's luck


@pytest.mark.parametrize("side", ["robot", "server"])
def test_a_killed_router_stops_the_body_and_after_its_restart_the_next_task_succeeds(
        split: Split, tmp_path: Path, side: str) -> None:
    cut, cut_wall, final, states = _drive_then(split, tmp_path, f"router-{side}", lambda: split.kill_router(side),
                                               lambda: split.start_router(side))
    took = _stopped_in_log(split, cut_wall) if side == "robot" else _stopped_within(cut, states)
    assert took <= STOP_WITHIN_S, f"the body stopped {took:.2f} s after the {side} router died"
    message = _ended_with_reason(final, cut)
    print(f"{side} router killed: body stopped after {took:.3f} s; task ended {final['ended'] - cut:.2f} s after: "
          f"{message}")
    assert split.dead() == []
    split.wait_across()
    _succeeds(split, backend="oracle")  # the system works again: a deterministic brain, not the rules one's luck

"""The e-stop's authority and motion that stops with its commander (docs/security.md), as real processes.

The gateway (a real HTTP server) is the e-stop's authority; the simulator and the planner run with
``estop_authority = gateway``. Its heartbeat is slowed to 30 s so that no re-sent engage hides what a
body does on its own. A rogue is a zenoh session of its own, on the same router as everyone else.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import zenoh

from agentvln.shared.contracts.body import BodyCommand
from agentvln.shared.messages import BodyState, Task, TaskState
from agentvln.shared.contracts.brain import StateRecord, TaskEvent
from agentvln.shared.contracts.planner import StopRequest, StopResult  # the fake planner's contract
from agentvln.shared.keys import Keys
from agentvln.shared.skills import SkillClient, SkillReplyError, SkillServer, SkillSet, Tau
from agentvln.shared.contracts.brain import TaskRef
from agentvln.shared.zenoh_session import open_session
from tests.conftest import Network, start_service
from tests.gateway.stack import AUTH, Gateway, new_gateway
from tests.support import Proc, wait_for

AUTHORITY = {"AGENTVLN_ESTOP_AUTHORITY": "gateway"}
SIM_ENV = {**AUTHORITY, "AGENTVLN_SIM_DEADMAN_S": "5"}  # a long deadman: only the commander's loss stops a drive
PLANNER_ENV = {**AUTHORITY, "AGENTVLN_PLANNER_BODY_MODE": "velocity"}  # navigate lasts seconds (real time)
FAKE_PLANNER = "stopwatch"  # the service the gateway is told to stop (a test session serves it)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("safety")


@pytest.fixture(scope="module")
def procs(network: Network, session: zenoh.Session, logs: Path) -> dict[str, Proc]:
    return {"sim": start_service(network, session, "sim", "sim", 6, logs / "sim.log", env=SIM_ENV),
            "perception": start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            "planner": start_service(network, session, "planner", "planner", 3, logs / "planner.log", env=PLANNER_ENV)}


@pytest.fixture(scope="module")
def gateway(network: Network, procs: dict[str, Proc], logs: Path) -> Iterator[Gateway]:
    gw = new_gateway(network, logs)
    gw.env = {"AGENTVLN_GATEWAY_ESTOP_REPEAT_S": "30", "AGENTVLN_GATEWAY_REQUIRED_SERVICES": "perception,planner",
              "AGENTVLN_GATEWAY_PLANNER": FAKE_PLANNER, "AGENTVLN_GATEWAY_BRAIN_GRACE_S": "30"}
    gw.start()
    yield gw
    gw.stop()


@pytest.fixture
def http(gateway: Gateway) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=gateway.url, timeout=10) as client:
        yield client


@pytest.fixture
def released(http: httpx.Client) -> Iterator[None]:
    """Each test starts and ends with the e-stop released through the gateway."""
    assert http.delete("/v1/estop", headers=AUTH).status_code == 200
    yield
    assert http.delete("/v1/estop", headers=AUTH).status_code == 200


pytestmark = pytest.mark.usefixtures("gateway", "released")


async def _refused(client: SkillClient, skill: str, request: dict) -> str:
    try:
        await client.call(skill, request, timeout=20)
    except SkillReplyError as exc:
        return exc.code
    return "moved"


async def _moves_again(client: SkillClient) -> None:
    deadline = time.monotonic() + 10
    while await _refused(client, "sim/act", {"action": "left"}) != "moved":
        assert time.monotonic() < deadline, "the body never moved again after the release"
        await asyncio.sleep(0.1)


def _restart(network: Network, session: zenoh.Session, procs: dict[str, Proc], name: str, logs: Path) -> None:
    procs[name].stop()
    count, env = {"sim": (6, SIM_ENV), "planner": (3, PLANNER_ENV)}[name]
    procs[name] = start_service(network, session, name, name, count, logs / f"{name}-again.log", env=env)


async def test_a_restarted_sim_and_planner_refuse_motion_while_the_authority_says_engaged(
        http: httpx.Client, client: SkillClient, network: Network, session: zenoh.Session,
        procs: dict[str, Proc], logs: Path) -> None:
    assert http.post("/v1/estop", json={"reason": "test"}, headers=AUTH).status_code == 200
    for name in ("sim", "planner"):
        _restart(network, session, procs, name, logs)
    # at once, and well before the 30 s heartbeat could have told them
    assert await _refused(client, "sim/act", {"action": "left"}) == "estop"
    assert await _refused(client, "sim/drive", {"v": 0.2, "omega": 0.0}) == "estop"
    assert await _refused(client, "planner/move", {"action": "left"}) == "estop"
    assert http.delete("/v1/estop", headers=AUTH).status_code == 200
    await _moves_again(client)
    assert (await client.call("planner/move", {"action": "left"}, timeout=20))["executed"] == 1


async def test_a_rogue_release_releases_nothing(http: httpx.Client, client: SkillClient, network: Network) -> None:
    assert http.post("/v1/estop", json={"reason": "test"}, headers=AUTH).status_code == 200
    rogue = open_session(network.settings())
    rogue_client = SkillClient(rogue, network.keys)
    stop = threading.Event()
    sent = [0]

    def flood() -> None:  # continuous `false`, as fast as a loop puts it
        while not stop.is_set():
            rogue.put(network.keys.estop, json.dumps({"engaged": False}), encoding="application/json")
            rogue.put(network.keys.estop, b"false")
            sent[0] += 2
            time.sleep(0.005)

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    try:
        with pytest.raises(SkillReplyError) as exc:
            await rogue_client.call("planner/stop", {"estop": "release"}, timeout=10)
        assert exc.value.code == "estop_release_refused" and "gateway" in exc.value.detail
        outcomes = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            outcomes += [await _refused(client, "sim/act", {"action": "left"}),
                         await _refused(client, "sim/drive", {"v": 0.2, "omega": 0.0}),
                         await _refused(client, "planner/move", {"action": "left"})]
    finally:
        stop.set()
        flooder.join(5)
        rogue.close()
    print(f"\n{sent[0]} rogue releases, {len(outcomes)} motion requests meanwhile: {set(outcomes)}")
    assert sent[0] > 100 and set(outcomes) == {"estop"}
    assert await _refused(client, "sim/act", {"action": "left"}) == "estop"  # and after it
    assert http.get("/v1/estop").json()[0]["engaged"] is True


async def test_an_engage_from_a_peer_is_recorded_and_sent_again(http: httpx.Client, client: SkillClient,
                                                                 network: Network, session: zenoh.Session,
                                                                 procs: dict[str, Proc], logs: Path) -> None:
    heard: list[dict] = []
    sub = session.declare_subscriber(network.keys.estop, lambda s: heard.append(json.loads(s.payload.to_bytes())))
    try:
        peer = open_session(network.settings())
        try:
            peer.put(network.keys.estop, json.dumps({"engaged": True, "source": "test-peer"}))
        finally:
            peer.close()
        wait_for(lambda: http.get("/v1/estop").json()[0]["engaged"], 5, "the gateway to record the peer's engage")
        assert "test-peer" in http.get("/v1/estop").json()[0]["reason"]
        wait_for(lambda: {"engaged": True, "source": "gateway"} in heard, 5, "the gateway to send the engage again")
    finally:
        sub.undeclare()
    _restart(network, session, procs, "sim", logs)  # a body that missed it: the authority holds it
    assert await _refused(client, "sim/act", {"action": "left"}) == "estop"
    assert http.delete("/v1/estop", headers=AUTH).status_code == 200
    await _moves_again(client)


def _body_commands(session: zenoh.Session, keys: Keys) -> tuple[list[float], zenoh.Subscriber]:
    stamps: list[float] = []

    def on_command(sample: zenoh.Sample) -> None:
        BodyCommand.model_validate_json(sample.payload.to_bytes())
        stamps.append(time.monotonic())

    return stamps, session.declare_subscriber(keys.body_command, on_command)


async def test_closing_the_brains_session_mid_navigate_stops_the_planner_and_the_body(
        client: SkillClient, network: Network, session: zenoh.Session) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    perceived = await client.call("perception/perceive", {"reset_map": True}, timeout=30)
    far = max(perceived["candidates"], key=lambda c: c["distance"])
    assert far["distance"] > 2.0
    brain = open_session(network.settings())  # stands in for the brain: its own session and client
    brain_client = SkillClient(brain, network.keys)
    events: list = []
    navigate = asyncio.create_task(brain_client.call(
        "planner/navigate", {"waypoint": far, "max_steps": 10_000}, timeout=120, on_progress=events.append))
    stamps, sub = _body_commands(session, network.keys)
    try:
        deadline = time.monotonic() + 30
        while len(events) < 3 or not stamps:
            assert time.monotonic() < deadline and not navigate.done(), "navigate never got going"
            await asyncio.sleep(0.02)
        closed = time.monotonic()
        brain.close()
        with pytest.raises(Exception):  # noqa: B017 - whatever a closed session's pending query raises
            await asyncio.wait_for(navigate, 10)

        while not stamps or time.monotonic() - max(stamps[-1], closed) < 1.5:  # quiet for 1.5 s: it stopped
            assert time.monotonic() - closed < 6, "the body was still being commanded 6 s after the close"
            await asyncio.sleep(0.05)
        last = max((t for t in stamps if t >= closed), default=closed)
        # the planner is free again: a move is not refused busy (planner/stop would end navigate itself)
        assert (await client.call("planner/move", {"action": "left"}, timeout=20))["executed"] == 1
    finally:
        sub.undeclare()
    stopped_after = last - closed
    print(f"\nbrain session closed: last body command {stopped_after:.3f} s later "
          f"({len([t for t in stamps if t < closed])} body commands before the close, "
          f"{len([t for t in stamps if t >= closed])} after)")
    assert stopped_after < 1.0


async def test_a_body_stops_when_the_session_that_drives_it_closes(client: SkillClient, network: Network,
                                                                   session: zenoh.Session) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    states: list[tuple[float, BodyState]] = []
    sub = session.declare_subscriber(network.keys.body_state, lambda s: states.append(
        (time.monotonic(), BodyState.model_validate_json(s.payload.to_bytes()))))
    driver = open_session(network.settings())
    commander = SkillClient(driver, network.keys)  # the commander is the client: its token lives with it
    try:
        await commander.call("sim/drive", {"v": 0.0, "omega": 0.5}, timeout=20)
        wait_for(lambda: bool(states) and states[-1][1].omega == pytest.approx(0.5), 5, "the body to turn")
        closed = time.monotonic()
        driver.close()
        driver = None
        wait_for(lambda: states[-1][0] > closed and states[-1][1].omega == 0.0, 3,
                 "the body to stop (its deadman is 5 s)")
        stopped_after = next(t for t, s in states if t > closed and s.omega == 0.0) - closed
    finally:
        sub.undeclare()
        if driver is not None:
            driver.close()
        await client.call("sim/drive", {"v": 0.0, "omega": 0.0}, timeout=20)
    print(f"\nthe driving session closed: the body stopped {stopped_after:.3f} s later (deadman 5 s)")
    assert stopped_after < 1.0


async def test_the_gateway_stops_the_robot_when_a_brain_with_a_running_task_vanishes(
        http: httpx.Client, network: Network) -> None:
    stops: list[float] = []
    planner = SkillSet(FAKE_PLANNER)

    @planner.skill(tau=Tau.PLANNING)
    async def stop(request: StopRequest) -> StopResult:
        """Records that the gateway asked for a stop."""
        stops.append(time.monotonic())
        return StopResult(stopped=True, estop=False)

    brain_skills = SkillSet("brain")
    task = Task(task_id="vanishing-brain-task", instruction="walk on", state=TaskState.RUNNING, started=time.time())

    @brain_skills.skill(tau=Tau.PLANNING)
    async def submit(request: TaskRef) -> Task:
        """Stands in for the brain's submit (its liveliness token is what the gateway watches)."""
        return task

    @brain_skills.skill(tau=Tau.PERCEPTION)
    async def get(request: TaskRef) -> Task:
        """The running task's record."""
        return task

    observer = open_session(network.settings())
    brain = open_session(network.settings())
    stopper = SkillServer(observer, network.keys, planner)
    fake = SkillServer(brain, network.keys, brain_skills)
    await stopper.start()
    await fake.start()
    try:
        event = TaskEvent(task_id=task.task_id, seq=0, kind="state", state=TaskState.RUNNING, message="started",
                          data=StateRecord(backend="test"))

        async def running() -> bool:
            brain.put(network.keys.task_event(task.task_id), event.model_dump_json())
            reply = await asyncio.to_thread(http.get, f"/v1/tasks/{task.task_id}")
            return reply.status_code == 200 and reply.json()["state"] == "running"

        # polled without blocking the loop: the gateway confirms the unknown task with the fake brain's
        # `get`, which this loop serves
        deadline = time.monotonic() + 20
        while not await running():
            assert time.monotonic() < deadline, "the gateway never recorded the running task"
            await asyncio.sleep(0.2)
        await asyncio.sleep(0.5)  # the gateway has seen the brain's token (checking for an absence of stops)
        assert not stops
        await fake.close()
        closed = time.monotonic()
        brain.close()
        deadline = time.monotonic() + 5
        while not stops:
            assert time.monotonic() < deadline, "the gateway sent no stop when the brain vanished"
            await asyncio.sleep(0.02)
    finally:
        await stopper.close()
        observer.close()
    print(f"\nthe brain vanished mid-task: the gateway's stop came {stops[0] - closed:.3f} s later")
    assert stops[0] - closed < 1.0

"""The robot body as a process, fed CDR over the bridge's keys by a fake ROS 2 robot (real Zenoh throughout).

What it checks: odometry + images drive the body and perception maps from its frames; Twist
commands leave CDR-encoded on the command key with clamps and acceleration limits applied; the
watchdog zeroes them; the e-stop stops and refuses; junk on the bridge keys is survived; and
without a RealSense the service refuses to start with a one-line reason.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agentvln.services.robot import ros2
from agentvln.shared.contracts.body import EncodedFrame, Observation
from agentvln.shared.messages import Pose, RGBDFrame, estop_payload
from agentvln.shared.skills import SkillClient, SkillReplyError
from tests.conftest import Network, start_service
from tests.support import AGENTVLN, Proc, wait_for

ROBOT_ENV = {
    "AGENTVLN_ROBOT_CAMERA": "ros",
    "AGENTVLN_ROBOT_CAMERA_XYZ": "[0.0, 0.0, 1.25]",  # the fake robot's camera sits 1.25 m above its base
    "AGENTVLN_ROBOT_LOCALIZATION_TOPIC": "",
    "AGENTVLN_ROBOT_POSE_FRAME_HEIGHT": "0",  # its odometry is on the floor
    "AGENTVLN_ROBOT_MAX_V": "0.5",
    "AGENTVLN_ROBOT_MAX_ACCEL": "1.0",
    "AGENTVLN_ROBOT_DEADMAN_S": "0.5",
    "AGENTVLN_ROBOT_CONTROL_HZ": "20",
}


class Twists:
    """Every Twist the body puts on ``cmd_vel``, with arrival times."""

    def __init__(self, session: zenoh.Session) -> None:
        self.items: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(ros2.bridge_key("/cmd_vel"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        v, omega = ros2.parse_twist(sample.payload.to_bytes())
        with self._lock:
            self.items.append((time.monotonic(), v, omega))

    def since(self, t: float) -> list[tuple[float, float, float]]:
        with self._lock:
            return [x for x in self.items if x[0] >= t]

    def close(self) -> None:
        self._sub.undeclare()


class Truth:
    """The fake robot's own pose and camera (what the body should report)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.latest: dict | None = None
        self._sub = session.declare_subscriber("fake_robot/truth", lambda s: setattr(
            self, "latest", json.loads(s.payload.to_bytes())))

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture(scope="module")
def robot(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Proc]:
    logs = tmp_path_factory.mktemp("robot")
    fake = network.start([sys.executable, "-m", "tests.robot.fake_ros_robot"], logs / "fake.log")
    wait_for(lambda: '"ready"' in fake.output() or not fake.alive(), 60, "the fake ROS robot")
    assert fake.alive(), fake.output()
    body = start_service(network, session, "robot", "robot", 3, logs / "robot.log", env=ROBOT_ENV)
    perception = start_service(network, session, "perception", "perception", 5, logs / "perception.log",
                               env={"AGENTVLN_PERCEPTION_BODY": "robot", "AGENTVLN_PERCEPTION_CAMERA_HEIGHT": "1.25"})
    return {"fake": fake, "body": body, "perception": perception}


async def _observe(client: SkillClient, request: dict | None = None) -> dict:
    deadline = time.monotonic() + 20
    while True:
        try:
            return await client.call("robot/observe", request or {}, timeout=5)
        except SkillReplyError as exc:
            if exc.code not in ("no_frame", "stale_frame") or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


async def test_frames_are_paired_with_odometry_and_perception_maps_them(robot: dict, client: SkillClient,
                                                                        session: zenoh.Session) -> None:
    truth = Truth(session)
    try:
        got = await _observe(client)
        frame = got["frame"]
        k = frame["intrinsics"]
        assert (k["width"], k["height"]) == (320, 240)
        assert k["fx"] == pytest.approx(160.0 / math.tan(math.radians(45)), rel=1e-6)  # from camera_info
        wait_for(lambda: truth.latest is not None, 5, "the fake robot's truth")
        pose = Pose.model_validate(frame["pose"]).matrix
        true_camera = np.array(truth.latest["camera"])  # type: ignore[index]
        assert np.allclose(pose[:3, :3], true_camera[:3, :3], atol=1e-6)  # same heading: the robot is still
        assert np.allclose(pose[:3, 3], true_camera[:3, 3], atol=1e-3)
    finally:
        truth.close()
    for _ in range(6):  # look around: perception integrates the body's frames
        await client.call("robot/act", {"turn": 60}, timeout=30)
    perceived = await client.call("perception/perceive", {}, timeout=20)
    assert perceived["candidates"], "no candidate waypoints from the robot's frames"
    # the brain's path: colour only, then the frame by number (the topic carries 5 of the camera's frames a
    # second, so perception may have to fetch this one from the body's recent frames)
    seen = (await _observe(client, {"depth": False}))["frame"]
    assert "depth" not in seen
    by_number = await client.call("perception/perceive", {"frame_seq": seen["seq"]}, timeout=20)
    assert by_number["frame_seq"] == seen["seq"]
    held = await client.call("robot/observe", {"seq": seen["seq"]}, timeout=5)
    assert held["frame"]["seq"] == seen["seq"] and held["frame"]["depth"]["shape"] == [240, 320]
    with pytest.raises(SkillReplyError) as gone:
        await client.call("robot/observe", {"seq": seen["seq"] + 10**6}, timeout=5)
    assert gone.value.code == "stale_frame"
    # across a link: the same held frame as JPEG colour and millimetre depth, decoded back into arrays
    exact = RGBDFrame.model_validate(held["frame"])
    encoded = Observation.model_validate(await client.call(
        "robot/observe", {"seq": seen["seq"], "rgb": "jpeg", "depth_encoding": "uint16_mm_zstd"}, timeout=5))
    assert isinstance(encoded.frame, EncodedFrame) and encoded.frame.rgb.encoding == "jpeg"
    decoded = encoded.decoded()
    assert isinstance(decoded, RGBDFrame) and np.abs(decoded.rgb.astype(int) - exact.rgb).mean() < 6
    valid = np.isfinite(exact.depth) & (exact.depth > 0) & (exact.depth < 65.0)
    assert np.abs(decoded.depth[valid] - exact.depth[valid]).max() <= 0.0005 + 1e-6
    grid = await client.call("perception/map", {}, timeout=20)
    assert grid["explored_m2"] > 4.0, grid["explored_m2"]


async def test_velocity_is_clamped_ramped_and_stopped_by_the_watchdog(robot: dict, client: SkillClient,
                                                                     session: zenoh.Session) -> None:
    twists = Twists(session)
    try:
        start = time.monotonic()
        reply = await client.call("robot/drive", {"v": 5.0, "omega": -9.0}, timeout=5)
        assert reply["clamped"] and reply["v"] == 0.5 and reply["omega"] == -1.0
        for _ in range(4):  # keep commanding for 0.4 s
            time.sleep(0.1)
            await client.call("robot/drive", {"v": 5.0, "omega": 0.0}, timeout=5)
        last_command = time.monotonic()
        wait_for(lambda: any(t > last_command + 0.5 and v == 0.0 for t, v, _ in twists.since(start)), 3,
                 "the watchdog's zero")
        sent = twists.since(start)
        moving = [v for _, v, _ in sent if v != 0.0]
        assert moving and max(moving) <= 0.5 + 1e-9
        steps = np.diff([0.0, *moving[:5]])
        assert np.all(steps <= 1.0 / 20 + 1e-9), steps  # max_accel 1.0 m/s^2 at 20 Hz
        zero_at = next(t for t, v, _ in sent if t > last_command and v == 0.0)
        assert zero_at - last_command < 0.5 + 0.25  # deadman 0.5 s plus a control period and transport
        time.sleep(0.5)
        assert all(v == 0.0 for _, v, _ in twists.since(zero_at + 0.01))  # and it stays stopped
    finally:
        twists.close()


async def test_the_velocity_stream_drives_the_robot_and_the_estop_silences_it(
        robot: dict, session: zenoh.Session, network: Network) -> None:
    twists = Twists(session)
    key = network.keys.body_velocity
    try:
        start = time.monotonic()
        session.put(key, b'{"v": NaN, "omega": 0, "seq": 0}')  # a hostile peer: never reaches cmd_vel
        for seq in range(1, 6):
            session.put(key, json.dumps({"v": 0.3, "omega": 0.0, "seq": seq}))
            time.sleep(0.1)
        wait_for(lambda: any(v > 0.0 for _, v, _ in twists.since(start)), 3, "a twist from the stream")
        assert all(math.isfinite(v) and v <= 0.3 + 1e-9 for _, v, _ in twists.since(start))
        session.put(network.keys.estop, estop_payload(True))
        engaged = time.monotonic()
        wait_for(lambda: any(v == 0.0 for _, v, _ in twists.since(engaged)), 2, "a zero twist after the e-stop")
        for seq in range(6, 10):  # ignored while the e-stop is latched
            session.put(key, json.dumps({"v": 0.3, "omega": 0.0, "seq": seq}))
            time.sleep(0.1)
        assert all(v == 0.0 for _, v, _ in twists.since(engaged + 0.3))
    finally:
        session.put(network.keys.estop, estop_payload(False))
        twists.close()


async def test_the_estop_stops_and_refuses(robot: dict, client: SkillClient, session: zenoh.Session,
                                           network: Network) -> None:
    twists = Twists(session)
    try:
        await client.call("robot/drive", {"v": 0.3, "omega": 0.0}, timeout=5)
        time.sleep(0.2)
        engaged = time.monotonic()
        session.put(network.keys.estop, estop_payload(True))
        wait_for(lambda: any(v == 0.0 for _, v, _ in twists.since(engaged)), 2, "a zero twist after the e-stop")
        for skill, request in (("robot/drive", {"v": 0.2, "omega": 0.0}), ("robot/act", {"action": "forward"})):
            with pytest.raises(SkillReplyError) as err:
                await client.call(skill, request, timeout=5)
            assert err.value.code == "estop"
        session.put(network.keys.estop, estop_payload(False))
        time.sleep(0.2)
        moved = await client.call("robot/act", {"action": "forward"}, timeout=30)
        assert moved["moved"] == pytest.approx(0.25, abs=0.03) or moved["collided"]
    finally:
        twists.close()


async def test_junk_on_the_bridge_keys_is_survived(robot: dict, client: SkillClient, session: zenoh.Session) -> None:
    for topic in ("/rtabmap/odom", "/camera/camera/color/image_raw", "/camera/camera/color/camera_info",
                  "/camera/camera/aligned_depth_to_color/image_raw"):
        session.put(ros2.bridge_key(topic), b"\x00\x01\x00\x00garbage")
        session.put(ros2.bridge_key(topic), b"")
    session.put(ros2.bridge_key("/rtabmap/odom"), ros2.twist_cdr(1.0, 0.0))  # the wrong type entirely
    with pytest.raises(SkillReplyError):
        await client.call("robot/act", {"turn": float("nan")}, timeout=5)
    time.sleep(0.5)
    got = await _observe(client)
    assert got["frame"]["rgb"] is not None and robot["body"].alive()


def test_without_a_realsense_the_service_says_so(network: Network, session: zenoh.Session, tmp_path: Path) -> None:
    proc = network.start([AGENTVLN, "serve", "robot"], tmp_path / "realsense.log",
                         env={"AGENTVLN_ROBOT": network.robot + "-rs", "AGENTVLN_ROBOT_CAMERA": "realsense"})
    wait_for(lambda: not proc.alive(), 30, "the robot service to give up")
    out = proc.output()
    assert proc.stop() == 1, out
    assert "no RealSense device found" in out, out  # from the real pyrealsense2 ([test] installs it)
    assert "Traceback" not in out


async def test_the_planner_drives_the_robot_to_a_candidate(robot: dict, client: SkillClient, network: Network,
                                                           session: zenoh.Session, tmp_path: Path) -> None:
    """The whole chain a real robot runs: frames + odometry in, perception's candidates, pure pursuit out as Twist."""
    planner = start_service(network, session, "planner", "planner", 3, tmp_path / "planner.log",
                            env={"AGENTVLN_PLANNER_BODY": "robot", "AGENTVLN_PLANNER_PERCEPTION": "perception",
                                 "AGENTVLN_PLANNER_BODY_MODE": "velocity", "AGENTVLN_PLANNER_MAX_STEPS": "600",
                                 "AGENTVLN_PLANNER_CONTROL_HZ": "10"})
    truth = Truth(session)
    try:
        perceived = await client.call("perception/perceive", {}, timeout=20)
        assert perceived["candidates"]
        target = min(perceived["candidates"], key=lambda c: c["distance"])
        result = await client.call("planner/navigate", {"point": target["world"][:2]}, timeout=120)
        assert result["reason"] == "reached", result
        wait_for(lambda: truth.latest is not None, 5, "the fake robot's truth")
        where = truth.latest
        assert math.dist((where["x"], where["y"]), target["world"][:2]) < 0.6, (where, target)  # type: ignore[index]
        time.sleep(0.8)
        assert truth.latest["v"] == 0.0  # type: ignore[index]  # the body stopped it (the fake never would)
    finally:
        truth.close()
        planner.stop()

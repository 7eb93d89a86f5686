"""What the robot body holds while it runs: the pose history, the camera, the velocity gate, Zenoh I/O.

Inputs: odometry (and optionally RTAB-Map's map pose) as CDR from zenoh-bridge-ros2dds; frames
from a RealSense in this process or from image topics through the bridge. Outputs: the body
contract's topics (``sensor/rgbd``, ``body/state``, ``body/command``) and Twist CDR on the robot's
command topic, only ever through ``VelocityGate``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
import zenoh
from agentvln.shared.contracts.body import (ActMotion, ActRequest, BodyCommand, BodyError, DriveOutcome, DrivenVelocity,
                                            VelocityCommand)
from agentvln.services.robot import ros2
from agentvln.services.robot.camera import CameraFrame, FramePairer, RealSenseCamera
from agentvln.services.robot.motion import Limits, VelocityGate
from agentvln.services.robot.pose import PoseHistory, StampedPose, yaw_of
from agentvln.services.robot.settings import RobotSettings
from agentvln.shared.codec import Encoding, encode
from agentvln.shared.messages import BodyState, Pose, RGBDFrame
from agentvln.shared.skills import SkillError
from agentvln.shared.safety import EstopLatch, refusal_detail
from agentvln.shared.skills.commanders import CommanderFollower, Commanders
from agentvln.shared.zenoh_session import subscribe_velocity

log = logging.getLogger(__name__)

STATE_HZ = 10.0  # body/state publications per second at most


class _Throttle:
    """Log a repeating problem once per ``every_s`` with a count, not once per message."""

    def __init__(self, every_s: float = 10.0) -> None:
        self.every_s, self.count, self._last = every_s, 0, -math.inf

    def __call__(self, message: str, *args: Any) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self._last >= self.every_s:
            self._last = now
            log.warning(message + " (%d so far)", *args, self.count)


class RobotState:
    def __init__(self, settings: RobotSettings, session: zenoh.Session | None) -> None:
        self.settings = settings
        self.session = session
        self.keys = settings.keys
        self.poses = PoseHistory(tolerance_s=settings.pose_tolerance_s)
        self.base_to_camera = settings.base_to_camera()
        self.floor = np.eye(4)
        self.floor[2, 3] = settings.pose_frame_height
        self.geometry = settings.geometry()
        limits = Limits(max_v=settings.max_v, max_omega=settings.max_omega, max_accel=settings.max_accel,
                        max_alpha=settings.max_alpha, deadman_s=settings.deadman_s,
                        control_hz=settings.control_hz, stop_repeats=settings.stop_repeats)
        self.cmd_key = ros2.bridge_key(settings.cmd_vel_topic, settings.ros_namespace)
        self.gate = VelocityGate(limits, self.send_twist)
        self.gate.estop = session is not None and settings.estop_authority != "none"  # until the authority is heard
        self.latch: EstopLatch | None = None
        self.follower = CommanderFollower(None, self.commander_lost)  # who holds the velocity (lifespan)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.motion = asyncio.Lock()  # one motion skill at a time
        self.frame: RGBDFrame | None = None
        self.recent: deque[RGBDFrame] = deque(maxlen=settings.frames_held)  # for observe {"seq": n}
        self.frame_seq = 0
        self.state_seq = 0
        self.command_seq = 0
        self.collided = False
        self.dropped = _Throttle()
        self.bad_input = _Throttle()
        self._frame_lock = threading.Lock()
        self._last_frame_put = -math.inf
        self._last_state_put = -math.inf

    # -- outputs -----------------------------------------------------------------------------------

    def send_twist(self, v: float, omega: float) -> None:
        """The only place a velocity reaches the robot (called by the gate)."""
        if self.settings.cmd_vel_msgtype == "geometry_msgs/msg/TwistStamped":
            payload = ros2.twist_stamped_cdr(time.time_ns(), v, omega)
        else:
            payload = ros2.twist_cdr(v, omega)
        self._put(self.cmd_key, payload)

    def on_velocity(self, command: VelocityCommand) -> None:
        """A command from the velocity stream (on the loop): what `drive` does, without a reply to send.
        Dropped while a primitive runs or the e-stop is latched (the gate refuses it then)."""
        if self.motion.locked():
            return
        try:
            v, omega, clamped = self.gate.command(command.v, command.omega)
        except PermissionError:  # e-stopped
            return
        self.follower.follow(command.commander)
        self.publish_command(DrivenVelocity(v=command.v, omega=command.omega, seq=command.seq),
                             DriveOutcome(v=v, omega=omega, clamped=clamped))

    def body_state(self) -> BodyState:
        latest = self.poses.latest()
        t = self.floor @ latest.transform if latest is not None else np.eye(4)
        self.state_seq += 1
        return BodyState(seq=self.state_seq, x=float(t[0, 3]), y=float(t[1, 3]), yaw=yaw_of(t),
                         v=self.gate.output[0], omega=self.gate.output[1], estop=self.gate.estop,
                         collided=self.collided, geometry=self.geometry)

    def _put(self, key: str, payload: bytes | str, encoding: str | None = None) -> None:
        """Publish; a session closing under a callback at shutdown is not an error worth a traceback."""
        if self.session is None:
            return
        try:
            self.session.put(key, payload, encoding=encoding)
        except zenoh.ZError as exc:
            log.debug("not published on %s: %s", key, exc)

    def publish_state(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.session is None or (not force and now - self._last_state_put < 1.0 / STATE_HZ):
            return
        self._last_state_put = now
        self._put(self.keys.body_state, self.body_state().model_dump_json(), "application/json")

    def publish_command(self, request: ActRequest | DrivenVelocity, result: ActMotion | DriveOutcome) -> None:
        """What the body just executed, on ``body/command`` (recordings log it; a replayed body answers with it)."""
        self.command_seq += 1
        kind = "act" if isinstance(request, ActRequest) else "drive"
        command = BodyCommand(seq=self.command_seq, kind=kind, request=request, result=result)
        self._put(self.keys.body_command, command.model_dump_json(), "application/json")

    # -- inputs ------------------------------------------------------------------------------------

    def on_odometry(self, sample: zenoh.Sample) -> None:
        try:
            stamp_ns, transform, v, omega = odometry_from_msg(sample.payload.to_bytes())
        except ValueError as exc:
            self.bad_input("ignoring odometry on %s: %s", str(sample.key_expr), exc)
            return
        self.poses.add_odometry(StampedPose(stamp_ns, transform, v, omega))
        self.publish_state()

    def on_localization(self, sample: zenoh.Sample) -> None:
        try:
            stamp_ns, transform = ros2.pose_from_msg(sample.payload.to_bytes(), self.settings.localization_msgtype)
        except ValueError as exc:
            self.bad_input("ignoring localization on %s: %s", str(sample.key_expr), exc)
            return
        if not self.poses.add_localization(stamp_ns, transform):
            self.dropped("localization pose at %d ns is outside the odometry history", stamp_ns)

    def on_camera_frame(self, frame: CameraFrame) -> None:
        """Pair a frame with the pose at its stamp; keep it for ``observe`` and publish it at ``publish_hz``."""
        base = self.poses.at(frame.stamp_ns)
        if base is None:
            self.dropped("frame at %d ns has no odometry around it: not used", frame.stamp_ns)
            return
        camera = self.floor @ base @ self.base_to_camera
        try:
            rgbd = RGBDFrame(seq=self.frame_seq + 1, stamp=frame.stamp_ns / 1e9, intrinsics=frame.intrinsics,
                             pose=Pose.from_matrix(camera), rgb=frame.rgb, depth=frame.depth)
        except ValueError as exc:
            self.bad_input("dropping a frame: %s", exc)
            return
        with self._frame_lock:
            self.frame_seq += 1
            self.frame = rgbd
            self.recent.append(rgbd)
        now = time.monotonic()
        if self.session is not None and now - self._last_frame_put >= 1.0 / self.settings.publish_hz:
            self._last_frame_put = now
            self._put(self.keys.rgbd, encode(rgbd, Encoding.MSGPACK), "application/msgpack")

    def on_estop(self, engaged: bool) -> None:
        """The latch changed (``EstopLatch``: an engage from anyone, a release its authority confirmed)."""
        self.gate.set_estop(engaged)
        self.publish_state(force=True)

    def commander_lost(self, why: str) -> None:
        """The caller whose velocity the gate holds went away (zenoh's or a timer thread): stop now."""
        def stop() -> None:
            log.warning("stopping: %s", why)
            self.gate.stop()

        if self._loop is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(stop)

    # -- for skills --------------------------------------------------------------------------------

    def latest_frame(self) -> RGBDFrame:
        with self._frame_lock:
            frame = self.frame
        if frame is None:
            raise SkillError(BodyError.NO_FRAME, "no camera frame with a pose yet (is odometry arriving?)")
        age = time.time() - frame.stamp
        if age > self.settings.frame_timeout_s:
            raise SkillError(BodyError.STALE_FRAME, f"the newest frame is {age:.1f} s old (camera or odometry stopped?)")
        return frame

    def held_frame(self, seq: int) -> RGBDFrame:
        """A recent frame by number: the one a decision was made on, which perception may not have had on
        ``sensor/rgbd`` (the topic carries ``publish_hz`` of the camera's frames)."""
        with self._frame_lock:
            frame = next((f for f in reversed(self.recent) if f.seq == seq), None)
            newest = self.frame_seq
        if frame is None:
            raise SkillError(BodyError.STALE_FRAME, f"frame {seq} is no longer held (the last {self.recent.maxlen} "
                             f"camera frames are; the newest is {newest})")
        return frame

    def planar_pose(self) -> tuple[float, float, float] | None:
        latest = self.poses.latest()
        if latest is None:
            return None
        t = latest.transform
        return float(t[0, 3]), float(t[1, 3]), yaw_of(t)

    def refuse_if_estopped(self) -> None:
        if self.gate.estop:
            raise SkillError(BodyError.ESTOP, refusal_detail(self.latch) if self.latch is not None
                             else "the e-stop is engaged; release it before moving")

    async def ensure_estop_known(self) -> None:
        """Before a motion: ask the e-stop authority now if its state has not been heard yet."""
        if self.latch is not None:
            await self.latch.ensure_known()


def odometry_from_msg(data: bytes) -> tuple[int, np.ndarray, float, float]:
    """(stamp_ns, base -> odom, forward velocity, yaw rate) of a nav_msgs/Odometry."""
    stamp_ns, transform = ros2.pose_from_msg(data, ros2.ODOMETRY)
    twist = ros2.decode(data, ros2.ODOMETRY).twist.twist
    v, omega = float(twist.linear.x), float(twist.angular.z)
    return stamp_ns, transform, (v if math.isfinite(v) else 0.0), (omega if math.isfinite(omega) else 0.0)


class RosCamera:
    """Colour, aligned depth and camera_info topics through the bridge, paired into frames."""

    def __init__(self, state: RobotState, session: zenoh.Session) -> None:
        s = state.settings
        self.state = state
        self.pairer = FramePairer(state.on_camera_frame, s.pair_tolerance_s, s.max_depth)
        self.compressed = s.color_topic.rstrip("/").endswith("/compressed")
        key = lambda topic: ros2.bridge_key(topic, s.ros_namespace)  # noqa: E731
        self.subscribers = [
            session.declare_subscriber(key(s.color_topic), zenoh.handlers.Callback(self._color, indirect=False)),
            session.declare_subscriber(key(s.depth_topic), zenoh.handlers.Callback(self._depth, indirect=False)),
            session.declare_subscriber(key(s.camera_info_topic), zenoh.handlers.Callback(self._info, indirect=False)),
        ]

    def _color(self, sample: zenoh.Sample) -> None:
        msgtype = ros2.COMPRESSED_IMAGE if self.compressed else ros2.IMAGE
        try:
            stamp_ns, rgb, encoding = ros2.image_from_msg(sample.payload.to_bytes(), msgtype=msgtype)
            if rgb.ndim != 3 or rgb.dtype != np.uint8:
                raise ValueError(f"colour must be rgb8, bgr8, rgba8, bgra8, jpeg or png; got {encoding}")
        except ValueError as exc:
            self.state.bad_input("ignoring a colour image: %s", exc)
            return
        self.pairer.add_color(stamp_ns, rgb)

    def _depth(self, sample: zenoh.Sample) -> None:
        try:
            stamp_ns, depth, encoding = ros2.image_from_msg(sample.payload.to_bytes(),
                                                            depth_scale=self.state.settings.depth_scale)
            if depth.ndim != 2 or depth.dtype != np.float32:
                raise ValueError(f"depth must be 16UC1 or 32FC1, got {encoding}")
        except ValueError as exc:
            self.state.bad_input("ignoring a depth image: %s", exc)
            return
        self.pairer.add_depth(stamp_ns, depth)

    def _info(self, sample: zenoh.Sample) -> None:
        try:
            self.pairer.intrinsics = ros2.intrinsics_from_camera_info(sample.payload.to_bytes())
        except ValueError as exc:
            self.state.bad_input("ignoring camera_info: %s", exc)

    def close(self) -> None:
        for sub in self.subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()


@contextlib.asynccontextmanager
async def robot_lifespan(settings: RobotSettings, session: zenoh.Session) -> AsyncIterator[RobotState]:
    state = RobotState(settings, session)
    loop = asyncio.get_running_loop()
    state._loop = loop
    commanders = Commanders(session, settings.keys)
    commanders.start()
    state.follower = CommanderFollower(commanders, state.commander_lost)
    state.latch = EstopLatch(session, settings.keys, state.on_estop, authority=settings.estop_authority)
    await state.latch.start()
    key = lambda topic: ros2.bridge_key(topic, settings.ros_namespace)  # noqa: E731
    camera: RealSenseCamera | RosCamera
    if settings.camera == "realsense":  # first: without a camera there is nothing to subscribe for
        camera = RealSenseCamera(settings.width, settings.height, settings.fps, settings.realsense_serial,
                                 settings.max_depth)
        camera.start(state.on_camera_frame)
    else:
        camera = RosCamera(state, session)
    subscribers = [
        subscribe_velocity(session, settings.keys.body_velocity,
                           lambda command: loop.call_soon_threadsafe(state.on_velocity, command)),
        session.declare_subscriber(key(settings.odom_topic), zenoh.handlers.Callback(state.on_odometry, indirect=False)),
    ]
    if settings.localization_topic:
        subscribers.append(session.declare_subscriber(
            key(settings.localization_topic), zenoh.handlers.Callback(state.on_localization, indirect=False)))
    control = asyncio.create_task(state.gate.run())
    log.info("robot body: odometry %s, commands %s, camera %s", key(settings.odom_topic), state.cmd_key, settings.camera)
    try:
        yield state
    finally:
        control.cancel()  # the gate's own finally sends the stop
        with contextlib.suppress(asyncio.CancelledError):
            await control
        camera.close()
        for sub in subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()
        await state.latch.close()
        commanders.close()

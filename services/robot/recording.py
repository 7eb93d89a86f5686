"""``agentvln record``: any body's stream (frames, poses, commands, task events) to MCAP.

Frames and poses are written with standard ROS 2 schemas so a run opens in Foxglove (images,
camera_info, /tf, /odom, /cmd_vel); what has no ROS type (body state, executed commands, task
events, e-stop) goes on JSON channels. A replayed body (services/robot/replay.py) rebuilds the
exact frames from these topics: ``/agentvln/frame`` carries each frame's seq, stamp and pose as
JSON (floats round-trip exactly), keyed to the images by their header stamp.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from agentvln.shared.contracts.body import BodyCommand, DriveOutcome, Observation, ObserveRequest
from agentvln.services.robot import ros2
from agentvln.services.robot.mcap_log import McapRecorder
from agentvln.shared.codec import Encoding, decode
from agentvln.shared.config import ZenohSettings
from agentvln.shared.messages import BodyState, Pose, RGBDFrame, parse_estop
from agentvln.shared.skills.client import SkillClient
from agentvln.shared.service import open_session_or_stop

log = logging.getLogger(__name__)

WORLD_FRAME = "world"
CAMERA_FRAME = "camera_color_optical_frame"
BASE_FRAME = "base_link"


class Topics:
    """Where each stream goes in the file (the replay reads the same names)."""

    COLOR = "/camera/color/image_raw"
    DEPTH = "/camera/aligned_depth_to_color/image_raw"
    CAMERA_INFO = "/camera/color/camera_info"
    INSTANCES = "/camera/instances"
    CAMERA_POSE = "/agentvln/camera_pose"
    FRAME = "/agentvln/frame"
    CATEGORIES = "/agentvln/instance_categories"
    TF = "/tf"
    ODOM = "/odom"
    CMD_VEL = "/cmd_vel"
    BODY_STATE = "/agentvln/body_state"
    BODY_COMMAND = "/agentvln/body_command"
    TASK_EVENTS = "/agentvln/task_events"
    ESTOP = "/agentvln/estop"


def stamp_ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def write_frame(rec: McapRecorder, frame: RGBDFrame, log_time_ns: int) -> None:
    """One RGB-D frame as Foxglove-readable images + camera_info + pose + tf, and its exact JSON meta."""
    ns = stamp_ns(frame.stamp)
    pose = frame.pose.matrix
    rec.write_ros(Topics.COLOR, ros2.IMAGE, log_time_ns, ros2.image_cdr(ns, CAMERA_FRAME, frame.rgb, "rgb8"))
    rec.write_ros(Topics.DEPTH, ros2.IMAGE, log_time_ns, ros2.image_cdr(ns, CAMERA_FRAME, frame.depth, "32FC1"))
    rec.write_ros(Topics.CAMERA_INFO, ros2.CAMERA_INFO, log_time_ns,
                  ros2.camera_info_cdr(ns, CAMERA_FRAME, frame.intrinsics))
    if frame.instance is not None:
        rec.write_ros(Topics.INSTANCES, ros2.IMAGE, log_time_ns,
                      ros2.image_cdr(ns, CAMERA_FRAME, frame.instance, "32SC1"))
    rec.write_ros(Topics.CAMERA_POSE, ros2.POSE_STAMPED, log_time_ns, ros2.pose_stamped_cdr(ns, pose, WORLD_FRAME))
    rec.write_ros(Topics.TF, ros2.TF_MESSAGE, log_time_ns, ros2.tf_cdr(ns, [(WORLD_FRAME, CAMERA_FRAME, pose)]))
    rec.write_json(Topics.FRAME, log_time_ns, {
        "seq": frame.seq, "stamp": frame.stamp, "stamp_ns": ns, "position": list(frame.pose.position),
        "orientation": list(frame.pose.orientation), "instances": frame.instance is not None,
    }, "agentvln.FrameMeta")


def _base_matrix(state: BodyState) -> np.ndarray:
    c, s = np.cos(state.yaw), np.sin(state.yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[0, 3], t[1, 3] = state.x, state.y
    return t


def write_body_state(rec: McapRecorder, state: BodyState, log_time_ns: int) -> None:
    ns = stamp_ns(state.stamp)
    base = _base_matrix(state)
    rec.write_json(Topics.BODY_STATE, log_time_ns, state, "agentvln.BodyState")
    rec.write_ros(Topics.ODOM, ros2.ODOMETRY, log_time_ns,
                  ros2.odometry_cdr(ns, base, state.v, state.omega, WORLD_FRAME, BASE_FRAME))
    rec.write_ros(Topics.TF, ros2.TF_MESSAGE, log_time_ns, ros2.tf_cdr(ns, [(WORLD_FRAME, BASE_FRAME, base)]))


def write_command(rec: McapRecorder, command: BodyCommand, log_time_ns: int) -> None:
    rec.write_json(Topics.BODY_COMMAND, log_time_ns, command, "agentvln.BodyCommand")
    if isinstance(command.result, DriveOutcome):  # the velocity the body applied, as ROS tools show cmd_vel
        rec.write_ros(Topics.CMD_VEL, ros2.TWIST, log_time_ns, ros2.twist_cdr(command.result.v, command.result.omega))


class BodyRecorder:
    """Subscribes to one robot's topics and writes them to MCAP from a single writer thread.

    Zenoh callbacks only enqueue (they must never block the session); a full queue drops its
    oldest message rather than stall, and counts it (``dropped``, printed at the end).
    """

    def __init__(self, path: Path, settings: ZenohSettings, body: str = "sim", max_queue: int = 256) -> None:
        self.path = path
        self.settings = settings
        self.body = body
        self.keys = settings.keys
        self.counts: dict[str, int] = {"frames": 0, "states": 0, "commands": 0, "events": 0, "dropped": 0, "bad": 0}
        self._queue: queue.Queue[tuple[str, int, Any] | None] = queue.Queue(maxsize=max_queue)
        self._scene: tuple[str | None, str | None] | None = None
        self._categories_needed = asyncio.Event()

    def _put(self, kind: str, payload: Any) -> None:
        item = (kind, time.time_ns(), payload)
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.counts["dropped"] += 1
            with contextlib.suppress(queue.Empty):
                self._queue.get_nowait()
            self._queue.put_nowait(item)

    def _writer(self, rec: McapRecorder) -> None:
        while (item := self._queue.get()) is not None:
            kind, log_ns, payload = item
            try:
                self._write(rec, kind, log_ns, payload)
            except (ValueError, TypeError) as exc:
                self.counts["bad"] += 1
                log.warning("not recorded (%s): %s", kind, exc)

    def _write(self, rec: McapRecorder, kind: str, log_ns: int, payload: Any) -> None:
        if kind == "frame":
            write_frame(rec, RGBDFrame.model_validate(decode(payload, Encoding.MSGPACK)), log_ns)
            self.counts["frames"] += 1
        elif kind == "state":
            state = BodyState.model_validate_json(payload)
            write_body_state(rec, state, log_ns)
            self.counts["states"] += 1
            if (state.scene_id, state.episode_id) != self._scene:
                self._scene = (state.scene_id, state.episode_id)
                self._loop.call_soon_threadsafe(self._categories_needed.set)
        elif kind == "command":
            write_command(rec, BodyCommand.model_validate_json(payload), log_ns)
            self.counts["commands"] += 1
        elif kind == "event":
            key, data = payload
            rec.write_json(Topics.TASK_EVENTS, log_ns, {"key": key, "event": _json(data)}, "agentvln.TaskEvent")
            self.counts["events"] += 1
        elif kind == "estop":
            rec.write_json(Topics.ESTOP, log_ns, {"engaged": parse_estop(payload)}, "agentvln.EStop")
        elif kind == "categories":
            rec.write_json(Topics.CATEGORIES, log_ns, payload, "agentvln.InstanceCategories")

    async def _fetch_categories(self, client: SkillClient) -> None:
        """A simulator's instance ids mean nothing without its id -> category table: record it per scene."""
        while True:
            await self._categories_needed.wait()
            self._categories_needed.clear()
            try:
                reply = await client.call(f"{self.body}/observe", ObserveRequest(instances=True), output=Observation,
                                          timeout=10)
            except Exception as exc:  # noqa: BLE001 - a real body has none; that is fine
                log.info("no instance categories from %s: %s", self.body, exc)
                continue
            if reply.categories:
                self._put("categories", {str(k): v for k, v in reply.categories.items()})

    async def run(self, stop: asyncio.Event, duration: float | None = None) -> dict[str, int] | None:
        """Record until ``stop`` is set or ``duration`` seconds have passed; returns the counts.

        ``duration`` counts from this call, the wait for the router included. A stop or a duration
        that ends before a router answers returns None: nothing recorded, no file written. A
        caller returning then leaves through ``exit_now_if_opening`` (shared/service.py).
        """
        self._loop = asyncio.get_running_loop()
        halt = asyncio.Event()  # ``stop``, or the end of ``duration``
        watch = asyncio.ensure_future(stop.wait())
        watch.add_done_callback(lambda _: halt.set())
        timer = self._loop.call_later(duration, halt.set) if duration is not None else None
        try:
            session = await open_session_or_stop(self.settings, halt)
            if session is None:
                return None
            try:
                return await self._record(session, halt)
            finally:
                session.close()
        finally:
            watch.cancel()
            if timer is not None:
                timer.cancel()

    async def _record(self, session: zenoh.Session, halt: asyncio.Event) -> dict[str, int]:
        rec = McapRecorder(self.path, metadata={"robot": self.keys.prefix, "body": self.body})
        writer = threading.Thread(target=self._writer, args=(rec,), name="mcap-writer", daemon=True)
        writer.start()
        def cb(kind: str) -> zenoh.handlers.Callback:
            return zenoh.handlers.Callback(lambda s: self._put(kind, s.payload.to_bytes()), indirect=False)

        subs = [
            session.declare_subscriber(self.keys.rgbd, cb("frame")),
            session.declare_subscriber(self.keys.body_state, cb("state")),
            session.declare_subscriber(self.keys.body_command, cb("command")),
            session.declare_subscriber(self.keys.estop, cb("estop")),
            session.declare_subscriber(self.keys.all_task_events, zenoh.handlers.Callback(
                lambda s: self._put("event", (str(s.key_expr), s.payload.to_bytes())), indirect=False)),
        ]
        client = SkillClient(session, self.keys)
        categories = asyncio.create_task(self._fetch_categories(client))
        try:
            await halt.wait()
        finally:
            categories.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await categories
            for sub in subs:
                with contextlib.suppress(Exception):
                    sub.undeclare()
            self._queue.put(None)
            await asyncio.to_thread(writer.join, 30)
            rec.close()
        return self.counts


def _json(data: bytes) -> Any:
    try:
        return json.loads(data)
    except ValueError:
        return {"unparsed": data[:1000].decode("utf-8", "replace")}


def pose_from_meta(meta: dict[str, Any]) -> Pose:
    return Pose(position=tuple(meta["position"]), orientation=tuple(meta["orientation"]))

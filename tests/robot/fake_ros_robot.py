"""A stand-in for a ROS 2 robot behind zenoh-bridge-ros2dds: what the robot body sees on the wire.

It publishes CDR-encoded nav_msgs/Odometry and sensor_msgs/Image + CameraInfo on the Zenoh keys
the bridge would use for the shipped profile's topics, renders the camera with the simulator at
the integrated pose, and drives with whatever geometry_msgs/Twist arrives on ``cmd_vel`` - and,
like the worst real driver, keeps the last command forever, so only the body's own watchdog can
stop it. Run: ``python -m tests.robot.fake_ros_robot`` with AGENTVLN_ZENOH_CONNECT set.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np

from agentvln.services.robot import ros2
from agentvln.services.sim.mjcf import CameraSpec
from agentvln.services.sim.world import SimWorld
from agentvln.shared.config import ZenohSettings
from agentvln.shared.zenoh_session import open_session

ODOM_HZ, CAMERA_HZ = 50.0, 8.0
WIDTH, HEIGHT = 320, 240


def main() -> None:
    settings = ZenohSettings()
    scene = os.environ.get("FAKE_ROBOT_SCENE", "apt1-000003")
    world = SimWorld(camera=CameraSpec(width=WIDTH, height=HEIGHT, hfov_deg=90.0, height_m=1.25))
    world.load(scene)
    session = open_session(settings)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    command = [0.0, 0.0]

    def on_twist(sample) -> None:  # noqa: ANN001 - zenoh.Sample
        try:
            command[:] = ros2.parse_twist(sample.payload.to_bytes())
        except ValueError:
            pass

    sub = session.declare_subscriber(ros2.bridge_key("/cmd_vel"), on_twist)
    odom_key = ros2.bridge_key("/rtabmap/odom")
    keys = {name: ros2.bridge_key(f"/camera/camera/{name}") for name in
            ("color/image_raw", "aligned_depth_to_color/image_raw", "color/camera_info")}
    truth_key = "fake_robot/truth"  # the test compares the body's camera pose with this
    print(json.dumps({"ready": True, "scene": scene}), flush=True)
    dt = 1.0 / ODOM_HZ
    next_frame = 0.0
    try:
        while not stop.is_set():
            tick = time.monotonic()
            world.drive(command[0], command[1], dt)
            body = world.require_body()
            stamp = time.time_ns()
            t = np.eye(4)
            c, s = np.cos(body.yaw), np.sin(body.yaw)
            t[:2, :2] = [[c, -s], [s, c]]
            t[0, 3], t[1, 3] = body.x, body.y
            session.put(odom_key, ros2.odometry_cdr(stamp, t, command[0], command[1], "odom", "base_link"))
            if tick >= next_frame:
                next_frame = tick + 1.0 / CAMERA_HZ
                frame = world.observe()
                bgr = np.ascontiguousarray(frame.rgb[..., ::-1])
                mm = np.clip(np.nan_to_num(frame.depth) * 1000.0, 0, 65535).astype(np.uint16)
                session.put(keys["color/image_raw"], ros2.image_cdr(stamp, "camera_color_optical_frame", bgr, "bgr8"))
                session.put(keys["aligned_depth_to_color/image_raw"],
                            ros2.image_cdr(stamp, "camera_color_optical_frame", mm, "16UC1"))
                session.put(keys["color/camera_info"],
                            ros2.camera_info_cdr(stamp, "camera_color_optical_frame", frame.intrinsics))
                session.put(truth_key, json.dumps({"stamp_ns": stamp, "x": body.x, "y": body.y, "yaw": body.yaw,
                                                   "camera": frame.pose.matrix.tolist(), "v": command[0],
                                                   "omega": command[1]}))
            time.sleep(max(0.0, dt - (time.monotonic() - tick)))
    finally:
        sub.undeclare()
        session.close()
        world.close()


if __name__ == "__main__":
    main()

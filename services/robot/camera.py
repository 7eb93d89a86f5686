"""RGB-D sources for the robot body: a RealSense in this process, or image topics from ROS 2.

Both deliver ``CameraFrame``s: colour (RGB uint8), depth aligned to colour in float32 metres (0 =
no reading), the colour camera's real intrinsics and the capture stamp. Pairing with a pose is the
body's job (services/robot/pose.py), by that stamp.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agentvln.shared.messages import CameraIntrinsics
from agentvln.shared.service import StartupError

log = logging.getLogger(__name__)


class CameraError(StartupError):
    """The camera cannot deliver frames (missing library, no device, stream failure)."""


@dataclass(frozen=True)
class CameraFrame:
    stamp_ns: int
    rgb: np.ndarray  # H x W x 3 uint8
    depth: np.ndarray  # H x W float32 metres, aligned to rgb, 0 = none
    intrinsics: CameraIntrinsics


OnFrame = Callable[[CameraFrame], None]


def clean_depth(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """Float32 metres with every non-finite, negative or too-far reading set to 0 (= no reading)."""
    out = np.asarray(depth, dtype=np.float32)
    bad = ~np.isfinite(out) | (out < 0) | (out > max_depth)
    if bad.any():
        out = out.copy()
        out[bad] = 0.0
    return out


# -- RealSense -------------------------------------------------------------------------------------


def _import_realsense():  # noqa: ANN202 - the module has no stubs
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise CameraError("pyrealsense2 is not installed: pip install 'agentvln[realsense]' (on a Jetson, build "
                          "librealsense with its Python bindings: docs/deploy-go2.md)") from None
    return rs


class RealSenseCamera:
    """Colour + depth aligned to colour from an Intel RealSense (D455 on the Go2), on its own thread."""

    def __init__(self, width: int, height: int, fps: int, serial: str | None = None, max_depth: float = 10.0) -> None:
        self.width, self.height, self.fps, self.serial, self.max_depth = width, height, fps, serial, max_depth
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pipeline = None

    def start(self, on_frame: OnFrame) -> None:
        """Open the device (CameraError with the reason when there is none) and stream on a thread."""
        rs = _import_realsense()
        devices = rs.context().query_devices()
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not serials:
            raise CameraError("no RealSense device found: check the USB 3 cable and `rs-enumerate-devices`; "
                              "or set AGENTVLN_ROBOT_CAMERA=ros to read the camera's ROS topics")
        if self.serial and self.serial not in serials:
            raise CameraError(f"RealSense {self.serial} not found; connected: {', '.join(serials)}")
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(f"RealSense cannot stream {self.width}x{self.height}@{self.fps}: {exc}") from None
        self._pipeline = pipeline
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        i = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        intrinsics = CameraIntrinsics(width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.ppx, cy=i.ppy)
        log.info("RealSense %s: %dx%d@%d, depth scale %.5f m, fx %.1f", serials[0] if not self.serial else self.serial,
                 i.width, i.height, self.fps, scale, i.fx)
        align = rs.align(rs.stream.color)
        self._thread = threading.Thread(target=self._loop, args=(rs, pipeline, align, scale, intrinsics, on_frame),
                                        name="realsense", daemon=True)
        self._thread.start()

    def _loop(self, rs, pipeline, align, scale: float, intrinsics: CameraIntrinsics, on_frame: OnFrame) -> None:  # noqa: ANN001
        while not self._stop.is_set():
            try:
                frames = align.process(pipeline.wait_for_frames(2000))
            except RuntimeError as exc:
                log.error("RealSense: %s", exc)
                continue
            color, depth = frames.get_color_frame(), frames.get_depth_frame()
            if not color or not depth:
                continue
            # global time domain: the host clock, so stamps compare with ROS odometry on the same machine
            stamp_ns = int(color.get_timestamp() * 1e6)
            rgb = np.asanyarray(color.get_data()).copy()
            metres = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(scale)
            on_frame(CameraFrame(stamp_ns, rgb, clean_depth(metres, self.max_depth), intrinsics))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass


# -- ROS 2 topics ------------------------------------------------------------------------------------


class FramePairer:
    """Colour and depth images arrive separately; emit a frame when both carry (nearly) the same stamp."""

    def __init__(self, on_frame: OnFrame, tolerance_s: float, max_depth: float) -> None:
        self.on_frame = on_frame
        self.tolerance_ns = int(tolerance_s * 1e9)
        self.max_depth = max_depth
        self.intrinsics: CameraIntrinsics | None = None
        self._color: deque[tuple[int, np.ndarray]] = deque(maxlen=8)
        self._depth: deque[tuple[int, np.ndarray]] = deque(maxlen=8)
        self._lock = threading.Lock()
        self._last_emitted = -1
        self._warned = 0.0

    def add_color(self, stamp_ns: int, rgb: np.ndarray) -> None:
        with self._lock:
            self._color.append((stamp_ns, rgb))
        self._try_pair()

    def add_depth(self, stamp_ns: int, depth: np.ndarray) -> None:
        with self._lock:
            self._depth.append((stamp_ns, depth))
        self._try_pair()

    def _try_pair(self) -> None:
        with self._lock:
            if self.intrinsics is None or not self._color or not self._depth:
                return
            for cs, rgb in reversed(self._color):  # noqa: B007 - the pair found is used after the break
                if cs <= self._last_emitted:
                    return
                match = min(self._depth, key=lambda d: abs(d[0] - cs))
                if abs(match[0] - cs) <= self.tolerance_ns:
                    break
            else:
                return
            intrinsics = self.intrinsics
            self._last_emitted = cs
        depth = match[1]
        h, w = intrinsics.height, intrinsics.width
        if rgb.shape[:2] != (h, w) or depth.shape != (h, w):
            now = time.monotonic()
            if now - self._warned > 10:
                self._warned = now
                log.warning("dropping frames: colour %s and depth %s must both be %dx%d (depth aligned to colour)",
                            rgb.shape, depth.shape, w, h)
            return
        self.on_frame(CameraFrame(cs, rgb, clean_depth(depth, self.max_depth), intrinsics))

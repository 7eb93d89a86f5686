"""ROS 2 messages as CDR bytes, without a ROS installation.

A robot's ROS 2 graph reaches AgentVLN through zenoh-bridge-ros2dds: every ROS topic becomes a Zenoh key
(:func:`bridge_key`) whose payloads are the DDS-serialised message, i.e. XCDR1 bytes that start with the
4-byte encapsulation header (``00 01 00 00`` for little-endian CDR). This module turns those bytes into
the project's types (poses as 4x4 matrices, images as numpy arrays, :class:`CameraIntrinsics`) and back.

Why rosbags' typestore, pinned to one ROS 2 distribution (:data:`STORE`, Humble): without ROS installed
there are no ``.msg`` files to discover at run time, so the definitions must ship with a library, and a
fixed store makes the wire layout a property of this code rather than of whatever is on the machine.
Humble is the LTS most Jetson deployments run (the Go2's own computer ships Foxy); every type used here
has the same definition, field for field, from Foxy to Kilted (tests/robot/test_ros2.py checks that), so
the bytes are the same whichever of those distributions the robot runs.

Every decoder raises :class:`CdrError` (a ``ValueError``) naming the type for truncated, garbage or
wrong-type bytes, so a service fed junk from a Zenoh CLI logs and keeps running.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from agentvln.shared.messages import CameraIntrinsics, Pose

STORE = Stores.ROS2_HUMBLE
TYPESTORE = get_typestore(STORE)

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
STRING = "std_msgs/msg/String"

SUPPORTED_TYPES: tuple[str, ...] = (
    TWIST, TWIST_STAMPED, ODOMETRY, POSE_WITH_COVARIANCE_STAMPED, POSE_STAMPED,
    IMAGE, COMPRESSED_IMAGE, CAMERA_INFO, TF_MESSAGE, STRING,
)
POSE_TYPES: tuple[str, ...] = (ODOMETRY, POSE_WITH_COVARIANCE_STAMPED, POSE_STAMPED)

CDR_LE_HEADER = b"\x00\x01\x00\x00"
DEFAULT_DEPTH_SCALE = 0.001  # metres per 16UC1 unit: realsense-ros and most depth drivers publish millimetres
_INT32_MAX = 2**31 - 1
_NS = 1_000_000_000


class CdrError(ValueError):
    """Bytes that are not a valid CDR message of the expected type, or a message we cannot use."""


_T = TYPESTORE.types


def _known(msgtype: str) -> None:
    if msgtype not in TYPESTORE.fielddefs:
        raise CdrError(f"unknown ROS 2 message type {msgtype!r} (not in the {STORE.value} typestore)")


# --- generic encode / decode -------------------------------------------------------------------------

def encode(msg: object, msgtype: str) -> bytes:
    """A rosbags message object as little-endian CDR bytes, encapsulation header included (what DDS sends)."""
    _known(msgtype)
    try:
        return bytes(TYPESTORE.serialize_cdr(msg, msgtype, little_endian=True))
    except Exception as exc:  # rosbags raises several kinds for a malformed object
        raise CdrError(f"cannot encode {msgtype}: {exc}") from exc


def decode(data: bytes | bytearray | memoryview, msgtype: str) -> Any:
    """CDR bytes (either byte order) as a rosbags message object; CdrError names the type on bad input."""
    _known(msgtype)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CdrError(f"{msgtype}: expected bytes, got {type(data).__name__}")
    raw = bytes(data)
    if len(raw) < 4 or raw[:2] not in (b"\x00\x00", b"\x00\x01"):
        raise CdrError(f"{msgtype}: not CDR (encapsulation header {raw[:4].hex() or 'missing'}, "
                       f"{len(raw)} bytes)")
    try:
        return TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as exc:  # SerdeError for truncation / size mismatch; keep whatever else out of callers
        raise CdrError(f"{msgtype}: cannot decode {len(raw)} bytes ({exc})") from exc


def message_definition(msgtype: str) -> str:
    """The ``ros2msg`` text of a type with its dependencies (the MCAP / Foxglove schema format)."""
    _known(msgtype)
    return TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0]


# --- zenoh-bridge-ros2dds key mapping ----------------------------------------------------------------

_ROS_TOKEN = re.compile(r"^[A-Za-z0-9_]+$")


def _ros_segments(name: str, what: str) -> list[str]:
    if not isinstance(name, str):
        raise ValueError(f"{what} must be a string, got {type(name).__name__}")
    stripped = name[1:] if name.startswith("/") else name
    if stripped == "":
        return []
    if stripped.endswith("/"):
        raise ValueError(f"{what} {name!r} must not end with '/'")
    segments = stripped.split("/")
    for segment in segments:
        if not _ROS_TOKEN.match(segment):
            raise ValueError(f"{what} {name!r}: segment {segment!r} is not a ROS 2 name token "
                             "(letters, digits, underscore)")
    return segments


def bridge_key(topic: str, namespace: str = "") -> str:
    """The Zenoh key zenoh-bridge-ros2dds routes a ROS 2 topic on.

    The bridge's ``ros2_name_to_key_expr`` (zenoh-plugin-ros2dds/src/ros2_utils.rs) drops the leading
    '/' of the fully qualified topic name; with its ``namespace`` option set (default "/"), the key is
    ``namespace[1:] / topic[1:]``, and that prefix applies to absolute topics too (``/tf`` of a bridge with
    namespace ``/go2`` is ``go2/tf``; DEFAULT_CONFIG.json5 and the README's "Easy multi-robots via
    Namespace configuration"). So ``/cmd_vel`` -> ``cmd_vel``; namespace ``/go2`` -> ``go2/cmd_vel``.
    ``namespace`` may be given with or without its leading '/'; "" and "/" mean none. A topic without a
    leading '/' is taken as absolute (the bridge only sees fully qualified names). rmw_zenoh uses a
    different scheme (``<domain>/<topic>/<type>/<hash>``) that this does not produce.
    """
    topic_segments = _ros_segments(topic, "topic")
    if not topic_segments:
        raise ValueError(f"topic {topic!r} is empty")
    return "/".join(_ros_segments(namespace, "namespace") + topic_segments)


# --- time --------------------------------------------------------------------------------------------

def stamp_to_ns(sec: int, nanosec: int) -> int:
    """builtin_interfaces/Time as integer nanoseconds (exact: no float rounding of 19-digit stamps)."""
    if not 0 <= nanosec < _NS:
        raise CdrError(f"builtin_interfaces/Time nanosec must be in [0, 1e9), got {nanosec}")
    return int(sec) * _NS + int(nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds as (sec, nanosec); ROS 2 Time holds int32 seconds, so 0 <= stamp < 2038."""
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise ValueError(f"a stamp is integer nanoseconds, got {type(stamp_ns).__name__}")
    sec, nanosec = divmod(int(stamp_ns), _NS)
    if not 0 <= sec <= _INT32_MAX:
        raise ValueError(f"stamp {stamp_ns} ns is outside ROS 2 Time (0 .. 2**31-1 s)")
    return sec, nanosec


def _time(stamp_ns: int) -> Any:
    sec, nanosec = ns_to_stamp(stamp_ns)
    return _T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(stamp_ns: int, frame_id: str) -> Any:
    if not isinstance(frame_id, str):
        raise ValueError(f"frame_id must be a string, got {type(frame_id).__name__}")
    return _T["std_msgs/msg/Header"](stamp=_time(stamp_ns), frame_id=frame_id)


def _header_ns(header: Any, msgtype: str) -> int:
    try:
        return stamp_to_ns(header.stamp.sec, header.stamp.nanosec)
    except CdrError as exc:
        raise CdrError(f"{msgtype}: {exc}") from None


def header_from_msg(data: bytes, msgtype: str) -> tuple[int, str]:
    """(stamp_ns, frame_id) of any message with a std_msgs/Header: which frame a pose or image is in."""
    msg = decode(data, msgtype)
    header = getattr(msg, "header", None)
    if header is None:
        raise CdrError(f"{msgtype} has no header")
    return _header_ns(header, msgtype), header.frame_id


# --- velocity ----------------------------------------------------------------------------------------

def _finite(what: str, *values: float) -> None:
    if not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite numbers, got {values}")


def _twist(v: float, omega: float) -> Any:
    _finite("twist (v, omega)", v, omega)
    vec = _T["geometry_msgs/msg/Vector3"]
    return _T[TWIST](linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(omega)))


def twist_cdr(v: float, omega: float) -> bytes:
    """geometry_msgs/Twist for a planar base: forward ``v`` m/s (linear.x), turn ``omega`` rad/s (angular.z)."""
    return encode(_twist(v, omega), TWIST)


def twist_stamped_cdr(stamp_ns: int, v: float, omega: float, frame_id: str = "base_link") -> bytes:
    """geometry_msgs/TwistStamped, for drivers (Nav2 on Jazzy and later) that want a stamped command."""
    return encode(_T[TWIST_STAMPED](header=_header(stamp_ns, frame_id), twist=_twist(v, omega)), TWIST_STAMPED)


def parse_twist(data: bytes, msgtype: str = TWIST) -> tuple[float, float]:
    """(v, omega) from a Twist or TwistStamped: linear.x and angular.z; the other components are ignored."""
    if msgtype not in (TWIST, TWIST_STAMPED):
        raise CdrError(f"parse_twist reads {TWIST} or {TWIST_STAMPED}, not {msgtype}")
    msg = decode(data, msgtype)
    twist = msg.twist if msgtype == TWIST_STAMPED else msg
    v, omega = float(twist.linear.x), float(twist.angular.z)
    if not (math.isfinite(v) and math.isfinite(omega)):
        raise CdrError(f"{msgtype}: non-finite velocity (v={v}, omega={omega})")
    return v, omega


# --- poses -------------------------------------------------------------------------------------------

def _matrix_from_ros_pose(pose: Any, msgtype: str) -> np.ndarray:
    p, q = pose.position, pose.orientation
    position = (float(p.x), float(p.y), float(p.z))
    quat = (float(q.w), float(q.x), float(q.y), float(q.z))
    if not all(math.isfinite(c) for c in position):
        raise CdrError(f"{msgtype}: non-finite position {position}")
    norm = math.sqrt(sum(c * c for c in quat))
    if not math.isfinite(norm) or norm < 1e-9:
        raise CdrError(f"{msgtype}: orientation must be a finite non-zero quaternion, got "
                       f"(x={q.x}, y={q.y}, z={q.z}, w={q.w})")
    return Pose(position=position, orientation=quat).matrix  # Pose normalises the quaternion


def pose_from_msg(data: bytes, msgtype: str) -> tuple[int, np.ndarray]:
    """(stamp_ns, 4x4 float64) of the child/base frame in the header frame (odom or map: our world).

    Reads nav_msgs/Odometry (``/odom``), geometry_msgs/PoseWithCovarianceStamped (RTAB-Map's
    ``localization_pose``) or geometry_msgs/PoseStamped. The quaternion is normalised; a zero or
    non-finite one (an uninitialised publisher) is a CdrError, never a silent identity.
    """
    if msgtype not in POSE_TYPES:
        raise CdrError(f"pose_from_msg reads {', '.join(POSE_TYPES)}; not {msgtype}")
    msg = decode(data, msgtype)
    pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
    return _header_ns(msg.header, msgtype), _matrix_from_ros_pose(pose, msgtype)


def _ros_pose(transform: np.ndarray) -> Any:
    pose = Pose.from_matrix(np.asarray(transform, dtype=float))  # rejects non-4x4 / non-rotation
    w, x, y, z = pose.orientation
    px, py, pz = pose.position
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
        orientation=_T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )


def odometry_cdr(stamp_ns: int, transform: np.ndarray, v: float = 0.0, omega: float = 0.0,
                 frame_id: str = "odom", child_frame_id: str = "base_link") -> bytes:
    """nav_msgs/Odometry: pose of ``child_frame_id`` in ``frame_id``, twist (v, omega) in the child frame.

    Covariances are zero (unknown), as most simulators publish them.
    """
    if not isinstance(child_frame_id, str):
        raise ValueError("child_frame_id must be a string")
    zeros = np.zeros(36, dtype=np.float64)
    msg = _T[ODOMETRY](
        header=_header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](pose=_ros_pose(transform), covariance=zeros),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(v, omega), covariance=zeros.copy()),
    )
    return encode(msg, ODOMETRY)


def pose_stamped_cdr(stamp_ns: int, transform: np.ndarray, frame_id: str = "map") -> bytes:
    """geometry_msgs/PoseStamped of a 4x4 child-to-``frame_id`` transform."""
    return encode(_T[POSE_STAMPED](header=_header(stamp_ns, frame_id), pose=_ros_pose(transform)), POSE_STAMPED)


def pose_with_covariance_stamped_cdr(stamp_ns: int, transform: np.ndarray, frame_id: str = "map") -> bytes:
    """geometry_msgs/PoseWithCovarianceStamped (RTAB-Map's localization_pose type), zero covariance."""
    pwc = _T["geometry_msgs/msg/PoseWithCovariance"](pose=_ros_pose(transform),
                                                      covariance=np.zeros(36, dtype=np.float64))
    msg = _T[POSE_WITH_COVARIANCE_STAMPED](header=_header(stamp_ns, frame_id), pose=pwc)
    return encode(msg, POSE_WITH_COVARIANCE_STAMPED)


# --- tf ----------------------------------------------------------------------------------------------

def tf_cdr(stamp_ns: int, transforms: Sequence[tuple[str, str, np.ndarray]]) -> bytes:
    """tf2_msgs/TFMessage from (parent, child, 4x4 child->parent) triples: what Foxglove's 3D panel needs."""
    items = []
    for parent, child, transform in transforms:
        pose = _ros_pose(transform)
        t = _T["geometry_msgs/msg/Transform"](
            translation=_T["geometry_msgs/msg/Vector3"](x=pose.position.x, y=pose.position.y, z=pose.position.z),
            rotation=pose.orientation,
        )
        if not isinstance(child, str):
            raise ValueError("child frame must be a string")
        items.append(_T["geometry_msgs/msg/TransformStamped"](
            header=_header(stamp_ns, parent), child_frame_id=child, transform=t))
    return encode(_T[TF_MESSAGE](transforms=items), TF_MESSAGE)


def transforms_from_tf(data: bytes) -> list[tuple[int, str, str, np.ndarray]]:
    """(stamp_ns, parent, child, 4x4 child->parent) for each transform of a tf2_msgs/TFMessage."""
    msg = decode(data, TF_MESSAGE)
    out = []
    for item in msg.transforms:
        t = item.transform
        pose = _T["geometry_msgs/msg/Pose"](
            position=_T["geometry_msgs/msg/Point"](x=t.translation.x, y=t.translation.y, z=t.translation.z),
            orientation=t.rotation,
        )
        out.append((_header_ns(item.header, TF_MESSAGE), item.header.frame_id, item.child_frame_id,
                    _matrix_from_ros_pose(pose, TF_MESSAGE)))
    return out


# --- strings -----------------------------------------------------------------------------------------

def string_cdr(text: str) -> bytes:
    """std_msgs/String."""
    if not isinstance(text, str):
        raise ValueError(f"std_msgs/String holds a str, got {type(text).__name__}")
    return encode(_T[STRING](data=text), STRING)


def parse_string(data: bytes) -> str:
    """The text of a std_msgs/String."""
    return decode(data, STRING).data


# --- images ------------------------------------------------------------------------------------------

# encoding -> (numpy dtype without byte order, channels)
_RAW_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4), "mono8": ("u1", 1),
    "16UC1": ("u2", 1), "32FC1": ("f4", 1), "32SC1": ("i4", 1),
}
DECODABLE_ENCODINGS: tuple[str, ...] = tuple(_RAW_ENCODINGS)
ENCODABLE_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "mono8", "16UC1", "32FC1", "32SC1")


def _to_rgb(pixels: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "bgr8":
        return pixels[..., ::-1]
    if encoding == "rgba8":
        return pixels[..., :3]
    if encoding == "bgra8":
        return pixels[..., 2::-1]
    return pixels


def _natural(pixels: np.ndarray, encoding: str, depth_scale: float) -> np.ndarray:
    """Colour -> RGB uint8 HxWx3; mono8 -> HxW uint8; 16UC1 -> float32 metres (0 stays 0); 32FC1 -> float32."""
    if encoding == "16UC1":
        return (pixels.astype(np.float64) * depth_scale).astype(np.float32)
    if encoding in ("rgb8", "bgr8", "rgba8", "bgra8"):
        return np.ascontiguousarray(_to_rgb(pixels, encoding))
    return np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder("=")))


def _check_depth_scale(depth_scale: float) -> None:
    if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number of metres per unit, got {depth_scale!r}")


def _raw_pixels(msg: Any) -> np.ndarray:
    """The HxW[xC] pixel array of a sensor_msgs/Image, honouring ``step`` padding and ``is_bigendian``."""
    encoding = msg.encoding
    if encoding not in _RAW_ENCODINGS:
        raise CdrError(f"{IMAGE}: unsupported encoding {encoding!r}; supported: {', '.join(DECODABLE_ENCODINGS)}")
    kind, channels = _RAW_ENCODINGS[encoding]
    dtype = np.dtype((">" if msg.is_bigendian else "<") + kind)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * dtype.itemsize
    if height <= 0 or width <= 0:
        raise CdrError(f"{IMAGE}: empty image ({width}x{height})")
    if step < row_bytes:
        raise CdrError(f"{IMAGE}: step {step} is shorter than a {width}-pixel {encoding} row ({row_bytes} bytes)")
    buf = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if buf.size < step * height:
        raise CdrError(f"{IMAGE}: {buf.size} data bytes, {encoding} {width}x{height} with step {step} "
                       f"needs {step * height}")
    rows = np.ascontiguousarray(buf[: step * height].reshape(height, step)[:, :row_bytes])
    pixels = rows.view(dtype).reshape(height, width, channels)
    return pixels[..., 0] if channels == 1 else pixels


def image_from_msg(data: bytes, depth_scale: float = DEFAULT_DEPTH_SCALE,
                   msgtype: str = IMAGE) -> tuple[int, np.ndarray, str]:
    """(stamp_ns, array, wire encoding) of a sensor_msgs/Image or CompressedImage.

    The array is in the project's conventions whatever the wire format: colour (rgb8, bgr8, rgba8, bgra8,
    jpeg/png) comes back RGB HxWx3 uint8; mono8 HxW uint8; 16UC1 depth float32 metres
    (``value * depth_scale``; 0 stays 0 = no reading); 32FC1 float32 as sent (metres; REP 117's NaN/inf
    kept); 32SC1 int32. The encoding returned is the one on the wire, so the caller can tell depth from
    colour. CompressedImage: jpeg / png through OpenCV, and ``compressedDepth`` png (image_transport's
    16UC1 depth) as metres.
    """
    _check_depth_scale(depth_scale)
    if msgtype == COMPRESSED_IMAGE:
        return _compressed_image_from_msg(data, depth_scale)
    if msgtype != IMAGE:
        raise CdrError(f"image_from_msg reads {IMAGE} or {COMPRESSED_IMAGE}, not {msgtype}")
    msg = decode(data, IMAGE)
    pixels = _raw_pixels(msg)
    return _header_ns(msg.header, IMAGE), _natural(pixels, msg.encoding, depth_scale), msg.encoding


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _imdecode(payload: np.ndarray, what: str) -> np.ndarray:
    try:
        image = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED) if payload.size else None
    except cv2.error as exc:
        raise CdrError(f"{COMPRESSED_IMAGE}: cannot decode {what} ({exc})") from None
    if image is None:
        raise CdrError(f"{COMPRESSED_IMAGE}: {payload.size} bytes are not a decodable {what} image")
    return image


def _compressed_image_from_msg(data: bytes, depth_scale: float) -> tuple[int, np.ndarray, str]:
    msg = decode(data, COMPRESSED_IMAGE)
    stamp = _header_ns(msg.header, COMPRESSED_IMAGE)
    fmt = msg.format
    source = fmt.split(";")[0].strip() if ";" in fmt else ""
    payload = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if "compresseddepth" in fmt.lower():
        return stamp, _compressed_depth(payload, fmt, source, depth_scale), "16UC1"
    image = _imdecode(payload, fmt or "jpeg/png")
    if image.ndim == 2 and image.dtype == np.uint16:  # e.g. "16UC1; png compressed"
        return stamp, (image.astype(np.float64) * depth_scale).astype(np.float32), "16UC1"
    if image.dtype != np.uint8:
        raise CdrError(f"{COMPRESSED_IMAGE}: unsupported {image.dtype} pixels (format {fmt!r})")
    if image.ndim == 2:
        return stamp, image, "mono8"
    rgb = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return stamp, rgb, source if source in ("rgb8", "bgr8", "rgba8", "bgra8") else "rgb8"


def _compressed_depth(payload: np.ndarray, fmt: str, source: str, depth_scale: float) -> np.ndarray:
    """image_transport's compressedDepth: a 12-byte ConfigHeader (format, 2 floats), then a 16-bit PNG."""
    if source and source != "16UC1":
        raise CdrError(f"{COMPRESSED_IMAGE}: compressedDepth of {source!r} is not supported (16UC1 only)")
    start = bytes(payload[:64]).find(_PNG_MAGIC)
    if start < 0:
        raise CdrError(f"{COMPRESSED_IMAGE}: compressedDepth payload holds no PNG (format {fmt!r}; RVL unsupported)")
    image = _imdecode(payload[start:], "compressedDepth png")
    if image.ndim != 2 or image.dtype != np.uint16:
        raise CdrError(f"{COMPRESSED_IMAGE}: compressedDepth PNG is {image.dtype} {image.shape}, expected 16-bit")
    return (image.astype(np.float64) * depth_scale).astype(np.float32)


def _image_pixels(array: np.ndarray, encoding: str, depth_scale: float) -> np.ndarray:
    """Check (and for 16UC1-from-metres, convert) an array for ``encoding``; returns the wire pixels."""
    a = np.asarray(array)
    if encoding in ("rgb8", "bgr8"):
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"{encoding} needs an HxWx3 uint8 array, got {a.dtype} {a.shape}")
        return a
    if a.ndim != 2:
        raise ValueError(f"{encoding} needs an HxW array, got shape {a.shape}")
    wanted = {"mono8": np.uint8, "32FC1": np.float32, "32SC1": np.int32}
    if encoding in wanted:
        if a.dtype != wanted[encoding]:
            raise ValueError(f"{encoding} needs {np.dtype(wanted[encoding])}, got {a.dtype}")
        return a
    if a.dtype == np.uint16:
        return a
    if a.dtype.kind != "f":
        raise ValueError(f"16UC1 needs uint16 units or float metres, got {a.dtype}")
    _check_depth_scale(depth_scale)
    with np.errstate(invalid="ignore", over="ignore"):
        units = np.rint(a.astype(np.float64) / depth_scale)
        units[~np.isfinite(units) | (units < 0) | (units > 65535)] = 0  # out of range = no reading
    return units.astype(np.uint16)


def image_cdr(stamp_ns: int, frame_id: str, array: np.ndarray, encoding: str,
              depth_scale: float = DEFAULT_DEPTH_SCALE) -> bytes:
    """sensor_msgs/Image, little-endian and unpadded (step = width * bytes per pixel).

    rgb8 / bgr8 from HxWx3 uint8; mono8 from HxW uint8; 32FC1 from float32 metres; 32SC1 from int32
    (instance ids); 16UC1 from uint16 units, or from float metres divided by ``depth_scale`` (NaN,
    negative or out-of-range become 0, ROS's "no reading").
    """
    if encoding not in ENCODABLE_ENCODINGS:
        raise ValueError(f"cannot encode {encoding!r}; supported: {', '.join(ENCODABLE_ENCODINGS)}")
    pixels = _image_pixels(array, encoding, depth_scale)
    height, width = pixels.shape[:2]
    if height == 0 or width == 0:
        raise ValueError(f"empty image {pixels.shape}")
    wire = np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder("<"))
    msg = _T[IMAGE](header=_header(stamp_ns, frame_id), height=height, width=width, encoding=encoding,
                    is_bigendian=0, step=wire.nbytes // height, data=wire.view(np.uint8).reshape(-1))
    return encode(msg, IMAGE)


def compressed_image_cdr(stamp_ns: int, frame_id: str, rgb: np.ndarray, fmt: str = "jpeg",
                         quality: int = 90) -> bytes:
    """sensor_msgs/CompressedImage (jpeg or png) of an HxWx3 uint8 RGB image: a small recording of colour."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or 0 in a.shape:
        raise ValueError(f"compressed_image_cdr needs an HxWx3 uint8 RGB array, got {a.dtype} {a.shape}")
    if fmt not in ("jpeg", "png"):
        raise ValueError(f"format must be 'jpeg' or 'png', got {fmt!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", cv2.cvtColor(a, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {a.shape} image as {fmt}")
    msg = _T[COMPRESSED_IMAGE](header=_header(stamp_ns, frame_id), format=fmt,
                               data=np.asarray(buf, dtype=np.uint8).reshape(-1))
    return encode(msg, COMPRESSED_IMAGE)


# --- camera info -------------------------------------------------------------------------------------

def intrinsics_from_camera_info(data: bytes, use_projection: bool = False) -> CameraIntrinsics:
    """CameraIntrinsics from sensor_msgs/CameraInfo's K (or P, for rectified ``image_rect`` topics).

    ROS and this project both put pixel centres at integer coordinates, so fx, fy, cx, cy carry over
    unchanged. Distortion is not applied: realsense-ros's aligned colour/depth is treated as pinhole.
    Uncalibrated (fx <= 0), non-finite, binned or ROI-cropped camera infos are CdrErrors.
    """
    msg = decode(data, CAMERA_INFO)
    m = np.asarray(msg.p if use_projection else msg.k, dtype=np.float64)
    fx, cx, fy, cy = (m[0], m[2], m[5], m[6]) if use_projection else (m[0], m[2], m[4], m[5])
    matrix = "P" if use_projection else "K"
    if not all(math.isfinite(c) for c in (fx, fy, cx, cy)):
        raise CdrError(f"{CAMERA_INFO}: non-finite {matrix} {m.tolist()}")
    if fx <= 0 or fy <= 0:
        raise CdrError(f"{CAMERA_INFO}: {matrix} has fx={fx}, fy={fy}; an uncalibrated camera (need > 0)")
    if not (0 < msg.width <= 16384 and 0 < msg.height <= 16384):
        raise CdrError(f"{CAMERA_INFO}: image size {msg.width}x{msg.height} out of range")
    if msg.binning_x > 1 or msg.binning_y > 1 or (msg.roi.width, msg.roi.height) not in ((0, 0), (msg.width, msg.height)):
        raise CdrError(f"{CAMERA_INFO}: binning / region of interest are not supported")
    return CameraIntrinsics(width=int(msg.width), height=int(msg.height), fx=float(fx), fy=float(fy),
                            cx=float(cx), cy=float(cy))


def camera_info_cdr(stamp_ns: int, frame_id: str, intrinsics: CameraIntrinsics) -> bytes:
    """sensor_msgs/CameraInfo of a pinhole camera: K, R = I, P = [K | 0], plumb_bob with zero distortion."""
    if not isinstance(intrinsics, CameraIntrinsics):
        raise ValueError(f"expected CameraIntrinsics, got {type(intrinsics).__name__}")
    i = intrinsics
    k = np.array([i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0], dtype=np.float64)
    p = np.array([i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=np.float64)
    roi = _T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    msg = _T[CAMERA_INFO](
        header=_header(stamp_ns, frame_id), height=i.height, width=i.width, distortion_model="plumb_bob",
        d=np.zeros(5, dtype=np.float64), k=k, r=np.eye(3, dtype=np.float64).reshape(-1), p=p,
        binning_x=0, binning_y=0, roi=roi,
    )
    return encode(msg, CAMERA_INFO)

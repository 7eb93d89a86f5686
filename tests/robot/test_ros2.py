"""ROS 2 CDR messages without ROS: checked against the ROS 2 definitions and hand-computed bytes."""

from __future__ import annotations

import math
import random
import struct

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from agentvln.services.robot import ros2
from agentvln.services.robot.ros2 import CdrError
from agentvln.shared.messages import CameraIntrinsics, Pose

T = ros2.TYPESTORE.types
HEADER = [("stamp", "builtin_interfaces/msg/Time"), ("frame_id", "string")]

# Field names and types as written in the ROS 2 .msg files (common_interfaces, rcl_interfaces, geometry2),
# comments and constants left out. The typestore must agree, or our bytes are not what the robot sends.
EXPECTED_FIELDS: dict[str, list[tuple[str, str]]] = {
    "builtin_interfaces/msg/Time": [("sec", "int32"), ("nanosec", "uint32")],
    "std_msgs/msg/Header": HEADER,
    "std_msgs/msg/String": [("data", "string")],
    "geometry_msgs/msg/Vector3": [("x", "float64"), ("y", "float64"), ("z", "float64")],
    "geometry_msgs/msg/Point": [("x", "float64"), ("y", "float64"), ("z", "float64")],
    "geometry_msgs/msg/Quaternion": [("x", "float64"), ("y", "float64"), ("z", "float64"), ("w", "float64")],
    "geometry_msgs/msg/Pose": [("position", "geometry_msgs/msg/Point"),
                               ("orientation", "geometry_msgs/msg/Quaternion")],
    "geometry_msgs/msg/PoseStamped": [("header", "std_msgs/msg/Header"), ("pose", "geometry_msgs/msg/Pose")],
    "geometry_msgs/msg/PoseWithCovariance": [("pose", "geometry_msgs/msg/Pose"), ("covariance", "float64[36]")],
    "geometry_msgs/msg/PoseWithCovarianceStamped": [("header", "std_msgs/msg/Header"),
                                                    ("pose", "geometry_msgs/msg/PoseWithCovariance")],
    "geometry_msgs/msg/Twist": [("linear", "geometry_msgs/msg/Vector3"), ("angular", "geometry_msgs/msg/Vector3")],
    "geometry_msgs/msg/TwistStamped": [("header", "std_msgs/msg/Header"), ("twist", "geometry_msgs/msg/Twist")],
    "geometry_msgs/msg/TwistWithCovariance": [("twist", "geometry_msgs/msg/Twist"), ("covariance", "float64[36]")],
    "geometry_msgs/msg/Transform": [("translation", "geometry_msgs/msg/Vector3"),
                                    ("rotation", "geometry_msgs/msg/Quaternion")],
    "geometry_msgs/msg/TransformStamped": [("header", "std_msgs/msg/Header"), ("child_frame_id", "string"),
                                           ("transform", "geometry_msgs/msg/Transform")],
    "tf2_msgs/msg/TFMessage": [("transforms", "geometry_msgs/msg/TransformStamped[]")],
    "nav_msgs/msg/Odometry": [("header", "std_msgs/msg/Header"), ("child_frame_id", "string"),
                              ("pose", "geometry_msgs/msg/PoseWithCovariance"),
                              ("twist", "geometry_msgs/msg/TwistWithCovariance")],
    "sensor_msgs/msg/Image": [("header", "std_msgs/msg/Header"), ("height", "uint32"), ("width", "uint32"),
                              ("encoding", "string"), ("is_bigendian", "uint8"), ("step", "uint32"),
                              ("data", "uint8[]")],
    "sensor_msgs/msg/CompressedImage": [("header", "std_msgs/msg/Header"), ("format", "string"),
                                        ("data", "uint8[]")],
    "sensor_msgs/msg/RegionOfInterest": [("x_offset", "uint32"), ("y_offset", "uint32"), ("height", "uint32"),
                                         ("width", "uint32"), ("do_rectify", "bool")],
    "sensor_msgs/msg/CameraInfo": [("header", "std_msgs/msg/Header"), ("height", "uint32"), ("width", "uint32"),
                                   ("distortion_model", "string"), ("d", "float64[]"), ("k", "float64[9]"),
                                   ("r", "float64[9]"), ("p", "float64[12]"), ("binning_x", "uint32"),
                                   ("binning_y", "uint32"), ("roi", "sensor_msgs/msg/RegionOfInterest")],
}


def _type_name(desc: tuple) -> str:
    kind, arg = desc
    if kind.name == "BASE":
        return arg[0]
    if kind.name == "NAME":
        return arg
    inner, length = arg
    return f"{_type_name(inner)}[{length if kind.name == 'ARRAY' else ''}]"


def _fields(store, msgtype: str) -> list[tuple[str, str]]:
    return [(name, _type_name(desc)) for name, desc in store.fielddefs[msgtype][1]]


def _pose(x=1.0, y=-2.0, z=0.3, yaw=0.7, roll=0.2) -> np.ndarray:
    rz = Pose.from_planar(0, 0, yaw).rotation
    c, s = math.cos(roll), math.sin(roll)
    rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return Pose.from_rotation(rz @ rx, (x, y, z)).matrix


# --- definitions -------------------------------------------------------------------------------------

def test_store_is_the_fixed_humble_store() -> None:
    assert ros2.STORE is Stores.ROS2_HUMBLE
    assert set(ros2.SUPPORTED_TYPES) <= set(EXPECTED_FIELDS)


@pytest.mark.parametrize("msgtype", sorted(EXPECTED_FIELDS))
def test_typestore_fields_match_ros2_msg_files(msgtype: str) -> None:
    assert _fields(ros2.TYPESTORE, msgtype) == EXPECTED_FIELDS[msgtype]


@pytest.mark.parametrize("store", [Stores.ROS2_FOXY, Stores.ROS2_IRON, Stores.ROS2_JAZZY, Stores.ROS2_KILTED])
def test_used_types_are_identical_from_foxy_to_kilted(store: Stores) -> None:
    """Why one pinned store serves a Go2 on Foxy and a Jetson on Humble or Jazzy alike."""
    other = get_typestore(store)
    for msgtype in EXPECTED_FIELDS:
        assert _fields(other, msgtype) == EXPECTED_FIELDS[msgtype], (store, msgtype)


def test_message_definition_is_ros2msg_with_dependencies() -> None:
    text = ros2.message_definition(ros2.ODOMETRY)
    assert text.splitlines()[0] == "std_msgs/Header header"
    for dep in ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: geometry_msgs/Quaternion"]:
        assert dep in text
    with pytest.raises(CdrError, match="unknown"):
        ros2.message_definition("unitree_go/msg/SportModeState")


# --- exact bytes -------------------------------------------------------------------------------------

def test_twist_is_4_plus_48_bytes_with_doubles_at_documented_offsets() -> None:
    data = ros2.twist_cdr(0.4, -0.25)
    assert len(data) == 4 + 48 and data[:4] == b"\x00\x01\x00\x00"
    # linear.{x,y,z} then angular.{x,y,z}, 8-byte doubles right after the encapsulation header
    assert [struct.unpack_from("<d", data, 4 + 8 * i)[0] for i in range(6)] == [0.4, 0, 0, 0, 0, -0.25]
    assert ros2.parse_twist(data) == (0.4, -0.25)


def _hand_pose_stamped() -> bytes:
    """PoseStamped{stamp 12 s + 345 ns, frame "odom", position (1, 2, 3), orientation (0, 0, 0, 1)}.

    CDR alignment counts from the end of the 4-byte encapsulation header: sec @0, nanosec @4, string
    length 5 (with NUL) @8, "odom\\0" @12..16, 7 bytes pad to the 8-aligned double @24, then 7 doubles.
    """
    body = struct.pack("<iII", 12, 345, 5) + b"odom\x00" + b"\x00" * 7
    assert len(body) == 24
    body += struct.pack("<7d", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    return b"\x00\x01\x00\x00" + body


def test_hand_built_pose_stamped_decodes_and_encodes_identically() -> None:
    data = _hand_pose_stamped()
    assert len(data) == 4 + 24 + 56
    stamp, matrix = ros2.pose_from_msg(data, ros2.POSE_STAMPED)
    assert stamp == 12 * 10**9 + 345
    expected = np.eye(4)
    expected[:3, 3] = [1, 2, 3]
    np.testing.assert_array_equal(matrix, expected)
    assert ros2.header_from_msg(data, ros2.POSE_STAMPED) == (stamp, "odom")
    assert ros2.pose_stamped_cdr(stamp, expected, "odom") == data


def test_big_endian_cdr_decodes() -> None:
    """DDS may send big-endian CDR (header 00 00); readers must honour it."""
    data = b"\x00\x00\x00\x00" + struct.pack(">6d", 1.5, 0, 0, 0, 0, 0.5)
    assert ros2.parse_twist(data) == (1.5, 0.5)


def test_hand_built_image_decodes() -> None:
    """Image{stamp 1 s, frame "c", 1x2 mono8 [7, 9], step 2}; offsets count from after the 4-byte header.

    sec @0, nanosec @4, len 2 @8, "c\\0" @12, pad to 16; height @16, width @20; len 6 @24, "mono8\\0" @28..34;
    is_bigendian (uint8, alignment 1) @34, 1 pad byte; step @36, data length @40, data @44..46.
    """
    body = struct.pack("<iII", 1, 0, 2) + b"c\x00" + b"\x00\x00"
    body += struct.pack("<III", 1, 2, 6) + b"mono8\x00"
    body += b"\x00" + b"\x00" + struct.pack("<II", 2, 2) + bytes([7, 9])
    assert len(body) == 46
    data = b"\x00\x01\x00\x00" + body
    stamp, pixels, encoding = ros2.image_from_msg(data)
    assert (stamp, encoding) == (10**9, "mono8")
    np.testing.assert_array_equal(pixels, [[7, 9]])
    assert ros2.image_cdr(10**9, "c", np.array([[7, 9]], np.uint8), "mono8") == data


# --- round trips -------------------------------------------------------------------------------------

def _examples() -> dict[str, bytes]:
    rgb = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    return {
        ros2.TWIST: ros2.twist_cdr(0.3, 0.1),
        ros2.TWIST_STAMPED: ros2.twist_stamped_cdr(5, 0.3, 0.1),
        ros2.ODOMETRY: ros2.odometry_cdr(7, _pose(), 0.2, -0.1),
        ros2.POSE_WITH_COVARIANCE_STAMPED: ros2.pose_with_covariance_stamped_cdr(8, _pose()),
        ros2.POSE_STAMPED: ros2.pose_stamped_cdr(9, _pose()),
        ros2.IMAGE: ros2.image_cdr(10, "cam", rgb, "rgb8"),
        ros2.COMPRESSED_IMAGE: ros2.compressed_image_cdr(11, "cam", rgb, "png"),
        ros2.CAMERA_INFO: ros2.camera_info_cdr(12, "cam", CameraIntrinsics.from_hfov(64, 48, 90)),
        ros2.TF_MESSAGE: ros2.tf_cdr(13, [("map", "odom", _pose()), ("odom", "base_link", np.eye(4))]),
        ros2.STRING: ros2.string_cdr("héllo"),
    }


@pytest.mark.parametrize("msgtype", ros2.SUPPORTED_TYPES)
def test_generic_round_trip_of_every_supported_type(msgtype: str) -> None:
    data = _examples()[msgtype]
    assert data[:4] == ros2.CDR_LE_HEADER
    assert ros2.encode(ros2.decode(data, msgtype), msgtype) == data


def test_twist_stamped_round_trip() -> None:
    data = ros2.twist_stamped_cdr(3 * 10**9 + 7, -0.2, 0.9, "base")
    assert ros2.parse_twist(data, ros2.TWIST_STAMPED) == (-0.2, 0.9)
    assert ros2.header_from_msg(data, ros2.TWIST_STAMPED) == (3 * 10**9 + 7, "base")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1", None])
def test_twist_refuses_non_finite_commands(bad) -> None:
    with pytest.raises(ValueError):
        ros2.twist_cdr(bad, 0.0)
    with pytest.raises(ValueError):
        ros2.twist_cdr(0.0, bad)


def test_parse_twist_refuses_non_finite_and_other_types() -> None:
    nan = b"\x00\x01\x00\x00" + struct.pack("<6d", math.nan, 0, 0, 0, 0, 0)
    with pytest.raises(CdrError, match="non-finite"):
        ros2.parse_twist(nan)
    with pytest.raises(CdrError, match="Odometry"):
        ros2.parse_twist(ros2.twist_cdr(0, 0), ros2.ODOMETRY)


def test_odometry_round_trip() -> None:
    transform = _pose()
    stamp = 1_700_000_000_123_456_789  # needs exact integer nanoseconds: a float would lose digits
    data = ros2.odometry_cdr(stamp, transform, 0.5, -0.3, "odom", "base_link")
    got_stamp, matrix = ros2.pose_from_msg(data, ros2.ODOMETRY)
    assert got_stamp == stamp
    np.testing.assert_allclose(matrix, transform, atol=1e-12)
    msg = ros2.decode(data, ros2.ODOMETRY)
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    assert (msg.twist.twist.linear.x, msg.twist.twist.angular.z) == (0.5, -0.3)


@pytest.mark.parametrize("msgtype,build", [
    (ros2.POSE_STAMPED, ros2.pose_stamped_cdr),
    (ros2.POSE_WITH_COVARIANCE_STAMPED, ros2.pose_with_covariance_stamped_cdr),
])
def test_pose_round_trips(msgtype: str, build) -> None:
    stamp, matrix = ros2.pose_from_msg(build(42, _pose(), "map"), msgtype)
    assert stamp == 42
    np.testing.assert_allclose(matrix, _pose(), atol=1e-12)


def _odometry_with(position=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0)) -> bytes:
    """An Odometry built field by field, so the quaternion can be anything a publisher might send."""
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="odom")
    x, y, z, w = quaternion
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=position[0], y=position[1],
                                                                              z=position[2]),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    vec = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = T[ros2.ODOMETRY](
        header=header, child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T[ros2.TWIST](linear=vec, angular=vec),
                                                         covariance=np.zeros(36)),
    )
    return ros2.encode(msg, ros2.ODOMETRY)


def test_pose_normalises_the_quaternion() -> None:
    half = math.sqrt(0.5)
    _, matrix = ros2.pose_from_msg(_odometry_with(quaternion=(0.0, 0.0, 3 * half, 3 * half)), ros2.ODOMETRY)
    np.testing.assert_allclose(matrix[:3, :3], Pose.from_planar(0, 0, math.pi / 2).rotation, atol=1e-12)
    np.testing.assert_allclose(matrix[:3, :3] @ matrix[:3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("quaternion", [(0, 0, 0, 0), (math.nan, 0, 0, 1), (0, 0, 0, math.inf), (1e-12, 0, 0, 0)])
def test_pose_rejects_zero_or_non_finite_quaternions(quaternion) -> None:
    with pytest.raises(CdrError, match="nav_msgs/msg/Odometry.*quaternion"):
        ros2.pose_from_msg(_odometry_with(quaternion=quaternion), ros2.ODOMETRY)


def test_pose_rejects_non_finite_position() -> None:
    with pytest.raises(CdrError, match="position"):
        ros2.pose_from_msg(_odometry_with(position=(math.nan, 0, 0)), ros2.ODOMETRY)


def test_pose_encoders_reject_non_rigid_transforms() -> None:
    for bad in [np.eye(3), np.diag([1.0, 1.0, -1.0, 1.0]), np.full((4, 4), np.nan)]:
        with pytest.raises(ValueError):
            ros2.pose_stamped_cdr(0, bad)


def test_tf_round_trip() -> None:
    data = ros2.tf_cdr(99, [("map", "odom", _pose()), ("odom", "base_link", np.eye(4))])
    out = ros2.transforms_from_tf(data)
    assert [(s, p, c) for s, p, c, _ in out] == [(99, "map", "odom"), (99, "odom", "base_link")]
    np.testing.assert_allclose(out[0][3], _pose(), atol=1e-12)
    np.testing.assert_allclose(out[1][3], np.eye(4), atol=1e-12)
    assert ros2.transforms_from_tf(ros2.tf_cdr(0, [])) == []


def test_string_round_trip() -> None:
    assert ros2.parse_string(ros2.string_cdr("go to the kitchen ✓")) == "go to the kitchen ✓"
    assert ros2.parse_string(ros2.string_cdr("")) == ""


# --- stamps ------------------------------------------------------------------------------------------

def test_stamps_are_exact_integer_nanoseconds() -> None:
    assert ros2.ns_to_stamp(1_700_000_000_999_999_999) == (1_700_000_000, 999_999_999)
    assert ros2.stamp_to_ns(1_700_000_000, 999_999_999) == 1_700_000_000_999_999_999
    for bad in [-1, 2**31 * 10**9, 1.5, True]:
        with pytest.raises(ValueError):
            ros2.ns_to_stamp(bad)
    with pytest.raises(ValueError):
        ros2.stamp_to_ns(1, 10**9)


# --- images ------------------------------------------------------------------------------------------

def _raw_image(encoding: str, height: int, width: int, step: int, data: bytes, bigendian: int = 0) -> bytes:
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=2, nanosec=5), frame_id="cam")
    msg = T[ros2.IMAGE](header=header, height=height, width=width, encoding=encoding, is_bigendian=bigendian,
                        step=step, data=np.frombuffer(data, dtype=np.uint8))
    return ros2.encode(msg, ros2.IMAGE)


def test_rgb8_with_row_padding() -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = b"".join(row.tobytes() + b"\xee" * 7 for row in rgb)  # step 16 for a 9-byte row
    stamp, pixels, encoding = ros2.image_from_msg(_raw_image("rgb8", 2, 3, 16, padded))
    assert (stamp, encoding) == (2 * 10**9 + 5, "rgb8")
    assert pixels.dtype == np.uint8 and pixels.flags.c_contiguous
    np.testing.assert_array_equal(pixels, rgb)


@pytest.mark.parametrize("encoding,channels", [("bgr8", [2, 1, 0]), ("rgba8", [0, 1, 2, None]),
                                                ("bgra8", [2, 1, 0, None])])
def test_colour_orders_come_back_rgb(encoding: str, channels: list) -> None:
    rgb = np.random.default_rng(1).integers(0, 255, (3, 4, 3), dtype=np.uint8)
    wire = np.zeros((3, 4, len(channels)), dtype=np.uint8)
    for i, c in enumerate(channels):
        wire[..., i] = 200 if c is None else rgb[..., c]
    _, pixels, got = ros2.image_from_msg(_raw_image(encoding, 3, 4, 4 * len(channels), wire.tobytes()))
    assert got == encoding
    np.testing.assert_array_equal(pixels, rgb)


def test_mono8() -> None:
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    _, pixels, _ = ros2.image_from_msg(_raw_image("mono8", 3, 4, 5, b"".join(r.tobytes() + b"\x00" for r in gray)))
    np.testing.assert_array_equal(pixels, gray)


def test_16uc1_millimetres_become_metres_and_zero_stays_zero() -> None:
    mm = np.array([[0, 1000, 1234], [65535, 1, 0]], dtype="<u2")
    data = b"".join(r.tobytes() + b"\xff\xff" for r in mm)  # 2 padding bytes per row
    _, depth, encoding = ros2.image_from_msg(_raw_image("16UC1", 2, 3, 8, data))
    assert encoding == "16UC1" and depth.dtype == np.float32
    np.testing.assert_allclose(depth, mm.astype(np.float64) / 1000.0, rtol=1e-7)
    assert depth[0, 0] == 0.0 and depth[1, 2] == 0.0 and depth[0, 1] == 1.0
    _, tenth_mm, _ = ros2.image_from_msg(_raw_image("16UC1", 2, 3, 8, data), depth_scale=0.0001)
    np.testing.assert_allclose(tenth_mm, mm.astype(np.float64) / 10000.0, rtol=1e-7)


def test_big_endian_16uc1_and_32fc1() -> None:
    mm = np.array([[1, 256, 4000]], dtype=">u2")
    _, depth, _ = ros2.image_from_msg(_raw_image("16UC1", 1, 3, 6, mm.tobytes(), bigendian=1))
    np.testing.assert_allclose(depth, [[0.001, 0.256, 4.0]], rtol=1e-7)
    metres = np.array([[0.5, np.nan], [2.25, 0.0]], dtype=">f4")
    _, got, _ = ros2.image_from_msg(_raw_image("32FC1", 2, 2, 8, metres.tobytes(), bigendian=1))
    assert got.dtype == np.float32 and got.dtype.byteorder in ("=", "<")
    np.testing.assert_array_equal(got, metres.astype(np.float32))


@pytest.mark.parametrize("encoding,array", [
    ("rgb8", np.random.default_rng(2).integers(0, 255, (6, 7, 3), dtype=np.uint8)),
    ("bgr8", np.random.default_rng(3).integers(0, 255, (6, 7, 3), dtype=np.uint8)),
    ("mono8", np.random.default_rng(4).integers(0, 255, (6, 7), dtype=np.uint8)),
    ("32FC1", np.random.default_rng(5).random((6, 7), dtype=np.float32) * 10),
    ("32SC1", np.random.default_rng(6).integers(-5, 2**31 - 1, (6, 7), dtype=np.int32)),
    ("16UC1", np.random.default_rng(7).integers(0, 65535, (6, 7), dtype=np.uint16)),
])
def test_image_cdr_round_trips(encoding: str, array: np.ndarray) -> None:
    data = ros2.image_cdr(123, "cam", array, encoding)
    msg = ros2.decode(data, ros2.IMAGE)
    assert (msg.encoding, msg.is_bigendian, msg.step) == (encoding, 0, array.nbytes // array.shape[0])
    _, got, got_encoding = ros2.image_from_msg(data)
    assert got_encoding == encoding
    if encoding == "bgr8":
        np.testing.assert_array_equal(got, array[..., ::-1])
    elif encoding == "16UC1":
        np.testing.assert_allclose(got, array.astype(np.float64) * 0.001, rtol=1e-7)
    else:
        assert got.dtype == array.dtype
        np.testing.assert_array_equal(got, array)


def test_16uc1_from_metres() -> None:
    metres = np.array([[0.0, 1.2344, np.nan], [-1.0, 70.0, 65.535]], dtype=np.float32)
    data = ros2.image_cdr(0, "depth", metres, "16UC1")
    units = np.frombuffer(bytes(ros2.decode(data, ros2.IMAGE).data), dtype="<u2").reshape(2, 3)
    np.testing.assert_array_equal(units, [[0, 1234, 0], [0, 0, 65535]])  # invalid or out of range -> 0


def test_image_cdr_rejects_wrong_arrays() -> None:
    cases = [("rgb8", np.zeros((4, 4), np.uint8)), ("rgb8", np.zeros((4, 4, 3), np.float32)),
             ("32FC1", np.zeros((4, 4), np.float64)), ("32SC1", np.zeros((4, 4), np.int64)),
             ("mono8", np.zeros((4, 4, 1), np.uint8)), ("16UC1", np.zeros((4, 4), np.int32)),
             ("rgb8", np.zeros((0, 4, 3), np.uint8)), ("yuv422", np.zeros((4, 4), np.uint8))]
    for encoding, array in cases:
        with pytest.raises(ValueError):
            ros2.image_cdr(0, "cam", array, encoding)


def test_image_decode_errors_name_the_problem() -> None:
    with pytest.raises(CdrError, match="unsupported encoding 'yuv422'"):
        ros2.image_from_msg(_raw_image("yuv422", 1, 2, 4, b"\x00" * 4))
    with pytest.raises(CdrError, match="step 5 is shorter"):
        ros2.image_from_msg(_raw_image("rgb8", 1, 2, 5, b"\x00" * 5))
    with pytest.raises(CdrError, match="needs 12"):
        ros2.image_from_msg(_raw_image("rgb8", 2, 2, 6, b"\x00" * 11))
    with pytest.raises(CdrError, match="empty"):
        ros2.image_from_msg(_raw_image("rgb8", 0, 2, 6, b""))
    with pytest.raises(ValueError, match="depth_scale"):
        ros2.image_from_msg(ros2.image_cdr(0, "c", np.zeros((2, 2), np.uint16), "16UC1"), depth_scale=0)


def _smooth_rgb() -> np.ndarray:
    yy, xx = np.mgrid[0:48, 0:64]
    return np.stack([xx * 4, yy * 5, (xx + yy) * 2], axis=-1).astype(np.uint8)


def test_compressed_png_is_exact_and_jpeg_close() -> None:
    rgb = _smooth_rgb()
    stamp, png, encoding = ros2.image_from_msg(ros2.compressed_image_cdr(77, "cam", rgb, "png"),
                                               msgtype=ros2.COMPRESSED_IMAGE)
    assert (stamp, encoding) == (77, "rgb8")
    np.testing.assert_array_equal(png, rgb)
    _, jpeg, _ = ros2.image_from_msg(ros2.compressed_image_cdr(77, "cam", rgb, "jpeg", 95),
                                     msgtype=ros2.COMPRESSED_IMAGE)
    assert jpeg.shape == rgb.shape and np.abs(jpeg.astype(int) - rgb).mean() < 3  # channel order kept


def _compressed(fmt: str, payload: bytes) -> bytes:
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=9), frame_id="cam")
    msg = T[ros2.COMPRESSED_IMAGE](header=header, format=fmt, data=np.frombuffer(payload, dtype=np.uint8))
    return ros2.encode(msg, ros2.COMPRESSED_IMAGE)


def test_compressed_transport_formats() -> None:
    """image_transport's format strings: "<encoding>; jpeg compressed bgr8", "16UC1; compressedDepth png"."""
    rgb = _smooth_rgb()
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    _, got, encoding = ros2.image_from_msg(_compressed("rgb8; jpeg compressed bgr8", jpg.tobytes()),
                                           msgtype=ros2.COMPRESSED_IMAGE)
    assert encoding == "rgb8" and np.abs(got.astype(int) - rgb).mean() < 3
    gray = rgb[..., 0]
    _, png = cv2.imencode(".png", gray)
    _, got, encoding = ros2.image_from_msg(_compressed("mono8; png compressed", png.tobytes()),
                                           msgtype=ros2.COMPRESSED_IMAGE)
    assert encoding == "mono8"
    np.testing.assert_array_equal(got, gray)
    mm = np.array([[0, 500], [1500, 65535]], dtype=np.uint16)
    _, png16 = cv2.imencode(".png", mm)
    config_header = struct.pack("<iff", 1, 0.0, 0.0)  # compressed_depth_image_transport ConfigHeader
    _, depth, encoding = ros2.image_from_msg(_compressed("16UC1; compressedDepth png", config_header + png16.tobytes()),
                                             msgtype=ros2.COMPRESSED_IMAGE)
    assert encoding == "16UC1"
    np.testing.assert_allclose(depth, mm / 1000.0, rtol=1e-7)
    _, depth, _ = ros2.image_from_msg(_compressed("16UC1; png compressed", png16.tobytes()),
                                      msgtype=ros2.COMPRESSED_IMAGE)
    np.testing.assert_allclose(depth, mm / 1000.0, rtol=1e-7)


@pytest.mark.parametrize("fmt,payload", [("jpeg", b""), ("jpeg", b"\xff\xd8garbage"), ("png", b"\x89PNG\r\n\x1a\nxx"),
                                         ("16UC1; compressedDepth", b"\x00" * 40),
                                         ("32FC1; compressedDepth", b"\x00" * 40)])
def test_compressed_garbage_is_a_clear_error(fmt: str, payload: bytes) -> None:
    with pytest.raises(CdrError, match="CompressedImage"):
        ros2.image_from_msg(_compressed(fmt, payload), msgtype=ros2.COMPRESSED_IMAGE)


# --- camera info -------------------------------------------------------------------------------------

def test_camera_info_round_trip_and_layout() -> None:
    intrinsics = CameraIntrinsics(width=848, height=480, fx=426.1, fy=425.7, cx=423.2, cy=241.9)
    data = ros2.camera_info_cdr(5, "camera_color_optical_frame", intrinsics)
    assert ros2.intrinsics_from_camera_info(data) == intrinsics
    assert ros2.intrinsics_from_camera_info(data, use_projection=True) == intrinsics
    msg = ros2.decode(data, ros2.CAMERA_INFO)
    assert msg.distortion_model == "plumb_bob" and list(msg.d) == [0.0] * 5
    assert list(msg.k) == [426.1, 0, 423.2, 0, 425.7, 241.9, 0, 0, 1]
    assert list(msg.p) == [426.1, 0, 423.2, 0, 0, 425.7, 241.9, 0, 0, 0, 1, 0]
    assert list(msg.r) == [1, 0, 0, 0, 1, 0, 0, 0, 1]
    assert ros2.header_from_msg(data, ros2.CAMERA_INFO) == (5, "camera_color_optical_frame")


def _camera_info(k, width=640, height=480, binning=0) -> bytes:
    msg = ros2.decode(ros2.camera_info_cdr(0, "c", CameraIntrinsics.from_hfov()), ros2.CAMERA_INFO)
    msg.k = np.asarray(k, dtype=np.float64)
    msg.width, msg.height, msg.binning_x = width, height, binning
    return ros2.encode(msg, ros2.CAMERA_INFO)


@pytest.mark.parametrize("k,kwargs,match", [
    ([0.0] * 9, {}, "uncalibrated"),
    ([-500, 0, 320, 0, 500, 240, 0, 0, 1], {}, "fx=-500"),
    ([500, 0, 320, 0, 0, 240, 0, 0, 1], {}, "fy=0"),
    ([500, 0, math.nan, 0, 500, 240, 0, 0, 1], {}, "non-finite"),
    ([500, 0, 320, 0, 500, 240, 0, 0, 1], {"width": 0}, "size"),
    ([500, 0, 320, 0, 500, 240, 0, 0, 1], {"binning": 2}, "binning"),
])
def test_camera_info_rejects_unusable_calibrations(k, kwargs, match) -> None:
    with pytest.raises(CdrError, match=match):
        ros2.intrinsics_from_camera_info(_camera_info(k, **kwargs))


# --- bridge keys -------------------------------------------------------------------------------------

@pytest.mark.parametrize("topic,namespace,key", [
    ("/cmd_vel", "", "cmd_vel"),
    ("cmd_vel", "/", "cmd_vel"),
    ("/rtabmap/localization_pose", "", "rtabmap/localization_pose"),
    ("/camera/camera/color/image_raw", "/go2", "go2/camera/camera/color/image_raw"),
    ("/tf", "go2", "go2/tf"),  # the namespace applies to absolute topics too
    ("/odom", "/fleet/bot_1", "fleet/bot_1/odom"),
])
def test_bridge_key(topic: str, namespace: str, key: str) -> None:
    assert ros2.bridge_key(topic, namespace) == key


@pytest.mark.parametrize("topic,namespace", [("", ""), ("/", ""), ("/cmd_vel/", ""), ("/a//b", ""),
                                             ("/cmd*", ""), ("/a b", ""), ("/odom", "/go2/"), ("/odom", "go$")])
def test_bridge_key_rejects_names_that_are_not_ros_names(topic: str, namespace: str) -> None:
    with pytest.raises(ValueError):
        ros2.bridge_key(topic, namespace)


# --- junk in, clear errors out -----------------------------------------------------------------------

DECODERS = {
    "decode_twist": lambda d: ros2.parse_twist(d),
    "decode_twist_stamped": lambda d: ros2.parse_twist(d, ros2.TWIST_STAMPED),
    "pose_odometry": lambda d: ros2.pose_from_msg(d, ros2.ODOMETRY),
    "pose_localization": lambda d: ros2.pose_from_msg(d, ros2.POSE_WITH_COVARIANCE_STAMPED),
    "pose_stamped": lambda d: ros2.pose_from_msg(d, ros2.POSE_STAMPED),
    "image": lambda d: ros2.image_from_msg(d),
    "compressed": lambda d: ros2.image_from_msg(d, msgtype=ros2.COMPRESSED_IMAGE),
    "camera_info": lambda d: ros2.intrinsics_from_camera_info(d),
    "tf": lambda d: ros2.transforms_from_tf(d),
    "string": lambda d: ros2.parse_string(d),
    "header": lambda d: ros2.header_from_msg(d, ros2.ODOMETRY),
}


def _junk(rng: random.Random) -> list:
    out: list = [b"", b"\x00", b"\x00\x01\x00", b"\x00\x01\x00\x00", b"hello world", b"\xff" * 64,
                 "a str", None, 42, b"\x00\x01\x00\x00" + b"\xff" * 8]
    for data in _examples().values():
        out += [data[:n] for n in (5, len(data) // 2, len(data) - 1)]
        flipped = bytearray(data)
        for _ in range(4):
            flipped[rng.randrange(4, len(flipped))] = rng.randrange(256)
        out.append(bytes(flipped))
    out += [b"\x00\x01\x00\x00" + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(40)]
    return out


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_decoders_turn_junk_into_value_errors(name: str) -> None:
    """Garbage, truncation, wrong types: a ValueError (or a value), never IndexError / struct.error."""
    rng = random.Random(name)
    decoder = DECODERS[name]
    for data in _junk(rng):
        try:
            decoder(data)
        except ValueError:
            pass


@pytest.mark.parametrize("name,wrong", [("pose_odometry", ros2.TWIST), ("decode_twist", ros2.ODOMETRY),
                                        ("image", ros2.CAMERA_INFO), ("camera_info", ros2.IMAGE),
                                        ("tf", ros2.ODOMETRY), ("pose_stamped", ros2.IMAGE)])
def test_wrong_type_errors_name_the_expected_type(name: str, wrong: str) -> None:
    with pytest.raises(CdrError) as info:
        DECODERS[name](_examples()[wrong])
    assert "/msg/" in str(info.value)


def test_decode_of_unknown_type_is_a_value_error() -> None:
    with pytest.raises(CdrError, match="unknown ROS 2 message type"):
        ros2.decode(ros2.twist_cdr(0, 0), "geometry_msgs/msg/Nope")

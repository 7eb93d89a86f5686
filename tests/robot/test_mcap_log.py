"""MCAP recording: what we write reads back byte for byte, and decodes with an independent ROS 2 decoder.

mcap-ros2-support's DecoderFactory parses the ``ros2msg`` schema text on its own and decodes the CDR
bytes with it, the same route Foxglove takes; if it agrees with our encoder, Foxglove will show the run.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic
from mcap_ros2.decoder import DecoderFactory

from agentvln.services.robot import ros2
from agentvln.services.robot.mcap_log import (
    McapFileError,
    McapRecorder,
    available_compression,
    mcap_summary,
    read_mcap,
)
from agentvln.shared.contracts.brain import TaskEvent
from agentvln.shared.messages import CameraIntrinsics, Pose

T0 = 1_700_000_000_000_000_000
STEP = 100_000_000  # 10 Hz
N = 12
INTRINSICS = CameraIntrinsics.from_hfov(64, 48, 90)


def _rgb(i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:48, 0:64]
    return np.stack([xx + i, yy * 2, np.full_like(xx, 7 * i)], axis=-1).astype(np.uint8)


def _depth(i: int) -> np.ndarray:
    return np.full((48, 64), 1.0 + 0.1 * i, dtype=np.float32)


def _pose(i: int) -> np.ndarray:
    return Pose.from_planar(0.1 * i, 0.05 * i, 0.02 * i).matrix


def _record(path: Path, **kwargs) -> None:
    """A small robot run: colour, depth, camera info, odometry, RTAB-Map pose, commands, tf, task events."""
    with McapRecorder(path, metadata={"robot": "go2", "body": "test"}, **kwargs) as rec:
        for i in range(N):
            t = T0 + i * STEP
            rec.write_ros("/camera/color/image_raw", ros2.IMAGE, t, ros2.image_cdr(t, "cam", _rgb(i), "rgb8"))
            rec.write_ros("/camera/depth/image", ros2.IMAGE, t, ros2.image_cdr(t, "cam", _depth(i), "32FC1"))
            rec.write_ros("/camera/color/camera_info", ros2.CAMERA_INFO, t,
                          ros2.camera_info_cdr(t, "cam", INTRINSICS))
            rec.write_ros("/odom", ros2.ODOMETRY, t, ros2.odometry_cdr(t, _pose(i), 0.3, 0.1))
            rec.write_ros("/rtabmap/localization_pose", ros2.POSE_WITH_COVARIANCE_STAMPED, t,
                          ros2.pose_with_covariance_stamped_cdr(t, _pose(i)))
            rec.write_ros("/cmd_vel", ros2.TWIST, t + 1, ros2.twist_cdr(0.3, 0.01 * i))
            rec.write_ros("/tf", ros2.TF_MESSAGE, t, ros2.tf_cdr(t, [("odom", "base_link", _pose(i))]))
        rec.write_json("/agentvln/task/events", T0 + 5, TaskEvent(task_id="t1", seq=0, stamp=1.0, kind="state",
                                                                   message="started"), "agentvln.TaskEvent")
        rec.write_json("/agentvln/body/command", T0 + 7, {"action": "turn_left", "degrees": 15},
                       "agentvln.BodyCommand", schema={"type": "object", "properties": {"action": {"type": "string"}}})


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    _record(path)
    return path


TOPIC_TYPES = {
    "/camera/color/image_raw": ros2.IMAGE, "/camera/depth/image": ros2.IMAGE,
    "/camera/color/camera_info": ros2.CAMERA_INFO, "/odom": ros2.ODOMETRY,
    "/rtabmap/localization_pose": ros2.POSE_WITH_COVARIANCE_STAMPED, "/cmd_vel": ros2.TWIST,
    "/tf": ros2.TF_MESSAGE,
}


def test_read_back_with_our_reader(recording: Path) -> None:
    messages = list(read_mcap(recording))
    assert len(messages) == 7 * N + 2
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)  # log-time order
    for m in messages:
        if m.topic in TOPIC_TYPES:
            assert (m.msgtype, m.encoding, m.schema_encoding) == (TOPIC_TYPES[m.topic], "cdr", "ros2msg")
            assert m.data[:4] == ros2.CDR_LE_HEADER
    odom = [m for m in messages if m.topic == "/odom"]
    for i, m in enumerate(odom):
        assert m.data == ros2.odometry_cdr(T0 + i * STEP, _pose(i), 0.3, 0.1)  # byte for byte
        stamp, matrix = ros2.pose_from_msg(m.data, m.msgtype)
        assert stamp == m.log_time_ns == m.publish_time_ns == T0 + i * STEP
        np.testing.assert_allclose(matrix, _pose(i), atol=1e-12)
    frames = [m for m in messages if m.topic == "/camera/color/image_raw"]
    np.testing.assert_array_equal(ros2.image_from_msg(frames[3].data)[1], _rgb(3))
    depth = [m for m in messages if m.topic == "/camera/depth/image"]
    np.testing.assert_array_equal(ros2.image_from_msg(depth[5].data)[1], _depth(5))
    assert ros2.intrinsics_from_camera_info(
        next(m for m in messages if m.topic == "/camera/color/camera_info").data) == INTRINSICS


def test_json_channels(recording: Path) -> None:
    events = list(read_mcap(recording, topics=["/agentvln/task/events", "/agentvln/body/command"]))
    assert [(m.topic, m.msgtype, m.encoding, m.schema_encoding) for m in events] == [
        ("/agentvln/task/events", "agentvln.TaskEvent", "json", "jsonschema"),
        ("/agentvln/body/command", "agentvln.BodyCommand", "json", "jsonschema"),
    ]
    assert TaskEvent.model_validate(events[0].json()).message == "started"
    assert events[1].json() == {"action": "turn_left", "degrees": 15}
    with pytest.raises(ValueError):
        events[0].ros()


def test_topic_filter(recording: Path) -> None:
    twists = list(read_mcap(recording, topics=["/cmd_vel"]))
    assert [ros2.parse_twist(m.data) for m in twists] == [(0.3, 0.01 * i) for i in range(N)]
    assert twists[0].ros().linear.x == 0.3


def test_independent_ros2_decoder_agrees(recording: Path) -> None:
    """What Foxglove will see: mcap-ros2-support decodes every CDR message with the schema text alone."""
    seen: dict[str, int] = {}
    with open(recording, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, msg in reader.iter_decoded_messages(topics=list(TOPIC_TYPES)):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert schema.name == TOPIC_TYPES[channel.topic]
            assert schema.data.decode() == ros2.message_definition(schema.name)
            i = seen.get(channel.topic, 0)
            seen[channel.topic] = i + 1
            t = T0 + i * STEP
            if channel.topic == "/odom":
                assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(t, 10**9)
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
                p = msg.pose.pose.position
                assert (p.x, p.y) == pytest.approx((0.1 * i, 0.05 * i))
                assert msg.twist.twist.linear.x == 0.3 and msg.twist.twist.angular.z == 0.1
            elif channel.topic == "/rtabmap/localization_pose":
                q = msg.pose.pose.orientation
                assert (q.z, q.w) == pytest.approx((np.sin(0.01 * i), np.cos(0.01 * i)))
            elif channel.topic == "/camera/color/image_raw":
                assert (msg.width, msg.height, msg.encoding, msg.step) == (64, 48, "rgb8", 192)
                np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), np.uint8).reshape(48, 64, 3), _rgb(i))
            elif channel.topic == "/camera/depth/image":
                assert msg.encoding == "32FC1" and msg.is_bigendian == 0
                np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), "<f4").reshape(48, 64), _depth(i))
            elif channel.topic == "/camera/color/camera_info":
                assert list(msg.k) == pytest.approx([INTRINSICS.fx, 0, INTRINSICS.cx, 0, INTRINSICS.fy,
                                                     INTRINSICS.cy, 0, 0, 1])
                assert msg.distortion_model == "plumb_bob"
            elif channel.topic == "/cmd_vel":
                assert (msg.linear.x, msg.angular.z) == pytest.approx((0.3, 0.01 * i))
            elif channel.topic == "/tf":
                assert [(tf.header.frame_id, tf.child_frame_id) for tf in msg.transforms] == [("odom", "base_link")]
    assert seen == {topic: N for topic in TOPIC_TYPES}


@pytest.mark.parametrize("msgtype", ros2.SUPPORTED_TYPES)
def test_every_supported_schema_parses_in_mcap_ros2(msgtype: str) -> None:
    assert msgtype in generate_dynamic(msgtype, ros2.message_definition(msgtype))


def test_json_schema_records(recording: Path) -> None:
    with open(recording, "rb") as stream:
        summary = make_reader(stream).get_summary()
    schemas = {s.name: s for s in summary.schemas.values()}
    event_schema = json.loads(schemas["agentvln.TaskEvent"].data)
    assert event_schema["title"] == "TaskEvent" and "task_id" in event_schema["properties"]
    assert json.loads(schemas["agentvln.BodyCommand"].data)["properties"] == {"action": {"type": "string"}}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr", "json"}


def test_summary(recording: Path) -> None:
    info = mcap_summary(recording)
    assert info.message_count == 7 * N + 2
    assert (info.start_ns, info.end_ns) == (T0, T0 + (N - 1) * STEP + 1)
    assert info.duration_s == pytest.approx((N - 1) * 0.1, abs=1e-6)
    assert info.topics["/odom"].count == N and info.topics["/odom"].msgtype == ros2.ODOMETRY
    assert info.topics["/agentvln/task/events"].encoding == "json"
    assert info.compression == ("zstd",) == (available_compression(),)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compression_choices(tmp_path: Path, compression: str) -> None:
    path = tmp_path / f"{compression}.mcap"
    _record(path, compression=compression)
    assert mcap_summary(path).compression == (compression,)
    assert len(list(read_mcap(path))) == 7 * N + 2


def test_compression_makes_the_file_smaller(tmp_path: Path) -> None:
    _record(tmp_path / "z.mcap", compression="zstd")
    _record(tmp_path / "n.mcap", compression="none")
    assert (tmp_path / "z.mcap").stat().st_size < 0.5 * (tmp_path / "n.mcap").stat().st_size


def test_unknown_compression(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="compression"):
        McapRecorder(tmp_path / "x.mcap", compression="brotli")  # type: ignore[arg-type]


# --- bad files ---------------------------------------------------------------------------------------

def test_not_an_mcap_file(tmp_path: Path) -> None:
    for name, content in [("text.mcap", b"hello, this is not mcap\n" * 10), ("empty.mcap", b"")]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises(McapFileError, match="not an MCAP file"):
            read_mcap(tmp_path / name)
        with pytest.raises(McapFileError, match="not an MCAP file"):
            mcap_summary(tmp_path / name)
    with pytest.raises(McapFileError, match="cannot open"):
        read_mcap(tmp_path / "missing.mcap")
    with pytest.raises(McapFileError, match="cannot open"):
        mcap_summary(tmp_path)


def test_truncated_file_is_an_error_unless_recovering(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    _record(path, compression="zstd", chunk_size=16 * 1024)  # small chunks: several complete ones survive
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    with pytest.raises(McapFileError, match="truncated"):
        read_mcap(cut)
    with pytest.raises(McapFileError, match="truncated"):
        mcap_summary(cut)
    recovered = list(read_mcap(cut, recover=True))
    assert 0 < len(recovered) < 7 * N + 2
    full = {(m.topic, m.log_time_ns): m.data for m in read_mcap(path)}
    assert all(full[(m.topic, m.log_time_ns)] == m.data for m in recovered)
    assert mcap_summary(cut, recover=True).message_count == len(recovered)


def test_corrupt_chunk_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    _record(path, compression="zstd", chunk_size=16 * 1024)
    with open(path, "rb") as stream:  # inside the compressed records of a chunk, wherever the layout put it
        chunk = make_reader(stream).get_summary().chunk_indexes[1]
    data = bytearray(path.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 64] = b"\xa5" * 64
    path.write_bytes(bytes(data))
    with pytest.raises(McapFileError):
        list(read_mcap(path))


# --- recorder contract -------------------------------------------------------------------------------

def test_recorder_refuses_bad_writes(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "r.mcap") as rec:
        with pytest.raises(ValueError, match="unknown ROS 2 message type"):
            rec.write_ros("/x", "unitree_go/msg/SportModeState", 0, ros2.twist_cdr(0, 0))
        with pytest.raises(ValueError, match="not CDR"):
            rec.write_ros("/cmd_vel", ros2.TWIST, 0, b"\x01\x02")
        with pytest.raises(ValueError, match="log_time_ns"):
            rec.write_ros("/cmd_vel", ros2.TWIST, -1, ros2.twist_cdr(0, 0))
        with pytest.raises(ValueError, match="log_time_ns"):
            rec.write_ros("/cmd_vel", ros2.TWIST, 1.5, ros2.twist_cdr(0, 0))  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="topic"):
            rec.write_ros("", ros2.TWIST, 0, ros2.twist_cdr(0, 0))
        rec.write_ros("/cmd_vel", ros2.TWIST, 0, ros2.twist_cdr(0, 0))
        with pytest.raises(ValueError, match="already records"):
            rec.write_ros("/cmd_vel", ros2.ODOMETRY, 1, ros2.odometry_cdr(1, np.eye(4)))
        with pytest.raises(ValueError, match="already records"):
            rec.write_json("/cmd_vel", 1, {}, "agentvln.Cmd")
        with pytest.raises(ValueError, match="JSON"):
            rec.write_json("/events", 1, {"x": float("nan")}, "agentvln.Event")
        with pytest.raises(ValueError, match="JSON"):
            rec.write_json("/events", 1, {"x": object()}, "agentvln.Event")
        assert rec.message_count == 1
    with pytest.raises(ValueError, match="closed"):
        rec.write_ros("/cmd_vel", ros2.TWIST, 2, ros2.twist_cdr(0, 0))
    rec.close()  # idempotent
    assert [m.topic for m in read_mcap(tmp_path / "r.mcap")] == ["/cmd_vel"]


def test_recorder_closes_the_file_on_an_exception(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    with pytest.raises(RuntimeError):
        with McapRecorder(path) as rec:
            rec.write_ros("/cmd_vel", ros2.TWIST, 5, ros2.twist_cdr(0.1, 0))
            raise RuntimeError("body crashed")
    assert [ros2.parse_twist(m.data) for m in read_mcap(path)] == [(0.1, 0.0)]


def test_recorder_is_thread_safe(tmp_path: Path) -> None:
    path = tmp_path / "threads.mcap"
    with McapRecorder(path, chunk_size=4096) as rec:
        def worker(k: int) -> None:
            for i in range(200):
                rec.write_ros(f"/t{k}", ros2.TWIST, i * 1000 + k, ros2.twist_cdr(float(k), float(i)))
        threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    info = mcap_summary(path)
    assert info.message_count == 800 and {t.count for t in info.topics.values()} == {200}
    for m in read_mcap(path, topics=["/t2"]):
        assert ros2.parse_twist(m.data)[0] == 2.0


def test_empty_recording(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "empty.mcap"):
        pass
    assert list(read_mcap(tmp_path / "empty.mcap")) == []
    info = mcap_summary(tmp_path / "empty.mcap")
    assert (info.message_count, info.start_ns, info.end_ns, info.topics) == (0, 0, 0, {})


def test_time_window(recording: Path) -> None:
    """[start_ns, end_ns): one step of the run, as a replay fetching one frame asks for it."""
    t = T0 + 4 * STEP
    window = list(read_mcap(recording, topics=list(TOPIC_TYPES), start_ns=t, end_ns=t + 1))
    assert sorted(m.topic for m in window) == sorted(set(TOPIC_TYPES) - {"/cmd_vel"})  # cmd_vel is at t + 1
    assert {m.log_time_ns for m in window} == {t}
    assert [m.log_time_ns for m in read_mcap(recording, topics=["/cmd_vel"], start_ns=t)] == [
        T0 + i * STEP + 1 for i in range(4, N)]
    with pytest.raises(ValueError, match="start_ns"):
        read_mcap(recording, start_ns=-1)

"""MCAP recording and reading with standard ROS 2 schemas, so a run opens in Foxglove as it is.

ROS messages are stored exactly as they travel (little-endian CDR bytes from :mod:`.ros2`) on channels
with message encoding ``cdr`` and a ``ros2msg`` schema named by the full ROS 2 type
(``sensor_msgs/msg/Image``) holding the concatenated ``.msg`` definition with its dependencies, each after
a line of 80 '=' and a ``MSG: pkg/Type`` line (mcap.dev/spec/registry "ros2msg"; the same text as mcap.dev's
ROS 2 examples): that is what Foxglove's built-in panels (Image, 3D, Plot) and mcap-ros2-support decode. Task events
and discrete body commands, which have no ROS type, go on ``json`` channels with a ``jsonschema`` schema.
Chunks are zstd-compressed when ``zstandard`` is importable (mcap 1.x depends on it), else lz4, else
uncompressed. No MCAP profile is declared, because a file mixes ``cdr`` and ``json`` channels.

Reading (:func:`read_mcap`, :func:`mcap_summary`) gives plain records; a file that is not MCAP, or is
truncated, raises :class:`McapFileError` (a ``ValueError``) unless ``recover=True`` asks for the messages
of the chunks that were completely written (a recording cut short by a power loss).
"""

from __future__ import annotations

import importlib.util
import inspect
import json
import numbers
import os
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from agentvln.services.robot import ros2

SCHEMA_ROS2MSG = "ros2msg"
SCHEMA_JSONSCHEMA = "jsonschema"
ENCODING_CDR = "cdr"
ENCODING_JSON = "json"

Compression = Literal["auto", "zstd", "lz4", "none"]
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_COMPRESSION_MODULE = {"zstd": "zstandard", "lz4": "lz4"}
_UINT64_MAX = 2**64 - 1
MCAP_MAGIC = b"\x89MCAP0\r\n"


class McapFileError(ValueError):
    """A file that is not a complete, readable MCAP recording."""


def available_compression() -> str:
    """The best chunk compression this install can write: zstd, else lz4, else none."""
    for name in ("zstd", "lz4"):
        if importlib.util.find_spec(_COMPRESSION_MODULE[name]) is not None:
            return name
    return "none"


def _compression(choice: str) -> str:
    if choice == "auto":
        return available_compression()
    if choice not in _COMPRESSION:
        raise ValueError(f"compression must be auto, zstd, lz4 or none; got {choice!r}")
    if choice in _COMPRESSION_MODULE and importlib.util.find_spec(_COMPRESSION_MODULE[choice]) is None:
        raise ValueError(f"{choice} compression needs the {_COMPRESSION_MODULE[choice]} package")
    return choice


def _check_time(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value <= _UINT64_MAX:
        raise ValueError(f"{name} must be integer nanoseconds in [0, 2**64), got {value!r}")
    return int(value)


class McapRecorder:
    """Writes one MCAP file; use as a context manager so the summary (index) is always written.

    Thread-safe: Zenoh callbacks on several threads may share one recorder.
    """

    def __init__(self, path: str | os.PathLike[str], compression: Compression = "auto",
                 chunk_size: int = 4 * 1024 * 1024, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.compression = _compression(compression)
        self._lock = threading.Lock()
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}  # topic -> (channel id, encoding, schema name)
        self._closed = False
        self.message_count = 0
        self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._writer = Writer(self._stream, chunk_size=chunk_size,
                                  compression=_COMPRESSION[self.compression])
            self._writer.start(profile="", library="agentvln")
            if metadata:
                self._writer.add_metadata("agentvln", {str(k): str(v) for k, v in metadata.items()})
        except BaseException:
            self._stream.close()
            raise

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Write the summary section and close the file; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._stream.close()

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(name=name, encoding=encoding, data=data)
        return self._schemas[key]

    def _channel_id(self, topic: str, encoding: str, schema_name: str, schema_id: int) -> int:
        known = self._channels.get(topic)
        if known is None:
            channel = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id)
            self._channels[topic] = (channel, encoding, schema_name)
            return channel
        channel, was_encoding, was_schema = known
        if (was_encoding, was_schema) != (encoding, schema_name):
            raise ValueError(f"topic {topic!r} already records {was_schema} ({was_encoding}), "
                             f"not {schema_name} ({encoding})")
        return channel

    def _write(self, topic: str, encoding: str, schema: tuple[str, str, bytes], log_time_ns: int,
               data: bytes, publish_time_ns: int | None) -> None:
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty string, got {topic!r}")
        log_time = _check_time("log_time_ns", log_time_ns)
        publish_time = log_time if publish_time_ns is None else _check_time("publish_time_ns", publish_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"recorder for {self.path} is closed")
            schema_id = self._schema_id(*schema)
            channel = self._channel_id(topic, encoding, schema[0], schema_id)
            self._writer.add_message(channel_id=channel, log_time=log_time, data=data,
                                     publish_time=publish_time, sequence=self.message_count)
            self.message_count += 1

    def write_ros(self, topic: str, msgtype: str, log_time_ns: int, cdr_bytes: bytes,
                  publish_time_ns: int | None = None) -> None:
        """Record CDR bytes of a ROS 2 message (as from :mod:`.ros2` or off the bridge) on ``topic``."""
        if msgtype not in ros2.TYPESTORE.fielddefs:
            raise ValueError(f"unknown ROS 2 message type {msgtype!r}; no schema to record it with")
        data = bytes(cdr_bytes)
        if len(data) < 4 or data[:2] not in (b"\x00\x00", b"\x00\x01"):
            raise ValueError(f"{msgtype} on {topic}: not CDR bytes (header {data[:4].hex() or 'missing'})")
        schema = (msgtype, SCHEMA_ROS2MSG, ros2.message_definition(msgtype).encode())
        self._write(topic, ENCODING_CDR, schema, log_time_ns, data, publish_time_ns)

    def write_json(self, topic: str, log_time_ns: int, obj: Any, schema_name: str,
                   schema: dict[str, Any] | None = None, publish_time_ns: int | None = None) -> None:
        """Record a JSON value (a dict, or a pydantic model) with a JSON Schema (default: the model's).

        NaN and infinity are refused: they are not JSON and Foxglove would not parse the message.
        """
        if not isinstance(schema_name, str) or not schema_name:
            raise ValueError("schema_name must be a non-empty string")
        if isinstance(obj, BaseModel):
            schema = type(obj).model_json_schema() if schema is None else schema
            obj = obj.model_dump(mode="json")
        try:
            data = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
            schema_text = json.dumps(schema if schema is not None else {"type": "object"}, sort_keys=True).encode()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{schema_name} on {topic}: not JSON-serialisable ({exc})") from None
        self._write(topic, ENCODING_JSON, (schema_name, SCHEMA_JSONSCHEMA, schema_text), log_time_ns, data,
                    publish_time_ns)


@dataclass(frozen=True)
class RecordedMessage:
    """One message as recorded: ``msgtype`` is the schema name (the ROS 2 type for cdr channels)."""

    topic: str
    msgtype: str
    encoding: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema_encoding: str = ""

    def json(self) -> Any:
        """The value of a json-channel message."""
        if self.encoding != ENCODING_JSON:
            raise ValueError(f"{self.topic} is {self.encoding}, not json")
        return json.loads(self.data)

    def ros(self) -> Any:
        """The rosbags object of a cdr-channel message (see :func:`.ros2.decode`)."""
        if self.encoding != ENCODING_CDR:
            raise ValueError(f"{self.topic} is {self.encoding}, not cdr")
        return ros2.decode(self.data, self.msgtype)


def _open(path: str | os.PathLike[str]) -> IO[bytes]:
    try:
        return open(path, "rb")  # noqa: SIM115 - the callers close it
    except OSError as exc:
        raise McapFileError(f"cannot open MCAP file {path}: {exc.strerror or exc}") from None


def _message(schema: Any, channel: Any, message: Any) -> RecordedMessage:
    return RecordedMessage(
        topic=channel.topic, msgtype=schema.name if schema else "", encoding=channel.message_encoding,
        log_time_ns=message.log_time, publish_time_ns=message.publish_time, data=bytes(message.data),
        schema_encoding=schema.encoding if schema else "",
    )


def _not_mcap(path: str | os.PathLike[str], exc: BaseException) -> McapFileError:
    return McapFileError(f"{path}: corrupt MCAP file ({type(exc).__name__}: {exc})")


def _check_magic(path: str | os.PathLike[str], stream: IO[bytes], recover: bool) -> None:
    """The 8-byte MCAP magic opens every file and closes every finished one: the clearest first check."""
    head = stream.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise McapFileError(f"{path}: not an MCAP file (starts {head[:8]!r})")
    if recover:
        return
    size = stream.seek(0, os.SEEK_END)
    tail = b""
    if size > 2 * len(MCAP_MAGIC):
        stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
        tail = stream.read()
    if tail != MCAP_MAGIC:
        raise McapFileError(f"{path}: truncated MCAP file (no closing magic: the recorder was not "
                            "closed, or the copy is incomplete); read_mcap(..., recover=True) reads what is there")
    stream.seek(0)


def _iterate(path: str | os.PathLike[str], stream: IO[bytes], iterator: Iterator[Any],
             recover: bool) -> Iterator[RecordedMessage]:
    with stream:
        try:
            for schema, channel, message in iterator:
                yield _message(schema, channel, message)
        except Exception as exc:  # mcap raises McapError, struct.error, EOFError, zstd errors, ...
            if not recover:
                raise _not_mcap(path, exc) from None
            # recover: stop at the first incomplete record; everything before it was yielded


def _time_window(start_ns: int | None, end_ns: int | None) -> dict[str, int]:
    """Reader keyword arguments for [start_ns, end_ns): mcap renamed them (start_time -> starting_at) in 1.x."""
    window = {"start": start_ns, "end": end_ns}
    for name, value in window.items():
        if value is not None:
            _check_time(f"{name}_ns", value)
    if "starting_at" in inspect.signature(NonSeekingReader.iter_messages).parameters:
        names = {"start": "starting_at", "end": "ending_before"}
    else:
        names = {"start": "start_time", "end": "end_time"}
    return {names[k]: v for k, v in window.items() if v is not None}


def read_mcap(path: str | os.PathLike[str], topics: Iterable[str] | None = None, *,
              start_ns: int | None = None, end_ns: int | None = None,
              recover: bool = False) -> Iterator[RecordedMessage]:
    """Messages of an MCAP file in log-time order, optionally only on ``topics`` and in [start_ns, end_ns).

    With a time window only the chunks that overlap it are read (the file's chunk index), so a replay can
    fetch one frame of a long recording cheaply.

    The file's start and end (magic, footer, summary) are checked before this returns, so a file that
    is not MCAP or was truncated raises McapFileError here, not half-way through a replay.
    A chunk whose CRC does not match its records raises McapFileError when it is reached.
    ``recover=True`` instead reads a truncated file front to back (file order) and stops quietly at the
    first incomplete record: the messages of every completely written chunk come back.
    """
    wanted = None if topics is None else list(topics)
    window = _time_window(start_ns, end_ns)
    stream = _open(path)
    try:
        _check_magic(path, stream, recover)
        stream.seek(0)
        reader = make_reader(stream, validate_crcs=True)  # a damaged chunk is an error, not silently wrong pixels
        if recover:
            reader.get_header()
            stream.seek(0)
            iterator = NonSeekingReader(stream).iter_messages(wanted, log_time_order=False, **window)
        else:
            reader.get_summary()  # reads the footer: a truncated file fails here
            iterator = reader.iter_messages(wanted, log_time_order=True, **window)
    except McapFileError:
        stream.close()
        raise
    except Exception as exc:
        stream.close()
        raise _not_mcap(path, exc) from None
    return _iterate(path, stream, iterator, recover)


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    msgtype: str
    encoding: str
    count: int


@dataclass(frozen=True)
class McapSummary:
    """What ``agentvln record info`` prints: topics with types and counts, time range, compression."""

    message_count: int
    start_ns: int
    end_ns: int
    topics: dict[str, TopicSummary] = field(default_factory=dict)
    compression: tuple[str, ...] = ()

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9


def _summary_from_index(path: str | os.PathLike[str]) -> McapSummary | None:
    with _open(path) as stream:
        _check_magic(path, stream, recover=False)
        try:
            summary = make_reader(stream).get_summary()
        except Exception as exc:
            raise _not_mcap(path, exc) from None
    if summary is None or summary.statistics is None:
        return None
    stats = summary.statistics
    topics = {}
    for channel_id, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        topics[channel.topic] = TopicSummary(channel.topic, schema.name if schema else "",
                                             channel.message_encoding, stats.channel_message_counts.get(channel_id, 0))
    compression = tuple(sorted({c.compression or "none" for c in summary.chunk_indexes}))
    return McapSummary(stats.message_count, stats.message_start_time if stats.message_count else 0,
                       stats.message_end_time if stats.message_count else 0, topics, compression)


def _summary_by_scan(path: str | os.PathLike[str], recover: bool) -> McapSummary:
    counts: dict[str, TopicSummary] = {}
    start, end, total = None, None, 0
    for m in read_mcap(path, recover=recover):
        known = counts.get(m.topic)
        counts[m.topic] = TopicSummary(m.topic, m.msgtype, m.encoding, (known.count if known else 0) + 1)
        start = m.log_time_ns if start is None else min(start, m.log_time_ns)
        end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        total += 1
    return McapSummary(total, start or 0, end or 0, counts)


def mcap_summary(path: str | os.PathLike[str], *, recover: bool = False) -> McapSummary:
    """Topics, message counts and time range, from the file's index (fast) or, failing that, a scan."""
    if recover:
        try:
            found = _summary_from_index(path)
        except McapFileError:
            found = None
        return found if found is not None else _summary_by_scan(path, recover=True)
    found = _summary_from_index(path)
    return found if found is not None else _summary_by_scan(path, recover=False)

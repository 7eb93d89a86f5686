"""JSON and msgpack payloads for skills and topics, decoded with bounded work.

JSON is what a person types into a Zenoh CLI; msgpack is what services send each other, with
ndarrays as raw bytes (see ``arrays``). Both decode to plain Python values that a pydantic model
then validates, so one model serves both encodings.

Anyone on the network can send a payload, and a decoder holds the GIL while it builds objects
(a 32 MiB msgpack array of empty maps took 10 s and 2.3 GB), so every decode is bounded before
it builds anything large: the size before parsing, the number of items (array elements and map
entries, summed over the whole payload) while parsing, the nesting depth after (docs/security.md).
"""

from __future__ import annotations

import json
from enum import Enum
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel

from agentvln.shared import msgpack_fast
from agentvln.shared.arrays import array_to_wire

DEFAULT_MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
"""Largest payload a skill decodes unless configured otherwise (a 1080p RGB-D frame is ~14 MB)."""
DEFAULT_MAX_ITEMS = 100_000
"""Most items a payload may hold: at worst some 30-50 ms of one core to build (requests carry
arrays as bins, which count as one item; the largest list of a contract is 1000 points)."""
DEFAULT_MAX_DEPTH = 32
"""Deepest nesting of arrays and maps a payload may have (the contracts nest a few levels)."""
_JSON_COUNTED = (b",", b"[", b":")  # every JSON item but the first of an array follows one of these


class Encoding(str, Enum):
    JSON = "application/json"
    MSGPACK = "application/msgpack"


# What arrives with no explicit encoding (zenoh-cli sends payloads as zenoh/bytes or text) is JSON.
_IMPLICIT_JSON = {"", "zenoh/bytes", "zenoh/string", "text/plain", "text/json", "application/json"}


class CodecError(ValueError):
    """A payload that cannot be decoded: malformed, too large, or in an unknown encoding."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


def parse_encoding(raw: str | None) -> Encoding:
    """Map a Zenoh encoding string to one we speak; anything else is a ``CodecError``."""
    text = (raw or "").strip()
    base = text.split(";", 1)[0].strip().lower()
    if base in _IMPLICIT_JSON:
        return Encoding.JSON
    if base in {"application/msgpack", "application/x-msgpack"}:
        return Encoding.MSGPACK
    raise CodecError(
        "unsupported_encoding", f"encoding {text!r} is not supported; send application/json or application/msgpack"
    )


def _msgpack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return array_to_wire(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, BaseModel):
        return obj.model_dump(mode="python")
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, Enum):
        return obj.value
    raise TypeError(f"cannot encode {type(obj).__name__} as msgpack")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, BaseModel):
        return obj.model_dump(mode="json")
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        from agentvln.shared.arrays import array_to_json

        return array_to_json(obj)
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


def encode(value: Any, encoding: Encoding) -> bytes:
    """Encode a model or plain value. Models keep their ndarrays raw in msgpack."""
    if encoding is Encoding.JSON:
        if isinstance(value, BaseModel):
            return value.model_dump_json().encode()
        return json.dumps(value, default=_json_default, separators=(",", ":")).encode()
    if isinstance(value, BaseModel):
        value = value.model_dump(mode="python")
    return msgpack_fast.packb(value, default=_msgpack_default)


def encode_message(value: Any, encoding: Encoding) -> bytes | msgpack_fast.Packed:
    """Like ``encode``, but msgpack comes back unjoined (``Packed``), for the sender to place."""
    if encoding is Encoding.JSON:
        return encode(value, encoding)
    if isinstance(value, BaseModel):
        value = value.model_dump(mode="python")
    return msgpack_fast.pack_parts(value, default=_msgpack_default)


def check_size(size: int, max_bytes: int) -> None:
    """Refuse a payload of ``size`` bytes over ``max_bytes`` (before it is even copied)."""
    if size > max_bytes:
        raise CodecError("payload_too_large", f"payload is {size} bytes; the limit is {max_bytes}")


def decode(data: bytes | bytearray | memoryview, encoding: Encoding, *, max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
           max_items: int = DEFAULT_MAX_ITEMS, max_depth: int = DEFAULT_MAX_DEPTH) -> Any:
    """Decode to plain values with bounded work.

    Over ``max_bytes`` or ``max_items`` is ``payload_too_large``; nested deeper than ``max_depth``,
    or not valid at all, is ``malformed_payload``.
    """
    size = len(data)
    check_size(size, max_bytes)
    if size == 0:
        return {}
    try:
        value = _json(data, max_items) if encoding is Encoding.JSON else _msgpack(data, max_bytes, max_items)
    except MemoryError:
        raise CodecError("payload_too_large", "the payload does not fit in memory") from None
    check_depth(value, max_depth)
    return value


def _json(data: bytes | bytearray | memoryview, max_items: int) -> Any:
    raw = bytes(data)
    if len(raw) > max_items:  # shorter payloads cannot hold more items than bytes
        upper = sum(raw.count(c) for c in _JSON_COUNTED)  # an upper bound: strings are counted too
        if upper > max_items:
            raise CodecError("payload_too_large", f"the JSON payload may hold up to {upper} items; the limit is "
                                                  f"{max_items} (commas, colons and brackets count, in strings too)")
    try:
        return json.loads(raw)
    except RecursionError:
        raise CodecError("malformed_payload", "not valid JSON: nested too deeply") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CodecError("malformed_payload", f"not valid JSON: {exc}") from None


def _msgpack(data: bytes | bytearray | memoryview, max_bytes: int, max_items: int) -> Any:
    try:
        return msgpack_fast.unpackb(data, max_items=max_items)
    except msgpack_fast.TooManyItems as exc:
        raise CodecError("payload_too_large", str(exc)) from None
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        if "exceeds max_" in str(exc):  # one container longer than max_items: msgpack refused it unread
            raise CodecError("payload_too_large", f"a container holds more than {max_items} items") from None
        raise CodecError("malformed_payload", f"not valid msgpack: {exc}") from None


def check_depth(value: Any, max_depth: int) -> None:
    """Refuse values nested deeper than ``max_depth`` (validators, encoders and handlers recurse)."""
    stack = [(value, 0)]
    while stack:
        node, depth = stack.pop()
        if depth >= max_depth:
            raise CodecError("malformed_payload", f"the payload is nested more than {max_depth} deep")
        for child in node.values() if isinstance(node, dict) else node if isinstance(node, list) else ():
            if isinstance(child, (dict, list)):
                stack.append((child, depth + 1))

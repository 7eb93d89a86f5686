"""JSON and msgpack payloads for skills and topics, with size limits checked before decoding.

JSON is what a person types into a Zenoh CLI; msgpack is what services send each other, with
ndarrays as raw bytes (see ``arrays``). Both decode to plain Python values that a pydantic model
then validates, so one model serves both encodings.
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


def decode(data: bytes | bytearray | memoryview, encoding: Encoding, *, max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> Any:
    """Decode to plain values, refusing payloads over ``max_bytes`` before parsing them."""
    size = len(data)
    if size > max_bytes:
        raise CodecError("payload_too_large", f"payload is {size} bytes; the limit is {max_bytes}")
    if encoding is Encoding.JSON:
        if size == 0:
            return {}
        try:
            return json.loads(bytes(data))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CodecError("malformed_payload", f"not valid JSON: {exc}") from None
    if size == 0:
        return {}
    try:
        return msgpack_fast.unpackb(data)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise CodecError("malformed_payload", f"not valid msgpack: {exc}") from None

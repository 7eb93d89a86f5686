"""numpy arrays inside pydantic models, as they cross a service boundary.

On the wire an array is a map ``{"dtype": "float32", "shape": [480, 640], "data": <bytes>}``:
raw little-endian bytes in msgpack, base64 text in JSON. Only plain numeric dtypes are accepted
(no ``object``, no structured dtypes), and the byte count is checked against dtype x shape before
``np.frombuffer`` touches it, so a malformed map is a validation error and never a crash.
"""

from __future__ import annotations

import base64
import binascii
import math
from typing import Annotated, Any

import numpy as np
from pydantic import PlainSerializer, PlainValidator, WithJsonSchema

ALLOWED_DTYPES: frozenset[str] = frozenset(
    {"bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
     "float16", "float32", "float64"}
)
MAX_ARRAY_DIMS = 8


def _dtype_from_name(name: object) -> np.dtype:
    if not isinstance(name, str):
        raise ValueError(f"array dtype must be a string, got {type(name).__name__}")
    try:
        dtype = np.dtype(name)
    except TypeError as exc:
        raise ValueError(f"unknown array dtype {name!r}") from exc
    if dtype.name not in ALLOWED_DTYPES:
        raise ValueError(f"array dtype {name!r} not allowed; use one of {sorted(ALLOWED_DTYPES)}")
    return dtype.newbyteorder("<") if dtype.itemsize > 1 else dtype


def _shape_from(value: object) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or len(value) > MAX_ARRAY_DIMS:
        raise ValueError(f"array shape must be a list of at most {MAX_ARRAY_DIMS} integers")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in value):
        raise ValueError(f"array shape must hold non-negative integers, got {value!r}")
    return tuple(value)


def _data_bytes(data: object) -> bytes | bytearray | memoryview:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return data
    if isinstance(data, str):  # JSON form
        try:
            return base64.b64decode(data, validate=True)
        except binascii.Error as exc:
            raise ValueError("array data is not valid base64") from exc
    raise ValueError(f"array data must be bytes or base64 text, got {type(data).__name__}")


def array_from_wire(value: Any) -> np.ndarray:
    """Validate a wire map (or an ndarray passed in-process) into an ndarray."""
    if isinstance(value, np.ndarray):
        _dtype_from_name(value.dtype.name)
        return value
    if not isinstance(value, dict) or not {"dtype", "shape", "data"} <= value.keys():
        raise ValueError('an array must be a map with "dtype", "shape" and "data"')
    dtype = _dtype_from_name(value["dtype"])
    shape = _shape_from(value["shape"])
    data = _data_bytes(value["data"])
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise ValueError(
            f"array data holds {len(data)} bytes; dtype {dtype.name} x shape {list(shape)} needs {expected}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def array_to_wire(array: np.ndarray) -> dict[str, Any]:
    """The msgpack form: raw bytes, no copy when the array is already contiguous little-endian."""
    dtype = array.dtype
    if dtype.byteorder == ">" or (dtype.byteorder == "=" and np.little_endian is False):
        array = array.astype(dtype.newbyteorder("<"))
    shape = list(array.shape)
    flat = array.reshape(-1) if array.flags.c_contiguous else array.flatten()  # flat: 0-d arrays too
    return {"dtype": array.dtype.name, "shape": shape, "data": flat.data.cast("B")}


def array_to_json(array: np.ndarray) -> dict[str, Any]:
    """The JSON form: same map, data as base64 text."""
    wire = array_to_wire(array)
    wire["data"] = base64.b64encode(wire["data"]).decode("ascii")
    return wire


_ARRAY_JSON_SCHEMA = {
    "type": "object",
    "description": "numpy array: raw little-endian bytes (base64 in JSON) with dtype and shape",
    "properties": {
        "dtype": {"type": "string", "enum": sorted(ALLOWED_DTYPES)},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["dtype", "shape", "data"],
}

NDArray = Annotated[
    np.ndarray,
    PlainValidator(array_from_wire),
    # In python mode the ndarray itself is kept, so the msgpack encoder can send its raw buffer.
    PlainSerializer(array_to_json, when_used="json"),
    WithJsonSchema(_ARRAY_JSON_SCHEMA),
]
"""Type for an ndarray field of a pydantic model (validated, JSON- and msgpack-serialisable)."""


def _blob_from_wire(value: Any) -> bytes:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=True)
        except binascii.Error as exc:
            raise ValueError("not valid base64") from exc
    raise ValueError(f"expected bytes or base64 text, got {type(value).__name__}")


Blob = Annotated[
    bytes,
    PlainValidator(_blob_from_wire),
    PlainSerializer(lambda b: base64.b64encode(b).decode("ascii"), when_used="json"),
    WithJsonSchema({"type": "string", "contentEncoding": "base64", "description": "binary; base64 in JSON"}),
]
"""Binary data (an encoded image, say): raw bytes in msgpack, standard base64 in JSON."""

"""Codecs and array contracts: what arrives is decoded safely or refused with a clear code."""

from __future__ import annotations

import base64

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import BaseModel

from agentvln.shared.arrays import ALLOWED_DTYPES, Blob, NDArray, array_from_wire, array_to_wire
from agentvln.shared.codec import CodecError, Encoding, decode, encode, parse_encoding


class Holder(BaseModel):
    array: NDArray
    label: str = "x"


dtypes = st.sampled_from(sorted(ALLOWED_DTYPES)).map(np.dtype)


@settings(max_examples=100, deadline=None)
@given(array=dtypes.flatmap(lambda d: hnp.arrays(d, hnp.array_shapes(min_dims=0, max_dims=4, max_side=5))),
       encoding=st.sampled_from(list(Encoding)))
def test_any_allowed_array_round_trips(array: np.ndarray, encoding: Encoding) -> None:
    back = Holder.model_validate(decode(encode(Holder(array=array), encoding), encoding)).array
    assert back.dtype == array.dtype and back.shape == array.shape
    assert np.array_equal(back, array, equal_nan=array.dtype.kind == "f")


def test_non_contiguous_and_big_endian_arrays_are_sent_correctly() -> None:
    a = np.arange(24, dtype=">f4").reshape(4, 6)[:, ::2]
    back = array_from_wire(msgpack.unpackb(msgpack.packb(array_to_wire(a))))
    assert np.array_equal(back, a) and back.dtype == np.dtype("<f4")


@pytest.mark.parametrize(("wire", "message"), [
    ({"dtype": "object", "shape": [1], "data": b"12345678"}, "not allowed"),
    ({"dtype": "V8", "shape": [1], "data": b"12345678"}, "not allowed"),
    ({"dtype": "float99", "shape": [1], "data": b""}, "unknown array dtype"),
    ({"dtype": 5, "shape": [1], "data": b""}, "must be a string"),
    ({"dtype": "uint8", "shape": [3], "data": b"ab"}, "needs 3"),
    ({"dtype": "uint8", "shape": [True], "data": b"a"}, "non-negative integers"),
    ({"dtype": "uint8", "shape": [1] * 9, "data": b"a"}, "at most 8"),
    ({"dtype": "uint8", "shape": [2], "data": "!!notbase64"}, "base64"),
    ({"dtype": "uint8", "shape": [2]}, "must be a map"),
    ([1, 2, 3], "must be a map"),
])
def test_malformed_arrays_are_refused(wire: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        array_from_wire(wire)


def test_json_form_is_base64() -> None:
    wire = Holder(array=np.array([1, 2], np.uint16)).model_dump(mode="json")["array"]
    assert wire == {"dtype": "uint16", "shape": [2], "data": base64.b64encode(b"\x01\x00\x02\x00").decode()}


@pytest.mark.parametrize(("raw", "expected"), [
    (None, Encoding.JSON), ("", Encoding.JSON), ("zenoh/bytes", Encoding.JSON), ("text/plain", Encoding.JSON),
    ("application/json", Encoding.JSON), ("application/json;charset=utf-8", Encoding.JSON),
    ("application/msgpack", Encoding.MSGPACK), ("application/x-msgpack", Encoding.MSGPACK),
])
def test_encodings_understood(raw: str | None, expected: Encoding) -> None:
    assert parse_encoding(raw) is expected


def test_unknown_encoding_is_refused() -> None:
    with pytest.raises(CodecError) as exc:
        parse_encoding("application/cbor")
    assert exc.value.code == "unsupported_encoding"


def test_size_limit_is_checked_before_parsing() -> None:
    with pytest.raises(CodecError) as exc:
        decode(b"x" * 101, Encoding.JSON, max_bytes=100)  # not JSON either: the size check comes first
    assert exc.value.code == "payload_too_large"


@pytest.mark.parametrize(("data", "encoding"), [
    (b"{", Encoding.JSON), (b"\xff", Encoding.JSON), (b"\xc1", Encoding.MSGPACK),
    (b"\x81\xa1", Encoding.MSGPACK), (msgpack.packb(1) + b"\x01", Encoding.MSGPACK),
])
def test_malformed_payloads_are_refused(data: bytes, encoding: Encoding) -> None:
    with pytest.raises(CodecError) as exc:
        decode(data, encoding)
    assert exc.value.code == "malformed_payload"


def test_empty_payload_is_an_empty_request() -> None:
    assert decode(b"", Encoding.JSON) == {} and decode(b"", Encoding.MSGPACK) == {}


class BlobHolder(BaseModel):
    blob: Blob


@pytest.mark.parametrize("encoding", list(Encoding))
def test_blobs_are_raw_in_msgpack_and_standard_base64_in_json(encoding: Encoding) -> None:
    data = bytes(range(256)) * 3
    wire = encode(BlobHolder(blob=data), encoding)
    assert BlobHolder.model_validate(decode(wire, encoding)).blob == data
    if encoding is Encoding.JSON:
        assert base64.b64encode(data).decode() in wire.decode()
    with pytest.raises(ValueError):
        BlobHolder.model_validate({"blob": "not base64!"})


# -- bounded work: items and depth (docs/security.md) ------------------------------------------

def _nested(inner: int, outer: int, item: bytes = b"\x80") -> bytes:
    one = b"\xdd" + inner.to_bytes(4, "big") + item * inner
    return b"\xdd" + outer.to_bytes(4, "big") + one * outer


@pytest.mark.parametrize(("data", "encoding"), [
    (b"\xdd" + (200_000).to_bytes(4, "big") + b"\x80" * 200_000, Encoding.MSGPACK),  # one long array
    (_nested(600, 400), Encoding.MSGPACK),                  # many short arrays of empty maps
    (_nested(600, 400, b"\x90"), Encoding.MSGPACK),         # ... of empty arrays
    (_nested(600, 400, b"\xa2ab"), Encoding.MSGPACK),       # ... of small strings
    (msgpack.packb([{"k": [1, 2]}] * 60_000), Encoding.MSGPACK),
    (b"[" + b"{}," * 100_000 + b"{}]", Encoding.JSON),
    (b'{"a": [' + b"1," * 100_000 + b"1]}", Encoding.JSON),
])
def test_too_many_items_are_refused_as_too_large(data: bytes, encoding: Encoding) -> None:
    with pytest.raises(CodecError) as exc:
        decode(data, encoding, max_items=100_000)
    assert exc.value.code == "payload_too_large" and "100000" in exc.value.detail


@pytest.mark.parametrize("encoding", list(Encoding))
def test_payloads_within_the_item_limit_decode(encoding: Encoding) -> None:
    value = {"points": [[float(i), 1.5] for i in range(30_000)], "label": "a, b: [c]"}
    assert decode(encode(value, encoding), encoding, max_items=100_000) == value


@pytest.mark.parametrize(("data", "encoding"), [
    (b"\x91" * 33 + b"\xc0", Encoding.MSGPACK),
    (b"\x81\xa1k" * 40 + b"\xc0", Encoding.MSGPACK),
    (b"\x91" * 2000 + b"\xc0", Encoding.MSGPACK),     # past msgpack's own stack
    (b"[" * 33 + b"]" * 33, Encoding.JSON),
    (b"[" * 50_000 + b"]" * 50_000, Encoding.JSON),  # past Python's recursion limit
])
def test_deep_nesting_is_malformed(data: bytes, encoding: Encoding) -> None:
    with pytest.raises(CodecError) as exc:
        decode(data, encoding, max_depth=32)
    assert exc.value.code == "malformed_payload"


@pytest.mark.parametrize("encoding", list(Encoding))
def test_nesting_up_to_the_limit_decodes(encoding: Encoding) -> None:
    value: object = 1
    for _ in range(31):
        value = [value]
    assert decode(encode(value, encoding), encoding, max_depth=32) == value


def test_a_large_frame_payload_is_not_slowed_by_the_limits() -> None:
    frame = {"rgb": {"dtype": "uint8", "shape": [480, 640, 3], "data": bytes(480 * 640 * 3)}, "seq": 1}
    back = decode(msgpack.packb(frame), Encoding.MSGPACK, max_items=100)
    assert isinstance(back["rgb"]["data"], memoryview) and back["seq"] == 1  # still zero-copy

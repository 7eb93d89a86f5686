"""The one-copy msgpack path writes and reads exactly what standard msgpack does."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agentvln.shared import msgpack_fast
from agentvln.shared.codec import _msgpack_default

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=False),
    st.text(max_size=40), st.binary(max_size=300),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=10), inner, max_size=6)), max_leaves=30)


def with_padding(value: object) -> dict:
    """Make the payload big enough for the zero-copy reader (a 70 kB bin beside the value)."""
    return {"value": value, "pad": b"\x07" * 70_000}


@settings(max_examples=200, deadline=None)
@given(value=values)
def test_unpack_matches_msgpack(value: object) -> None:
    for doc in (value, with_padding(value)):
        packed = msgpack.packb(doc, use_bin_type=True)
        ours = msgpack_fast.unpackb(packed)
        assert _materialise(ours) == msgpack.unpackb(packed, raw=False, strict_map_key=False)


def _materialise(value: object) -> object:
    if isinstance(value, memoryview):
        return bytes(value)
    if isinstance(value, list):
        return [_materialise(v) for v in value]
    if isinstance(value, dict):
        return {k: _materialise(v) for k, v in value.items()}
    return value


@settings(max_examples=50, deadline=None)
@given(n=st.integers(0, 3), size=st.sampled_from([1, 100, 5000, 300_000]), extra=values)
def test_pack_is_byte_identical_to_msgpack(n: int, size: int, extra: object) -> None:
    arrays = [np.arange(size, dtype=np.float32) + i for i in range(n)]
    doc = {"arrays": arrays, "extra": extra, "nested": {"a": arrays[:1]}}
    assert msgpack_fast.packb(doc, default=_msgpack_default) == msgpack.packb(
        doc, default=_msgpack_default, use_bin_type=True)


def test_large_bins_come_back_as_views_of_the_payload() -> None:
    payload = msgpack.packb({"data": b"\x01" * 100_000, "small": b"ab"}, use_bin_type=True)
    out = msgpack_fast.unpackb(payload)
    assert isinstance(out["data"], memoryview) and out["data"].obj is payload
    assert out["small"] == b"ab" and isinstance(out["small"], bytes)


@pytest.mark.parametrize("doc", [
    {"ext": msgpack.ExtType(5, b"xyz"), "pad": b"\x00" * 70_000},  # ext types: msgpack's own reader
    {"many": list(range(30_000)), "pad": b"\x00" * 70_000},  # too many items: handed over
])
def test_what_the_small_reader_hands_over(doc: dict) -> None:
    packed = msgpack.packb(doc, use_bin_type=True)
    assert _materialise(msgpack_fast.unpackb(packed)) == msgpack.unpackb(packed, raw=False)


def test_deep_nesting_is_refused_not_a_crash() -> None:
    packed = b"\x91" * 5000 + msgpack.packb(b"\x00" * 70_000, use_bin_type=True)
    with pytest.raises((ValueError, msgpack.StackError)):
        msgpack_fast.unpackb(packed)


@pytest.mark.parametrize("packed", [
    msgpack.packb({"pad": b"\x00" * 70_000}, use_bin_type=True)[:-10],  # truncated
    msgpack.packb({"pad": b"\x00" * 70_000}, use_bin_type=True) + b"\x01",  # trailing bytes
    b"\x81\xa3pad\xc6" + (70_000).to_bytes(4, "big") + b"\x00" * 69_999,  # bin shorter than its header
    b"\x82\xa3pad\xc6" + (70_000).to_bytes(4, "big") + b"\x00" * 70_000 + b"\xa1\xff\x01",  # bad utf-8 key
])
def test_malformed_large_payloads_raise(packed: bytes) -> None:
    with pytest.raises((ValueError, msgpack.ExtraData, msgpack.FormatError)):
        msgpack_fast.unpackb(packed)


def test_pack_parts_joins_and_writes_the_same_bytes() -> None:
    doc = {"rgb": np.arange(30_000, dtype=np.uint8), "depth": np.ones((50, 60), np.float32), "seq": 3,
           "small": np.arange(4, dtype=np.int16)}
    expected = msgpack.packb(doc, default=_msgpack_default, use_bin_type=True)
    packed = msgpack_fast.pack_parts(doc, default=_msgpack_default)
    assert packed.nbytes == len(expected) and packed.join() == expected
    buf = bytearray(packed.nbytes)
    packed.write_into(buf)
    assert bytes(buf) == expected
    tiny = msgpack_fast.pack_parts({"n": 1}, default=_msgpack_default)
    assert tiny.join() == msgpack.packb({"n": 1}) and len(tiny.pieces) == 1

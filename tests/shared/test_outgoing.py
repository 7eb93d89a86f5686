"""Outgoing payloads: small messages go as bytes, large ones staged once in zenoh shared memory."""

from __future__ import annotations

import threading

import numpy as np
import zenoh

from agentvln.shared.codec import Encoding, decode, encode, encode_message
from agentvln.shared.zenoh_session import SHM_MIN_BYTES, outgoing


def test_small_and_json_messages_stay_bytes() -> None:
    assert outgoing(encode_message({"n": 1}, Encoding.MSGPACK)) == encode({"n": 1}, Encoding.MSGPACK)
    big_json = encode_message({"data": np.zeros(SHM_MIN_BYTES, np.uint8)}, Encoding.JSON)
    assert isinstance(big_json, bytes) and outgoing(big_json) is big_json


def test_large_messages_carry_exactly_the_encoded_bytes() -> None:
    value = {"a": np.arange(SHM_MIN_BYTES, dtype=np.uint8), "b": np.full((64, 80), 2.5, np.float32), "seq": 7}
    expected = encode(value, Encoding.MSGPACK)
    payloads = [outgoing(encode_message(value, Encoding.MSGPACK)) for _ in range(3)]
    for payload in payloads:  # held at once: each has its own buffer, none overwrote another
        raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else payload
        assert raw == expected
    assert decode(payloads[0].to_bytes() if isinstance(payloads[0], zenoh.ZBytes) else payloads[0],
                  Encoding.MSGPACK)["seq"] == 7


def test_staging_is_thread_safe() -> None:
    errors: list[str] = []

    def worker(k: int) -> None:
        value = {"k": k, "data": np.full(SHM_MIN_BYTES * 2, k, np.uint8)}
        expected = encode(value, Encoding.MSGPACK)
        for _ in range(20):
            payload = outgoing(encode_message(value, Encoding.MSGPACK))
            raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else payload
            if raw != expected:
                errors.append(f"thread {k}: wrong bytes")

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors

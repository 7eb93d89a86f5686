"""Encoding a 640x480 RGB-D frame: plain msgpack against the one-copy path the codec uses.

    .venv/bin/python benchmarks/codec_frame.py

Justifies shared/msgpack_fast.py: the same bytes on the wire, fewer copies of the arrays. The last
rows time what a sender does before zenoh takes over: ``bytes`` wrapped in a ``ZBytes`` (a copy,
and zenoh copies once more into shared memory when it sends), against ``outgoing``'s staging of
the packed pieces in a shared-memory buffer (which zenoh sends as it is).
"""

from __future__ import annotations

import sys
from pathlib import Path

import msgpack
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.shared import msgpack_fast  # noqa: E402
from agentvln.shared.codec import _msgpack_default  # noqa: E402
from agentvln.shared.zenoh_session import outgoing  # noqa: E402
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame  # noqa: E402
from benchmarks.timing import median_ms  # noqa: E402


def frame() -> RGBDFrame:
    rng = np.random.default_rng(0)
    return RGBDFrame(seq=0, stamp=0.0, intrinsics=CameraIntrinsics.from_hfov(), pose=Pose(),
                     rgb=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                     depth=rng.random((480, 640), dtype=np.float32))


def main() -> None:
    value = frame().model_dump(mode="python")
    plain = msgpack.packb(value, default=_msgpack_default, use_bin_type=True)
    fast = msgpack_fast.packb(value, default=_msgpack_default)
    assert plain == fast, "the fast path must produce the same bytes"
    def timed(fn) -> float:  # noqa: ANN001
        return median_ms(fn, 200, warmup=10)

    rows = [
        ("pack: msgpack.packb", timed(lambda: msgpack.packb(value, default=_msgpack_default, use_bin_type=True))),
        ("pack: msgpack_fast.packb", timed(lambda: msgpack_fast.packb(value, default=_msgpack_default))),
        ("unpack: msgpack.unpackb", timed(lambda: msgpack.unpackb(plain, raw=False))),
        ("unpack: msgpack_fast.unpackb", timed(lambda: msgpack_fast.unpackb(plain))),
        ("send: packb + ZBytes(bytes)", timed(lambda: zenoh.ZBytes(msgpack_fast.packb(value, default=_msgpack_default)))),
        ("send: pack_parts + shm staging", timed(lambda: outgoing(msgpack_fast.pack_parts(value, default=_msgpack_default)))),
    ]
    print(f"RGB-D frame, {len(plain):,} B of msgpack")
    for name, ms in rows:
        print(f"{name:<32}{ms:8.3f} ms")
    print(f"pack   x{rows[0][1] / rows[1][1]:.2f} faster, unpack x{rows[2][1] / rows[3][1]:.2f} faster")
    print("send rows: the ZBytes path is copied once more by zenoh itself when it goes out; the staged one is not")


if __name__ == "__main__":
    main()

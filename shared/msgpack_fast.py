"""msgpack for messages that carry large arrays, without copying the arrays more than once.

The output is standard msgpack (any msgpack library reads it); only the way it is produced and
consumed differs from ``msgpack.packb``/``unpackb``:

- packing: large array buffers are replaced by unique 16-byte placeholders, the skeleton is packed
  by msgpack's C packer, and the placeholders are then swapped for bin headers plus the array
  bytes, written once: joined into one ``bytes`` (``packb``), or left as pieces (``pack_parts``)
  for the sender to write where it wants them (a shared-memory buffer, ``zenoh_session.outgoing``);
- unpacking: for large payloads a small parser walks the structure and returns large bins as
  zero-copy memoryview slices (so ``np.frombuffer`` views the payload itself). Its work is bounded:
  a payload with too many small items, ext types or deep nesting is handed to msgpack's C
  unpacker instead, which ``max_items`` bounds too (``TooManyItems``): no container may be longer
  (msgpack's own ``max_array_len``/``max_map_len`` refuse it from its header), and the lengths of
  the containers built so far are summed by the list and map hooks, which stop the parse.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable
from typing import Any

import msgpack

SPLICE_MIN_BYTES = 4096  # arrays smaller than this are packed inline by msgpack
ZERO_COPY_MIN_PAYLOAD = 64 * 1024  # payloads smaller than this go straight to msgpack's C unpacker
_BIN_VIEW_MIN = 1024  # bins at least this large are returned as memoryviews
_MAX_ITEMS = 20_000  # beyond this many items the C unpacker is faster: hand over
_MAX_DEPTH = 32


class _Placeholder:
    __slots__ = ("token", "buffer")

    def __init__(self, token: bytes, buffer: memoryview) -> None:
        self.token = token
        self.buffer = buffer


def _bin_header(n: int) -> bytes:
    if n < 0x100:
        return b"\xc4" + n.to_bytes(1, "big")
    if n < 0x10000:
        return b"\xc5" + n.to_bytes(2, "big")
    return b"\xc6" + n.to_bytes(4, "big")


class Packed:
    """A packed message as the pieces it is made of: skeleton slices, bin headers and array buffers.

    ``join()`` gives one ``bytes`` (the one copy of each array); ``write_into(buf)`` copies the
    pieces into a buffer the caller owns (a reused scratch buffer, shared memory staging) instead.
    """

    __slots__ = ("pieces", "nbytes")

    def __init__(self, pieces: list[bytes | memoryview], nbytes: int) -> None:
        self.pieces = pieces
        self.nbytes = nbytes

    def join(self) -> bytes:
        if len(self.pieces) == 1 and isinstance(self.pieces[0], bytes):
            return self.pieces[0]
        return b"".join(self.pieces)

    def write_into(self, buf: bytearray | memoryview) -> None:
        """Copy the message into ``buf[:nbytes]``."""
        with memoryview(buf) as out:
            pos = 0
            for piece in self.pieces:
                n = len(piece) if isinstance(piece, bytes) else piece.nbytes
                out[pos:pos + n] = piece
                pos += n
        assert pos == self.nbytes


def pack_parts(value: Any, default: Callable[[Any], Any]) -> Packed:
    """Pack ``value`` without joining: large memoryviews from ``default`` stay as pieces."""
    salt = b""
    spliced: list[_Placeholder] = []

    def hook(obj: Any) -> Any:
        nonlocal salt
        wire = default(obj)
        if isinstance(wire, dict):
            for key, item in wire.items():
                if isinstance(item, memoryview) and item.nbytes >= SPLICE_MIN_BYTES:
                    if not salt:
                        salt = os.urandom(12)
                    token = salt + len(spliced).to_bytes(4, "big")
                    spliced.append(_Placeholder(token, item))
                    wire[key] = token
        return wire

    skeleton = msgpack.packb(value, default=hook, use_bin_type=True)
    if not spliced:
        return Packed([skeleton], len(skeleton))
    pieces: list[bytes | memoryview] = []
    view = memoryview(skeleton)
    src = 0
    nbytes = len(skeleton)
    for p in spliced:
        at = skeleton.index(b"\xc4\x10" + p.token, src)
        header = _bin_header(p.buffer.nbytes)
        pieces += (view[src:at], header, p.buffer)
        nbytes += len(header) + p.buffer.nbytes - 18
        src = at + 18  # bin8 header + 16-byte token
    pieces.append(view[src:])
    return Packed(pieces, nbytes)


def packb(value: Any, default: Callable[[Any], Any]) -> bytes:
    """Pack ``value``; large memoryviews in what ``default`` returns for an object are spliced in."""
    return pack_parts(value, default).join()  # the one copy of each array


class TooManyItems(ValueError):
    """The payload holds more items (array elements and map entries, summed) than allowed."""


class _HandOver(Exception):
    """The payload is better (or only) read by msgpack's C unpacker."""


_U8, _U16, _U32, _U64 = struct.Struct(">B"), struct.Struct(">H"), struct.Struct(">I"), struct.Struct(">Q")
_I8, _I16, _I32, _I64 = struct.Struct(">b"), struct.Struct(">h"), struct.Struct(">i"), struct.Struct(">q")
_F32, _F64 = struct.Struct(">f"), struct.Struct(">d")
_FIXED = {0xCC: _U8, 0xCD: _U16, 0xCE: _U32, 0xCF: _U64, 0xD0: _I8, 0xD1: _I16, 0xD2: _I32, 0xD3: _I64,
          0xCA: _F32, 0xCB: _F64}
_LEN = {0xC4: _U8, 0xC5: _U16, 0xC6: _U32, 0xD9: _U8, 0xDA: _U16, 0xDB: _U32, 0xDC: _U16, 0xDD: _U32,
        0xDE: _U16, 0xDF: _U32}


class _Reader:
    def __init__(self, data: memoryview, max_items: int | None = None) -> None:
        self.data = data
        self.pos = 0
        self.items = 0
        self.max_items = _MAX_ITEMS if max_items is None else min(_MAX_ITEMS, max_items)

    def take(self, n: int) -> memoryview:
        end = self.pos + n
        if end > len(self.data):
            raise ValueError("truncated msgpack payload")
        chunk = self.data[self.pos:end]
        self.pos = end
        return chunk

    def value(self, depth: int = 0) -> Any:
        self.items += 1
        if self.items > self.max_items or depth > _MAX_DEPTH:
            raise _HandOver
        b = self.take(1)[0]
        if b <= 0x7F:
            return b
        if b >= 0xE0:
            return b - 0x100
        if 0xA0 <= b <= 0xBF:
            return self.str(b & 0x1F)
        if 0x90 <= b <= 0x9F:
            return [self.value(depth + 1) for _ in range(b & 0x0F)]
        if 0x80 <= b <= 0x8F:
            return self.map(b & 0x0F, depth)
        if b == 0xC0:
            return None
        if b in (0xC2, 0xC3):
            return b == 0xC3
        if b in _FIXED:
            s = _FIXED[b]
            return s.unpack(self.take(s.size))[0]
        if b in _LEN:
            s = _LEN[b]
            n = s.unpack(self.take(s.size))[0]
            if b <= 0xC6:
                chunk = self.take(n)
                return chunk if n >= _BIN_VIEW_MIN else bytes(chunk)
            if b <= 0xDB:
                return self.str(n)
            if b <= 0xDD:
                return [self.value(depth + 1) for _ in range(n)]
            return self.map(n, depth)
        raise _HandOver  # ext types, and 0xC1 (never used): let msgpack judge

    def str(self, n: int) -> str:
        return str(self.take(n), "utf-8")

    def map(self, n: int, depth: int) -> dict[Any, Any]:
        out: dict[Any, Any] = {}
        for _ in range(n):
            key = self.value(depth + 1)
            if isinstance(key, memoryview):
                key = bytes(key)
            try:
                out[key] = self.value(depth + 1)
            except TypeError:  # unhashable key
                raise _HandOver from None
        return out


class _Counter:
    """msgpack's list and map hook: sums the lengths of the containers built, stops past ``limit``.

    An empty container counts as one (it is an object built too). msgpack builds containers inner
    first, so the sum is checked before any outer container is built: the work done is at most
    ``limit`` items plus the scalars of one container (at most ``limit`` too).
    """

    __slots__ = ("items", "limit")

    def __init__(self, limit: int) -> None:
        self.items = 0
        self.limit = limit

    def __call__(self, container: Any) -> Any:
        self.items += len(container) or 1
        if self.items > self.limit:
            raise TooManyItems(f"the payload holds more than {self.limit} items")
        return container


def unpackb(data: bytes | bytearray | memoryview, *, max_items: int | None = None) -> Any:
    """Unpack; large payloads keep large bins as zero-copy memoryviews into ``data``.

    With ``max_items``, a payload holding more items is refused with ``TooManyItems`` (or msgpack's
    ``ValueError`` "... exceeds max_array_len") before more than about twice that many are built.
    """
    if len(data) >= ZERO_COPY_MIN_PAYLOAD:
        reader = _Reader(memoryview(data).cast("B"), max_items)
        try:
            value = reader.value()
        except _HandOver:
            pass
        else:
            if reader.pos != len(data):
                raise ValueError(f"{len(data) - reader.pos} bytes of extra data after the msgpack value")
            return value
    if max_items is None:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    count = _Counter(max_items)
    return msgpack.unpackb(data, raw=False, strict_map_key=False, max_array_len=max_items, max_map_len=max_items,
                           list_hook=count, object_hook=count)

"""Large skill payloads written straight into the receiver's memory, between processes on one host.

zenoh-python 1.10 gives Python no zero-copy access to a payload: a 2 MB frame sent through zenoh's
own shared memory is copied into it and copied out again by the receiver (``to_bytes``), so a
frame round trip costs about twice a plain socket's. Between AgentVLN processes that share a host
a large payload therefore does not travel through zenoh at all. Each process owns an *inbox*, a
``/dev/shm`` segment; a sender allocates a block in the receiver's inbox, packs the message
straight into it (the one copy) and sends zenoh only a small reference. The receiver decodes the
block in place: the arrays it hands to a handler (or returns from ``call``) are read-only views of
its own inbox, and the block is freed when the last of them is garbage-collected. A frame thus
costs one copy per direction instead of three, and no process ever sees bytes change under it:
only the receiver frees a block, and only a free block is written.

Who may send a reference to whom is decided by a *host key*: the boot id, the identity of the
``/dev/shm`` mount and the user id. Processes with equal keys can open each other's inboxes;
everyone else (another machine on the LAN, a container with its own ``/dev/shm``, a Zenoh CLI)
never sees a reference and gets the payload inline. The key and the inbox name travel in zenoh
attachments on every query and reply (docs/skill-protocol.md).

Blocks are allocated under a lock shared by every process that uses the inbox (an fcntl record
lock on byte 1 of its file; the owner holds byte 0 for as long as it lives, which is how a
starting process tells orphaned inboxes of crashed ones and removes them). A block written but
never claimed (the receiver timed out and left, the sender died mid-write) is reclaimed after
``_LEASE_S``. When an inbox is full - a receiver that keeps many frames alive - senders fall back
to sending the payload inline, through zenoh: slower, never wrong.
"""

from __future__ import annotations

import atexit
import collections
import errno
import fcntl
import logging
import mmap
import os
import re
import secrets
import struct
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from agentvln.shared.msgpack_fast import Packed

log = logging.getLogger(__name__)

SHM_DIR = Path("/dev/shm")
SEGMENT_PREFIX = "agentvln-"
_SEGMENT_NAME = re.compile(r"agentvln-[0-9]+-[0-9a-f]{16}")

MIN_REF_BYTES = 64 * 1024
"""Payloads at least this large go by reference when the peer shares the host."""
DEFAULT_INBOX_BYTES = 64 * 1024 * 1024

_MAGIC = b"AVLNBOX1"
_HEADER = struct.Struct("<8sQQQ")  # magic, nonce, capacity, owner pid
_ENTRY = struct.Struct("<QQQIId")  # offset, size, generation, state, writer pid, stamp
_TABLE_AT = 64
MAX_BLOCKS = 64
_DATA_START = 4096
_ALIGN = 64
_FREE, _WRITING, _HELD = 0, 1, 2
_LEASE_S = 30.0  # a block written and never claimed for this long is reclaimed
_ALIVE_BYTE, _ALLOC_BYTE = 0, 1
_LOCK_WAIT_S = 0.05  # a peer holding the inbox lock longer is stopped or hung: go inline instead of waiting
_MAX_PEER_INBOXES = 16

ATTACHMENT_PREFIX = b"avln1 "
UNREACHABLE = "payload_unreachable"
"""The reference names an inbox that is not this process's (or not open): resend inline."""
EXPIRED = "payload_expired"
"""The block was reclaimed before it was claimed (it waited past the lease): resend inline."""


class PayloadRefError(Exception):
    """A reference that cannot be resolved here; ``code`` is the skill error code to report."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


# -- host key and attachments ----------------------------------------------------------------


def _compute_host_key() -> str | None:
    try:
        boot_id = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        st = SHM_DIR.stat()
    except OSError:
        return None
    if not os.access(SHM_DIR, os.W_OK):
        return None
    return f"{boot_id.replace('-', '')}.{st.st_dev:x}.{st.st_ino:x}.{os.getuid()}"


@dataclass(frozen=True)
class PeerInfo:
    """What an attachment says about the process at the other end."""

    host: str | None = None
    inbox: str | None = None
    ref: bool = False


NO_PEER = PeerInfo()


_parsed: dict[bytes, PeerInfo] = {}  # a peer sends the same attachment every time


def parse_attachment(raw: bytes | None) -> PeerInfo:
    """Read a caller's or replier's attachment; anything else (or nothing) means "inline only"."""
    if not raw or not raw.startswith(ATTACHMENT_PREFIX) or len(raw) > 256:
        return NO_PEER
    info = _parsed.get(raw)
    if info is None:
        info = _parse_fields(raw)
        if len(_parsed) >= 1024:
            _parsed.clear()
        _parsed[raw] = info
    return info


def _parse_fields(raw: bytes) -> PeerInfo:
    try:
        fields = dict(part.partition("=")[::2] for part in raw[len(ATTACHMENT_PREFIX):].decode("ascii").split())
    except (UnicodeDecodeError, ValueError):
        return NO_PEER
    inbox = fields.get("inbox")
    return PeerInfo(fields.get("host") or None, inbox if inbox and _SEGMENT_NAME.fullmatch(inbox) else None,
                    "ref" in fields)


# -- the segment file ------------------------------------------------------------------------


def _lock(fd: int, byte: int, *, block: bool = True) -> None:
    fcntl.lockf(fd, fcntl.LOCK_EX if block else fcntl.LOCK_EX | fcntl.LOCK_NB, 1, byte)


def _unlock(fd: int, byte: int) -> None:
    fcntl.lockf(fd, fcntl.LOCK_UN, 1, byte)


def _try_lock(fd: int, byte: int, wait: float) -> bool:
    """Take a record lock, giving up after ``wait`` seconds (a SIGSTOPped peer must not hang us)."""
    deadline = 0.0
    while True:
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, byte)
            return True
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
        now = time.monotonic()
        if not deadline:
            deadline = now + wait
        elif now >= deadline:
            return False
        time.sleep(0.0002)


def _sweep_orphans() -> None:
    """Unlink inboxes of processes that died without removing them (nobody holds their byte 0)."""
    own = f"{SEGMENT_PREFIX}{os.getpid()}-"
    try:
        entries = list(SHM_DIR.glob(f"{SEGMENT_PREFIX}*"))
    except OSError:
        return
    for path in entries:
        if not _SEGMENT_NAME.fullmatch(path.name) or path.name.startswith(own):
            continue  # record locks never conflict within one process: ours are judged by their owner
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            continue
        try:
            _lock(fd, _ALIVE_BYTE, block=False)
        except OSError:
            continue  # its owner is alive
        else:
            path.unlink(missing_ok=True)
            log.info("removed orphaned payload inbox %s", path.name)
        finally:
            os.close(fd)  # also drops the lock we just took


class _Mapped:
    """An inbox file mapped read-write: ours (to claim and free) or a peer's (to allocate and write)."""

    def __init__(self, fd: int, name: str) -> None:
        self.fd = fd
        self.name = name
        self.mm = mmap.mmap(fd, 0)
        if len(self.mm) < _DATA_START:
            raise ValueError("truncated")
        magic, self.nonce, self.capacity, _ = _HEADER.unpack_from(self.mm, 0)
        if magic != _MAGIC or self.capacity != len(self.mm):
            raise ValueError("not a payload inbox")
        self.view = memoryview(self.mm)
        self.tlock = threading.Lock()  # record locks exclude processes, not this process's threads
        self.reserved_to = _DATA_START  # pages up to here are allocated (by us: others may have more)

    def entry(self, index: int) -> tuple[int, int, int, int, int, float]:
        return _ENTRY.unpack_from(self.mm, _TABLE_AT + index * _ENTRY.size)

    def set_entry(self, index: int, offset: int, size: int, generation: int, state: int, stamp: float) -> None:
        _ENTRY.pack_into(self.mm, _TABLE_AT + index * _ENTRY.size, offset, size, generation, state, os.getpid(), stamp)

    def allocate(self, nbytes: int) -> tuple[int, int, int] | None:
        """Reserve a block for ``nbytes`` (under the shared lock): (entry index, generation, offset)."""
        need = -(-nbytes // _ALIGN) * _ALIGN
        now = time.time()
        with self.tlock:
            if not _try_lock(self.fd, _ALLOC_BYTE, _LOCK_WAIT_S):
                return None
            try:
                used: list[tuple[int, int]] = []
                slot = -1
                for index in range(MAX_BLOCKS):
                    offset, size, _, state, _, stamp = self.entry(index)
                    if state == _HELD or (state == _WRITING and now - stamp < _LEASE_S):
                        used.append((offset, size))
                    elif slot < 0:
                        slot = index
                if slot < 0:
                    return None
                pos = _DATA_START
                for offset, size in sorted(used):
                    if offset - pos >= need:
                        break
                    pos = max(pos, offset + size)
                if pos + need > self.capacity:
                    return None
                generation = self.entry(slot)[2] + 1
                self.set_entry(slot, pos, need, generation, _WRITING, now)
                return slot, generation, pos
            finally:
                _unlock(self.fd, _ALLOC_BYTE)

    def abandon(self, index: int, generation: int) -> None:
        """Give back a block we allocated and will not write (else the lease reclaims it)."""
        with self.tlock:
            if not _try_lock(self.fd, _ALLOC_BYTE, _LOCK_WAIT_S):
                return
            try:
                offset, size, e_generation, state, _, _ = self.entry(index)
                if (e_generation, state) == (generation, _WRITING):
                    self.set_entry(index, offset, size, generation, _FREE, 0.0)
            finally:
                _unlock(self.fd, _ALLOC_BYTE)

    def close(self) -> None:
        self.view.release()
        try:
            self.mm.close()
        except BufferError:  # views still alive: the mapping goes with them
            pass
        os.close(self.fd)


class _Inbox(_Mapped):
    """This process's inbox: blocks are claimed when a reference arrives and freed by the GC."""

    @classmethod
    def create(cls, capacity: int) -> _Inbox:
        _sweep_orphans()
        name = f"{SEGMENT_PREFIX}{os.getpid()}-{secrets.token_hex(8)}"
        path = SHM_DIR / name
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        try:
            os.ftruncate(fd, capacity)
            os.pwrite(fd, _HEADER.pack(_MAGIC, secrets.randbits(63) | 1, capacity, os.getpid()), 0)
            inbox = cls(fd, name)
            # After the mapping, never before: closing any descriptor of a file (a temporary mmap
            # closes its duplicate) drops every record lock this process holds on it.
            _lock(fd, _ALIVE_BYTE, block=False)  # held while we live: how sweepers tell
            return inbox
        except BaseException:
            os.close(fd)
            path.unlink(missing_ok=True)
            raise

    def __init__(self, fd: int, name: str) -> None:
        super().__init__(fd, name)
        self.path = SHM_DIR / name
        self._to_free: collections.deque[tuple[int, int]] = collections.deque()

    def claim(self, index: int, generation: int, offset: int, length: int) -> memoryview:
        """Mark a referenced block held and return a read-only view that frees it when collected."""
        if not 0 <= index < MAX_BLOCKS:
            raise PayloadRefError("malformed_payload", "the reference names no block")
        with self.tlock:
            if not _try_lock(self.fd, _ALLOC_BYTE, _LOCK_WAIT_S):
                raise PayloadRefError(UNREACHABLE, "the inbox is locked by a process that does not let go")
            try:
                self._drain()
                e_offset, size, e_generation, state, _, _ = self.entry(index)
                if (e_generation, state) != (generation, _WRITING):
                    raise PayloadRefError(EXPIRED, "the payload's block was reclaimed before it was read")
                if e_offset != offset or length > size or offset + size > self.capacity:
                    raise PayloadRefError("malformed_payload", "the reference does not match its block")
                self.set_entry(index, offset, size, generation, _HELD, time.time())
            finally:
                _unlock(self.fd, _ALLOC_BYTE)
        block = np.frombuffer(self.mm, np.uint8, count=length, offset=offset)
        block.flags.writeable = False
        weakref.finalize(block, self._release, index, generation).atexit = False
        return block.data

    def _release(self, index: int, generation: int) -> None:
        """From the GC, on any thread: free now if the lock is free, else leave it to the holder."""
        self._to_free.append((index, generation))
        if not self.tlock.acquire(blocking=False):
            return
        try:
            if _try_lock(self.fd, _ALLOC_BYTE, 0.0):  # else the next claim frees it
                try:
                    self._drain()
                finally:
                    _unlock(self.fd, _ALLOC_BYTE)
        finally:
            self.tlock.release()

    def _drain(self) -> None:
        while self._to_free:
            index, generation = self._to_free.popleft()
            offset, size, e_generation, state, _, _ = self.entry(index)
            if e_generation == generation and state == _HELD:
                self.set_entry(index, offset, size, generation, _FREE, 0.0)

    def held_blocks(self) -> int:
        return sum(1 for i in range(MAX_BLOCKS) if self.entry(i)[3] == _HELD)


# -- the module's interface ------------------------------------------------------------------


class LocalPayloads:
    """Process-wide: the host key, our inbox (made on first use) and the peers' inboxes we write to."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.enabled = True
        self.inbox_bytes = DEFAULT_INBOX_BYTES
        self._host_key: str | None = None
        self._host_known = False
        self._inbox: _Inbox | None = None
        self._broken = False
        self._peers: collections.OrderedDict[str, _Mapped] = collections.OrderedDict()
        self._attachment: bytes | None = None

    def configure(self, *, enabled: bool, inbox_bytes: int) -> None:
        with self._lock:
            self.enabled = enabled
            self.inbox_bytes = inbox_bytes
            self._attachment = None

    @property
    def host_key(self) -> str | None:
        """This process's host key, or None when references are off or impossible here."""
        if not self.enabled or self._broken:
            return None
        if not self._host_known:
            self._host_key = _compute_host_key()
            self._host_known = True
        return self._host_key

    def attachment(self, *, ref: bool = False) -> bytes | None:
        """Our host key and inbox, for the peer (plus the mark that this payload is a reference)."""
        if self.host_key is None:
            return None
        base = self._attachment
        if base is None:
            inbox = self._open_inbox()
            if inbox is None:
                return None
            base = self._attachment = ATTACHMENT_PREFIX + f"host={self._host_key} inbox={inbox.name}".encode("ascii")
        return base + b" ref" if ref else base

    def _open_inbox(self) -> _Inbox | None:
        if self._inbox is not None or self.host_key is None:
            return self._inbox
        with self._lock:
            if self._inbox is None and not self._broken:
                try:
                    self._inbox = _Inbox.create(self.inbox_bytes)
                    atexit.register(self.close)
                except OSError as exc:
                    self._broken = True
                    log.warning("no payload inbox in %s (%s): large payloads go inline", SHM_DIR, exc)
            return self._inbox

    def put(self, peer: PeerInfo, message: Packed | bytes) -> bytes | None:
        """Write ``message`` into the peer's inbox and return the reference to send instead, or None
        (small, another host, no inbox, inbox full): then send the message itself."""
        nbytes = message.nbytes if isinstance(message, Packed) else len(message)
        if nbytes < MIN_REF_BYTES or peer.inbox is None or peer.host is None or peer.host != self.host_key:
            return None
        own = self._open_inbox()  # first: its creation sweeps orphans, which must not close a peer's fd
        target = own if own is not None and own.name == peer.inbox else self._peer(peer.inbox)
        if target is None:
            return None
        block = target.allocate(nbytes)
        if block is None:
            return None
        index, generation, offset = block
        end = offset + nbytes
        if end > target.reserved_to:  # give the block real pages first: a write to a full tmpfs
            try:                      # through a mapping is a SIGBUS (pages, once given, stay)
                os.posix_fallocate(target.fd, target.reserved_to, end - target.reserved_to)
            except OSError as exc:
                target.abandon(index, generation)
                log.warning("inbox %s has no room in %s (%s): sending inline", target.name, SHM_DIR, exc)
                return None
            target.reserved_to = max(target.reserved_to, end)
        view = target.view[offset:offset + nbytes]
        try:
            if isinstance(message, Packed):
                message.write_into(view)
            else:
                view[:] = message
        finally:
            view.release()
        return msgpack.packb([target.name, target.nonce, index, generation, offset, nbytes])

    def _peer(self, name: str) -> _Mapped | None:
        with self._lock:
            mapped = self._peers.get(name)
            if mapped is not None:
                self._peers.move_to_end(name)
                return mapped
        try:
            fd = os.open(SHM_DIR / name, os.O_RDWR)
        except OSError:
            return None
        try:
            mapped = _Mapped(fd, name)
        except (OSError, ValueError):
            os.close(fd)
            return None
        evicted: list[_Mapped] = []
        with self._lock:
            raced = self._peers.get(name)
            if raced is None:
                self._peers[name] = mapped
                while len(self._peers) > _MAX_PEER_INBOXES:
                    evicted.append(self._peers.popitem(last=False)[1])
        if raced is not None:  # another thread mapped it meanwhile
            evicted.append(mapped)
            mapped = raced
        for old in evicted:
            with old.tlock:  # closing a descriptor drops this process's record locks on the file:
                old.close()  # never while another thread is inside an allocation
        return mapped

    def take(self, ref: bytes, max_bytes: int) -> memoryview:
        """The payload a reference points at, in our inbox, as a read-only view (no copy)."""
        name, nonce, index, generation, offset, length = _parse_ref(ref)
        if length > max_bytes:
            raise PayloadRefError("payload_too_large", f"payload is {length} bytes; the limit is {max_bytes}")
        inbox = self._inbox
        if inbox is None or name != inbox.name or nonce != inbox.nonce:
            raise PayloadRefError(UNREACHABLE, "the reference is to another process's inbox")
        return inbox.claim(index, generation, offset, length)

    def close(self) -> None:
        """Remove our inbox (at exit) and unmap the peers'; later large payloads go inline."""
        with self._lock:
            inbox, self._inbox = self._inbox, None
            self._broken = True
            self._attachment = None
            peers = list(self._peers.values())
            self._peers.clear()
        for mapped in peers:
            with mapped.tlock:
                mapped.close()
        if inbox is not None:
            inbox.path.unlink(missing_ok=True)
            inbox.close()

    @property
    def inbox_name(self) -> str | None:
        return self._inbox.name if self._inbox is not None else None

    def holds(self, array: np.ndarray) -> bool:
        """Whether ``array``'s memory lies in our inbox (it came by reference)."""
        inbox = self._inbox
        if inbox is None:
            return False
        return bool(np.shares_memory(array, np.frombuffer(inbox.mm, np.uint8)))

    def held_blocks(self) -> int:
        """Blocks of our inbox still referenced by live arrays (for tests and diagnostics)."""
        return self._inbox.held_blocks() if self._inbox is not None else 0


def _parse_ref(ref: bytes) -> tuple[str, int, int, int, int, int]:
    try:
        value = msgpack.unpackb(ref) if len(ref) <= 256 else None
    except Exception:  # msgpack raises several types for junk
        value = None
    if (isinstance(value, list) and len(value) == 6 and isinstance(value[0], str)
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value[1:])):
        return value[0], value[1], value[2], value[3], value[4], value[5]
    raise PayloadRefError("malformed_payload", "the payload is marked as a reference but is not one")


local_payloads = LocalPayloads()


def _after_fork_in_child() -> None:
    """A forked child must not advertise (or, at exit, remove) its parent's inbox: it makes its own."""
    fresh = LocalPayloads()
    fresh.enabled, fresh.inbox_bytes = local_payloads.enabled, local_payloads.inbox_bytes
    local_payloads.__dict__.update(fresh.__dict__)  # same object: modules hold references to it


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)

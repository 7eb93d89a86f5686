"""Large payloads by reference between processes on one host (shared/local_payloads.py).

The receiving side is this test process; senders are real child processes, because the inbox's
locks are fcntl record locks, which only exclude other processes.
"""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import textwrap
import time

import msgpack
import numpy as np
import pytest

from agentvln.shared import local_payloads as lp
from agentvln.shared.arrays import array_from_wire
from agentvln.shared.codec import Encoding, decode, encode, encode_message
from agentvln.shared.local_payloads import (
    EXPIRED,
    MIN_REF_BYTES,
    UNREACHABLE,
    LocalPayloads,
    PayloadRefError,
    PeerInfo,
    parse_attachment,
)
from tests.support import REPO, wait_for

pytestmark = pytest.mark.skipif(not lp.SHM_DIR.is_dir(), reason="needs /dev/shm")

_SENDER = textwrap.dedent("""
    import sys
    import numpy as np
    from agentvln.shared.codec import Encoding, encode_message
    from agentvln.shared.local_payloads import LocalPayloads, parse_attachment
    peer = parse_attachment(sys.argv[1].encode())
    sender = LocalPayloads()
    refs = []
    for fill in sys.argv[2].split(","):
        value = {"fill": int(fill), "data": np.full(int(sys.argv[3]), int(fill), np.uint8)}
        ref = sender.put(peer, encode_message(value, Encoding.MSGPACK))
        refs.append(ref.hex() if ref is not None else "-")
    print(" ".join(refs))
""")


def send_from_child(receiver: LocalPayloads, fills: list[int], size: int = 3 * MIN_REF_BYTES,
                    attachment: bytes | None = None) -> list[bytes | None]:
    """Have a child process write one message per fill value into ``receiver``'s inbox."""
    att = attachment if attachment is not None else receiver.attachment()
    assert att is not None
    out = subprocess.run([sys.executable, "-c", _SENDER, att.decode(), ",".join(map(str, fills)), str(size)],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0, out.stderr
    return [None if r == "-" else bytes.fromhex(r) for r in out.stdout.split()]


def data_of(receiver: LocalPayloads, ref: bytes) -> np.ndarray:
    """The ``data`` array of a message that came by reference, as a handler would get it."""
    return array_from_wire(decode(receiver.take(ref, 1 << 30), Encoding.MSGPACK)["data"])


@pytest.fixture
def receiver() -> LocalPayloads:
    inbox = LocalPayloads()
    inbox.configure(enabled=True, inbox_bytes=8 * 1024 * 1024)
    yield inbox
    inbox.close()


def test_attachments_say_host_and_inbox_and_junk_means_inline(receiver: LocalPayloads) -> None:
    peer = parse_attachment(receiver.attachment(ref=True))
    assert peer.host == receiver.host_key and peer.inbox == receiver.inbox_name and peer.ref
    assert not parse_attachment(receiver.attachment()).ref
    for junk in (None, b"", b"hello", b"avln1 \xff\xfe", b"avln1 host=x inbox=../../etc/passwd",
                 b"avln1 " + b"host=x " * 60, b"avln1 ===", b"avln1 host"):
        info = parse_attachment(junk)
        assert info.inbox is None and not (info.ref and info.host)


def test_a_child_writes_into_our_inbox_and_the_block_lives_as_long_as_its_arrays(receiver: LocalPayloads) -> None:
    [ref] = send_from_child(receiver, [7])
    assert ref is not None and len(ref) < 100  # what travels through zenoh
    view = receiver.take(ref, max_bytes=1 << 30)
    value = decode(view, Encoding.MSGPACK)
    del view
    data = array_from_wire(value["data"])
    expected = np.full(3 * MIN_REF_BYTES, 7, np.uint8)
    assert value["fill"] == 7 and np.array_equal(data, expected)
    assert receiver.holds(data) and not data.flags.writeable  # no copy, and nobody writes through it
    assert receiver.held_blocks() == 1
    del value
    gc.collect()
    assert receiver.held_blocks() == 1  # the array alone still holds it
    del data
    gc.collect()
    assert receiver.held_blocks() == 0


def test_held_blocks_are_never_overwritten(receiver: LocalPayloads) -> None:
    refs = send_from_child(receiver, [1, 2])
    first = data_of(receiver, refs[0])
    second = data_of(receiver, refs[1])
    later = send_from_child(receiver, [3, 4, 5, 6])  # more traffic while both are held
    assert all(r is not None for r in later)
    assert (first == 1).all() and (second == 2).all()
    for ref, fill in zip(later, [3, 4, 5, 6], strict=True):
        assert (data_of(receiver, ref) == fill).all()


def test_a_full_inbox_makes_senders_send_inline_until_blocks_are_freed(receiver: LocalPayloads) -> None:
    size = 3 * 1024 * 1024  # 8 MiB inbox: two fit, the third does not
    refs = send_from_child(receiver, [1, 2, 3], size=size)
    assert refs[0] is not None and refs[1] is not None and refs[2] is None
    kept = [data_of(receiver, r) for r in refs[:2]]
    assert send_from_child(receiver, [4], size=size) == [None]
    del kept
    gc.collect()
    assert receiver.held_blocks() == 0
    [again] = send_from_child(receiver, [5], size=size)
    assert again is not None and (data_of(receiver, again) == 5).all()


def test_the_block_table_limit_also_falls_back(receiver: LocalPayloads) -> None:
    refs = send_from_child(receiver, list(range(lp.MAX_BLOCKS + 1)), size=MIN_REF_BYTES)
    assert all(r is not None for r in refs[:-1]) and refs[-1] is None


def test_unclaimed_blocks_are_reclaimed_after_the_lease(receiver: LocalPayloads, monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    [stale] = send_from_child(receiver, [1])
    monkeypatch.setattr(lp, "_LEASE_S", 0.0)  # every unclaimed block is now past its lease
    own_peer = parse_attachment(receiver.attachment())
    fresh = receiver.put(own_peer, encode_message({"data": np.full(3 * MIN_REF_BYTES, 9, np.uint8)},
                                                  Encoding.MSGPACK))
    assert fresh is not None
    with pytest.raises(PayloadRefError) as err:
        receiver.take(stale, 1 << 30)
    assert err.value.code == EXPIRED
    assert (data_of(receiver, fresh) == 9).all()


def test_bad_references_are_refused_with_a_code(receiver: LocalPayloads) -> None:
    [ref] = send_from_child(receiver, [1])
    name, nonce, index, generation, offset, length = msgpack.unpackb(ref)
    cases = {
        b"junk": "malformed_payload",
        msgpack.packb([name, nonce, index, generation, offset]): "malformed_payload",
        msgpack.packb(["agentvln-1-0123456789abcdef", nonce, index, generation, offset, length]): UNREACHABLE,
        msgpack.packb([name, nonce + 1, index, generation, offset, length]): UNREACHABLE,
        msgpack.packb([name, nonce, lp.MAX_BLOCKS, generation, offset, length]): "malformed_payload",
        msgpack.packb([name, nonce, index, generation + 1, offset, length]): EXPIRED,
        msgpack.packb([name, nonce, index, generation, offset + 64, length]): "malformed_payload",
        msgpack.packb([name, nonce, index, generation, offset, length * 10]): "malformed_payload",
    }
    for bad, code in cases.items():
        with pytest.raises(PayloadRefError) as err:
            receiver.take(bad, 1 << 30)
        assert err.value.code == code, bad
    with pytest.raises(PayloadRefError) as err:
        receiver.take(ref, max_bytes=1024)
    assert err.value.code == "payload_too_large"
    assert decode(receiver.take(ref, 1 << 30), Encoding.MSGPACK)["fill"] == 1  # still claimable after all that


def test_no_reference_to_another_host_a_small_message_or_when_off(receiver: LocalPayloads) -> None:
    big = encode_message({"data": np.zeros(2 * MIN_REF_BYTES, np.uint8)}, Encoding.MSGPACK)
    peer = parse_attachment(receiver.attachment())
    sender = LocalPayloads()
    try:
        assert sender.put(PeerInfo("another-host", peer.inbox), big) is None
        assert sender.put(PeerInfo(peer.host, None), big) is None
        assert sender.put(peer, encode_message({"n": 1}, Encoding.MSGPACK)) is None
        assert sender.put(PeerInfo(peer.host, "agentvln-1-0123456789abcdef"), big) is None  # no such inbox
        sender.configure(enabled=False, inbox_bytes=8 * 1024 * 1024)
        assert sender.attachment() is None and sender.put(peer, big) is None
    finally:
        sender.close()


def test_plain_bytes_and_json_go_by_reference_too(receiver: LocalPayloads) -> None:
    peer = parse_attachment(receiver.attachment())
    payload = encode({"text": "x" * (2 * MIN_REF_BYTES)}, Encoding.JSON)
    ref = receiver.put(peer, payload)  # our own inbox: what a service calling its own skill does
    assert ref is not None
    assert decode(receiver.take(ref, 1 << 30), Encoding.JSON)["text"] == "x" * (2 * MIN_REF_BYTES)


def test_inboxes_of_killed_processes_are_swept_live_ones_are_not(receiver: LocalPayloads) -> None:
    receiver.attachment()
    code = ("from agentvln.shared.local_payloads import LocalPayloads; import sys, time; p = LocalPayloads(); "
            "p.attachment(); print(p.inbox_name, flush=True); time.sleep(60)")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
             for _ in range(2)]
    try:
        names = [p.stdout.readline().strip() for p in procs]
        assert all((lp.SHM_DIR / n).exists() for n in names)
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(10)
        assert (lp.SHM_DIR / names[0]).exists()  # nobody cleaned up after it
        newcomer = LocalPayloads()
        newcomer.attachment()  # making its own inbox sweeps orphans
        newcomer.close()
        assert not (lp.SHM_DIR / names[0]).exists()
        assert (lp.SHM_DIR / names[1]).exists()
        assert (lp.SHM_DIR / receiver.inbox_name).exists()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)


def test_closing_removes_the_inbox_and_later_payloads_go_inline() -> None:
    inbox = LocalPayloads()
    att = inbox.attachment()
    name = inbox.inbox_name
    assert att is not None and (lp.SHM_DIR / name).exists()
    inbox.close()
    assert not (lp.SHM_DIR / name).exists()
    assert inbox.attachment() is None
    assert inbox.put(parse_attachment(att), b"x" * (2 * MIN_REF_BYTES)) is None


def test_a_process_exiting_normally_removes_its_inbox() -> None:
    code = "from agentvln.shared.local_payloads import local_payloads as p; p.attachment(); print(p.inbox_name)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    name = out.stdout.strip()
    assert name.startswith("agentvln-")
    wait_for(lambda: not (lp.SHM_DIR / name).exists(), 5, "the inbox to be removed")


def test_frees_from_other_threads_are_not_lost(receiver: LocalPayloads) -> None:
    import threading

    refs = send_from_child(receiver, list(range(8)))
    values: list[np.ndarray | None] = [data_of(receiver, r) for r in refs]
    assert receiver.held_blocks() == 8

    def drop(start: int) -> None:
        for i in range(start, 8, 2):
            values[i] = None

    threads = [threading.Thread(target=drop, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    gc.collect()
    deadline = time.monotonic() + 2
    while receiver.held_blocks() and time.monotonic() < deadline:
        receiver.take(send_from_child(receiver, [0])[0], 1 << 30)  # a claim drains deferred frees
        gc.collect()
    assert receiver.held_blocks() == 0
    assert os.path.exists(lp.SHM_DIR / receiver.inbox_name)


def test_a_peer_that_holds_the_inbox_lock_and_stops_does_not_hang_anyone(receiver: LocalPayloads) -> None:
    [ref] = send_from_child(receiver, [1])
    code = textwrap.dedent("""
        import fcntl, os, sys, time
        fd = os.open(sys.argv[1], os.O_RDWR)
        fcntl.lockf(fd, fcntl.LOCK_EX, 1, 1)  # the allocation lock, as a peer stopped mid-allocation holds it
        print("locked", flush=True)
        time.sleep(60)
    """)
    holder = subprocess.Popen([sys.executable, "-c", code, str(lp.SHM_DIR / receiver.inbox_name)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        started = time.monotonic()
        with pytest.raises(PayloadRefError) as err:
            receiver.take(ref, 1 << 30)
        assert err.value.code == UNREACHABLE  # the caller then resends inline
        peer = parse_attachment(receiver.attachment())
        assert receiver.put(peer, b"x" * (2 * MIN_REF_BYTES)) is None  # senders go inline
        assert time.monotonic() - started < 1.0
    finally:
        holder.kill()
        holder.wait(10)
    assert data_of(receiver, ref).sum() == 3 * MIN_REF_BYTES  # once it is gone, the block is there


def test_a_forked_child_makes_its_own_inbox_and_leaves_the_parents_alone() -> None:
    from agentvln.shared.local_payloads import local_payloads

    local_payloads.attachment()
    parent_inbox = local_payloads.inbox_name
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report its inbox, then exit through the normal atexit path
        try:
            local_payloads.attachment()
            os.write(write, (local_payloads.inbox_name or "-").encode())
        finally:
            local_payloads.close()
            os._exit(0)
    os.close(write)
    child_inbox = os.read(read, 200).decode()
    os.close(read)
    os.waitpid(pid, 0)
    assert child_inbox.startswith("agentvln-") and child_inbox != parent_inbox
    assert (lp.SHM_DIR / parent_inbox).exists()
    assert not (lp.SHM_DIR / child_inbox).exists()


def test_a_sender_writing_to_more_inboxes_than_it_keeps_mapped_remaps_them() -> None:
    receivers = [LocalPayloads() for _ in range(lp._MAX_PEER_INBOXES + 2)]
    sender = LocalPayloads()
    try:
        for rounds in range(2):  # the second round writes to inboxes evicted in the first
            for k, receiver in enumerate(receivers):
                message = encode_message({"data": np.full(2 * MIN_REF_BYTES, k, np.uint8)}, Encoding.MSGPACK)
                ref = sender.put(parse_attachment(receiver.attachment()), message)
                assert ref is not None, (rounds, k)
                assert (data_of(receiver, ref) == k).all()
        assert len(sender._peers) == lp._MAX_PEER_INBOXES
    finally:
        sender.close()
        for receiver in receivers:
            receiver.close()

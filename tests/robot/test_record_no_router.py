"""`agentvln record` before a router is there: Ctrl-C / SIGTERM and --duration still end it, promptly."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest

from tests.support import AGENTVLN, Proc, free_port, stop_while_waiting_for_router

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="watches /proc for zenoh's threads")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_record_with_no_router_stops_on_a_signal(sig: int, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    recorder = Proc([AGENTVLN, "record", str(out), "--connect", f"tcp/127.0.0.1:{free_port()}"],
                    log=tmp_path / "record.log")  # nothing listens there
    code, took, output = stop_while_waiting_for_router(recorder, sig, "the recorder to wait for its router")
    assert code == 0, output
    assert took < 3.0, f"took {took:.1f} s to stop"
    assert "stopped before a Zenoh router answered at tcp/127.0.0.1:" in output and "not written" in output, output
    assert "Traceback" not in output, output
    assert not out.exists()


def test_record_with_no_router_ends_after_its_duration(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    recorder = Proc([AGENTVLN, "record", str(out), "--duration", "1", "--connect", f"tcp/127.0.0.1:{free_port()}"],
                    log=tmp_path / "record.log")
    started = time.monotonic()
    try:
        code = recorder.popen.wait(20)
    finally:
        recorder.stop()
    output = recorder.output()
    assert code == 1, output
    assert time.monotonic() - started < 10, "the duration counts from the start"
    assert "no Zenoh router answered at tcp/127.0.0.1:" in output and "within 1 s" in output, output
    assert "Traceback" not in output, output
    assert not out.exists()

"""A TCP relay that delays each direction of every connection: the latency half of an emulated link.

The kernels these tests run on have ``tbf`` and ``htb`` (bandwidth) but no ``netem``, so delay and
jitter come from here: each chunk read on one side is written to the other side ``delay`` (plus a
uniform ``jitter``) after it arrived, never before an earlier chunk (TCP order is kept). A bounded
queue per direction keeps back-pressure: a stalled side stalls its sender, as a full link would.

    python -m tests.link_relay --listen 10.203.1.1:7448 --to 127.0.0.1:7447 --delay-ms 5

It prints ``listening HOST:PORT`` once it accepts connections (readiness for whoever started it)
and runs until SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import random
import signal
import sys
import time

from pydantic import BaseModel, Field

CHUNK_BYTES = 64 * 1024
QUEUE_CHUNKS = 256


class RelaySettings(BaseModel):
    """One relay: where it listens, where it forwards to, and the one-way delay it adds."""

    listen_host: str
    listen_port: int = Field(ge=1, le=65535)
    to_host: str
    to_port: int = Field(ge=1, le=65535)
    delay_s: float = Field(default=0.0, ge=0.0, le=10.0)
    jitter_s: float = Field(default=0.0, ge=0.0, le=10.0)


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host.strip("[]"), int(port)


class Delay:
    """When each chunk of one direction may go: arrival + delay +- jitter, never before the previous one."""

    def __init__(self, delay_s: float, jitter_s: float, rng: random.Random | None = None) -> None:
        self.delay_s, self.jitter_s = delay_s, jitter_s
        self.rng = rng or random.Random()
        self._last = 0.0

    def due(self, arrived: float) -> float:
        offset = self.delay_s + (self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0)
        self._last = max(arrived + max(offset, 0.0), self._last)
        return self._last


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: Delay) -> None:
    """Copy one direction through a queue of (due time, chunk); an empty chunk is the end of stream."""
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(QUEUE_CHUNKS)

    async def read() -> None:
        try:
            while chunk := await reader.read(CHUNK_BYTES):
                await queue.put((delay.due(time.monotonic()), chunk))
        except (ConnectionError, OSError):
            pass
        await queue.put((delay.due(time.monotonic()), b""))

    async def write() -> None:
        while True:
            due, chunk = await queue.get()
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            if not chunk:
                break
            writer.write(chunk)
            await writer.drain()

    reading = asyncio.create_task(read())
    try:
        await write()
    except (ConnectionError, OSError):
        pass
    finally:
        reading.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await reading
        with contextlib.suppress(OSError, RuntimeError):
            writer.close()


async def _connection(settings: RelaySettings, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
    try:
        up_r, up_w = await asyncio.open_connection(settings.to_host, settings.to_port)
    except OSError:
        down_w.close()
        return
    await asyncio.gather(_pump(down_r, up_w, Delay(settings.delay_s, settings.jitter_s)),
                         _pump(up_r, down_w, Delay(settings.delay_s, settings.jitter_s)))


async def serve(settings: RelaySettings, stop: asyncio.Event) -> None:
    """Relay until ``stop`` is set."""
    server = await asyncio.start_server(lambda r, w: _connection(settings, r, w), settings.listen_host,
                                        settings.listen_port, reuse_address=True)
    print(f"listening {settings.listen_host}:{settings.listen_port}", flush=True)
    async with server:
        await stop.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--listen", required=True, help="HOST:PORT to accept connections on")
    parser.add_argument("--to", required=True, help="HOST:PORT each connection is relayed to")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added to each direction")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="uniform +- jitter on that delay")
    args = parser.parse_args(argv)
    (lh, lp), (th, tp) = _address(args.listen), _address(args.to)
    settings = RelaySettings(listen_host=lh, listen_port=lp, to_host=th, to_port=tp,
                             delay_s=args.delay_ms / 1000, jitter_s=args.jitter_ms / 1000)

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await serve(settings, stop)

    asyncio.run(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The delaying relay of the multi-host tests (tests/link_relay.py), on loopback: no root needed."""

from __future__ import annotations

import asyncio
import random
import time

from tests.link_relay import Delay, RelaySettings, serve
from tests.support import free_port


def test_jitter_never_reorders() -> None:
    delay = Delay(0.005, 0.004, random.Random(7))
    dues = [delay.due(t * 0.0001) for t in range(2000)]  # chunks 0.1 ms apart, jitter +-4 ms
    assert dues == sorted(dues)
    assert all(due >= t * 0.0001 + 0.001 - 1e-9 for t, due in enumerate(dues))  # never under delay - jitter


async def _echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    while data := await reader.read(65536):
        writer.write(data)
        await writer.drain()
    writer.close()


async def _round_trips(delay_ms: float, jitter_ms: float) -> tuple[list[float], bytes, bytes]:
    echo_port, relay_port = free_port(), free_port()
    echo = await asyncio.start_server(_echo, "127.0.0.1", echo_port)
    stop = asyncio.Event()
    relay = asyncio.create_task(serve(RelaySettings(listen_host="127.0.0.1", listen_port=relay_port,
                                                    to_host="127.0.0.1", to_port=echo_port,
                                                    delay_s=delay_ms / 1000, jitter_s=jitter_ms / 1000), stop))
    try:
        for _ in range(200):  # until the relay listens
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", relay_port)
                break
            except OSError:
                await asyncio.sleep(0.02)
        took = []
        for i in range(10):
            start = time.perf_counter()
            writer.write(b"%d\n" % i)
            await writer.drain()
            await reader.readline()
            took.append(time.perf_counter() - start)
        # a burst of small writes comes back whole and in order, whatever the jitter
        sent = b"".join(b"%05d" % i for i in range(3000))
        for i in range(0, len(sent), 50):
            writer.write(sent[i:i + 50])
        await writer.drain()
        got = await reader.readexactly(len(sent))
        writer.close()
        return took, sent, got
    finally:
        stop.set()
        await relay
        echo.close()


def test_the_relay_adds_its_delay_each_way_and_keeps_the_order() -> None:
    took, sent, got = asyncio.run(_round_trips(delay_ms=20, jitter_ms=10))
    assert min(took) >= 2 * 0.010 - 0.001, took  # two crossings of the relay, each at least delay - jitter
    assert sorted(took)[len(took) // 2] >= 0.035, took  # the median pays about 2 x 20 ms
    assert got == sent

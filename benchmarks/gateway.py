"""The gateway's latencies and throughput, each against a baseline measured in the same run.

    .venv/bin/python benchmarks/gateway.py [--estops 40] [--seconds 5]

Starts a router, sim, perception, planner, brain (replay backend) and gateway as processes.
1. E-stop: from sending `POST /v1/estop` to the body's state sample reporting the e-stop
   (target p50 <= 100 ms); baseline: the same e-stop put straight on Zenoh by this process.
2. Event latency: brain publish (the event's stamp) to arrival at an SSE client of the gateway
   (target p50 <= 20 ms); baseline: a Zenoh subscriber in this process receiving the same events.
3. Throughput of `GET /v1/tasks/{id}` with 16 concurrent clients; baseline `GET /healthz`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.shared.config import ZenohSettings  # noqa: E402
from agentvln.shared.contracts.brain import TaskEvent  # noqa: E402
from agentvln.shared.messages import BodyState, estop_payload  # noqa: E402
from agentvln.shared.zenoh_session import open_session  # noqa: E402

BIN = Path(sys.executable).parent / "agentvln"
TOKEN = "bench-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TURN = "<action> TURN_LEFT"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([str(BIN), *args], env={**os.environ, **env}, stdout=log.open("wb"),
                            stderr=subprocess.STDOUT)


def wait_ready(url: str, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise SystemExit("the stack did not become ready")


class BodyWatch:
    """Wakes a waiter when a body-state sample with the wanted e-stop flag arrives."""

    def __init__(self) -> None:
        self.want: bool | None = None
        self.seen = threading.Event()
        self.at = 0.0

    def __call__(self, sample) -> None:  # noqa: ANN001 - zenoh.Sample
        state = BodyState.model_validate_json(sample.payload.to_bytes())
        if self.want is not None and state.estop == self.want and not self.seen.is_set():
            self.at = time.perf_counter()
            self.seen.set()

    def arm(self, want: bool) -> None:
        self.want = want
        self.seen.clear()


def estop_latency(http: httpx.Client, session, keys, n: int) -> tuple[list[float], list[float]]:  # noqa: ANN001
    watch = BodyWatch()
    sub = session.declare_subscriber(keys.body_state, watch)
    time.sleep(0.3)
    via_gateway, direct = [], []
    try:
        for i in range(n):
            for mode in ("gateway", "direct"):
                watch.arm(True)
                t0 = time.perf_counter()
                if mode == "gateway":
                    assert http.post("/v1/estop", json={"reason": "bench"}, headers=AUTH).status_code == 200
                else:
                    session.put(keys.estop, estop_payload(True), encoding="application/json")
                if not watch.seen.wait(5):
                    raise SystemExit(f"the body did not report the e-stop ({mode}, round {i})")
                (via_gateway if mode == "gateway" else direct).append(watch.at - t0)
                watch.arm(False)
                http.delete("/v1/estop", headers=AUTH)
                watch.seen.wait(5)
                time.sleep(0.05)
    finally:
        sub.undeclare()
    return via_gateway, direct


def event_latency(http: httpx.Client, session, keys, decisions: int) -> tuple[list[float], list[float]]:  # noqa: ANN001
    direct: list[float] = []

    def on_event(sample) -> None:  # noqa: ANN001
        direct.append(time.time() - TaskEvent.model_validate_json(sample.payload.to_bytes()).stamp)

    sub = session.declare_subscriber(keys.all_task_events, on_event)
    time.sleep(0.3)
    task = http.post("/v1/tasks", json={"instruction": "turn", "options": {"replay": [TURN] * decisions}},
                     headers=AUTH).json()
    via_sse: list[float] = []
    with http.stream("GET", f"/v1/tasks/{task['task_id']}/events", timeout=httpx.Timeout(10, read=120)) as reply:
        for line in reply.iter_lines():
            if line.startswith("data:"):
                event = json.loads(line[5:])
                via_sse.append(time.time() - event["stamp"])
    time.sleep(0.3)
    sub.undeclare()
    return via_sse[1:], direct[1:]  # the first event races the subscription


async def throughput(url: str, path: str, seconds: float, concurrency: int = 16) -> float:
    done = 0
    deadline = time.monotonic() + seconds
    async with httpx.AsyncClient(base_url=url, timeout=10) as client:
        async def worker() -> None:
            nonlocal done
            while time.monotonic() < deadline:
                reply = await client.get(path)
                assert reply.status_code == 200, reply.text
                done += 1

        await asyncio.gather(*(worker() for _ in range(concurrency)))
    return done / seconds


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--estops", type=int, default=40)
    parser.add_argument("--decisions", type=int, default=60)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="agentvln-bench-gateway-"))
    router_port, http_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    env = {"AGENTVLN_ZENOH_CONNECT": endpoint, "AGENTVLN_ROBOT": "bench", "AGENTVLN_BRAIN_BACKEND": "replay",
           "AGENTVLN_PLANNER_BODY_MODE": "discrete", "AGENTVLN_GATEWAY_PORT": str(http_port),
           "AGENTVLN_GATEWAY_TOKEN": TOKEN, "AGENTVLN_GATEWAY_DATA_DIR": str(tmp / "data")}
    procs = [start(["router", "--listen", endpoint], env, tmp / "router.log")]
    time.sleep(0.5)
    procs += [start(["serve", name], env, tmp / f"{name}.log")
              for name in ("sim", "perception", "planner", "brain", "gateway")]
    url = f"http://127.0.0.1:{http_port}"
    settings = ZenohSettings(zenoh_connect=[endpoint], robot="bench", zenoh_connect_retry=False)
    session = open_session(settings)
    try:
        wait_ready(url)
        with httpx.Client(base_url=url, timeout=10) as http:
            gw, direct = estop_latency(http, session, settings.keys, args.estops)
            sse, sub = event_latency(http, session, settings.keys, args.decisions)
            task_id = http.get("/v1/tasks", params={"limit": 1}).json()["data"][0]["task_id"]
        record_rps = asyncio.run(throughput(url, f"/v1/tasks/{task_id}", args.seconds))
        health_rps = asyncio.run(throughput(url, "/healthz", args.seconds))
    finally:
        session.close()
        for proc in reversed(procs):
            proc.terminate()
            proc.wait(15)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}")
    print(f"e-stop POST -> body state    p50 {pct(gw, 50):6.1f} ms  p95 {pct(gw, 95):6.1f} ms  "
          f"(zenoh put -> body state p50 {pct(direct, 50):.1f} ms; x{np.median(gw) / np.median(direct):.1f})  "
          f"target p50 <= 100 ms")
    print(f"event brain -> SSE client    p50 {pct(sse, 50):6.1f} ms  p95 {pct(sse, 95):6.1f} ms  "
          f"(zenoh subscriber p50 {pct(sub, 50):.1f} ms; +{pct(sse, 50) - pct(sub, 50):.1f} ms)  "
          f"target p50 <= 20 ms   [{len(sse)} events]")
    print(f"GET /v1/tasks/{{id}}          {record_rps:7.0f} req/s  (GET /healthz {health_rps:.0f} req/s; "
          f"x{record_rps / health_rps:.2f}), 16 concurrent clients")


if __name__ == "__main__":
    main()

"""Times the e-stop from the network, in a process of its own (tests/integration/test_skill_fuzz.py).

Engages the e-stop on its topic (JSON ``{"engaged": true}``), takes the arrival of the first
``body/state`` showing ``estop: true`` as its latency, releases through the gateway (the e-stop's
authority: ``DELETE /v1/estop``) and waits for the body to show the release; again until SIGINT,
then prints one JSON line ``{"latencies": [s, ...], "failures": [...]}``.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from pathlib import Path

import httpx
import zenoh

from agentvln.shared.config import ZenohSettings
from agentvln.shared.zenoh_session import open_session

PACE_S = 0.3  # engaged, then released, for this long: the motion fuzz meets both


class Timer:
    def __init__(self, session: zenoh.Session, robot_settings: ZenohSettings, gateway: str, token: str) -> None:
        self.session = session
        self.keys = robot_settings.keys
        self.gateway = gateway
        self.auth = {"Authorization": f"Bearer {token}"}
        self.latencies: list[float] = []
        self.failures: list[str] = []
        self.stop = threading.Event()
        self._changed = threading.Condition()
        self._states: list[tuple[float, bool]] = []

    def _on_state(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()  # first: the arrival, before parsing
        engaged = bool(json.loads(sample.payload.to_bytes()).get("estop"))
        with self._changed:
            self._states.append((now, engaged))
            self._changed.notify_all()

    def _wait_state(self, engaged: bool, after: float, timeout: float) -> float | None:
        """Arrival of the first body state at or after ``after`` showing ``engaged``; None: none came."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                hit = next((t for t, e in self._states if t >= after and e is engaged), None)
                if hit is not None or time.monotonic() >= deadline:
                    return hit
                self._changed.wait(deadline - time.monotonic())

    def run(self) -> None:
        sub = self.session.declare_subscriber(self.keys.body_state, self._on_state)
        try:
            with httpx.Client(base_url=self.gateway, timeout=10) as http:
                while not self.stop.is_set():
                    sent = time.monotonic()
                    self.session.put(self.keys.estop, json.dumps({"engaged": True}),
                                     encoding=zenoh.Encoding.APPLICATION_JSON)
                    seen = self._wait_state(True, sent, 5)
                    if seen is None:
                        self.failures.append("the body never showed the engage within 5 s")
                    else:
                        self.latencies.append(seen - sent)
                    if self.stop.wait(PACE_S):
                        break
                    asked = time.monotonic()
                    if http.delete("/v1/estop", headers=self.auth).status_code != 200:
                        self.failures.append("the gateway refused the release")
                    if self._wait_state(False, asked, 10) is None:
                        self.failures.append("the body never showed the release within 10 s")
                    with self._changed:
                        self._states.clear()
                    self.stop.wait(PACE_S)
                http.delete("/v1/estop", headers=self.auth)
        finally:
            sub.undeclare()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--gateway", required=True)
    parser.add_argument("--token", required=True)
    parser.add_argument("--ready", type=Path, required=True, help="a file created once the timer runs")
    args = parser.parse_args()
    zs = ZenohSettings(zenoh_connect=[args.connect], robot=args.robot, zenoh_connect_retry=False)
    session = open_session(zs)
    timer = Timer(session, zs, args.gateway, args.token)
    signal.signal(signal.SIGINT, lambda *_: timer.stop.set())
    thread = threading.Thread(target=timer.run, daemon=True)
    thread.start()
    args.ready.touch()
    while thread.is_alive():
        thread.join(0.2)
    session.close()
    print(json.dumps({"latencies": timer.latencies, "failures": timer.failures}), flush=True)


if __name__ == "__main__":
    main()

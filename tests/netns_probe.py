"""What a multi-host test asks from inside a namespace (the test itself runs outside every one).

    python -m tests.netns_probe live  --service sim --count 6       # wait until its skills are live
    python -m tests.netns_probe watch                               # body/state as JSON lines
    python -m tests.netns_probe task  --gateway URL --token T "go to the sofa"
    python -m tests.netns_probe rtt   --skill sim/observe -n 20   # call times across the link
    python -m tests.netns_probe answers --skill planner/navigate      # until it answers a describe
    python -m tests.netns_probe observe --request '{"rgb": "jpeg"}' -n 20  # observe + decode times, bytes

The Zenoh connection comes from the environment (``AGENTVLN_ZENOH_CONNECT``, ``AGENTVLN_ROBOT``)
as for every service. Times are ``time.monotonic()``, which every namespace shares with the test.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import httpx
import zenoh

from agentvln.shared.config import ZenohSettings
from agentvln.shared.messages import BodyState
from agentvln.shared.zenoh_session import open_session

TERMINAL = ("succeeded", "failed", "cancelled")


def _emit(**fields: object) -> None:
    print(json.dumps(fields), flush=True)


def live(service: str, count: int, timeout: float) -> int:
    """Exit 0 once ``count`` skills of ``service`` hold liveliness tokens (seen from this host's router)."""
    settings = ZenohSettings()
    with open_session(settings) as session:
        deadline = time.monotonic() + timeout
        found = 0
        while time.monotonic() < deadline:
            replies = session.liveliness().get(f"{settings.keys.prefix}/alive/{service}/**", timeout=1.0)
            found = sum(1 for r in replies if r.ok is not None)
            if found >= count:
                _emit(service=service, live=found)
                return 0
            time.sleep(0.2)
    _emit(service=service, live=found, error=f"fewer than {count} skills live after {timeout} s")
    return 1


def watch() -> int:
    """Print every body state (t, v, omega, seq) until SIGTERM; ``{"ready": ...}`` once subscribed."""
    settings = ZenohSettings()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def on_sample(sample: zenoh.Sample) -> None:
        state = BodyState.model_validate_json(sample.payload.to_bytes())
        _emit(t=time.monotonic(), v=state.v, omega=state.omega, seq=state.seq, estop=state.estop)

    with open_session(settings) as session:
        sub = session.declare_subscriber(settings.keys.body_state, on_sample)
        _emit(ready=time.monotonic())
        stop.wait()
        sub.undeclare()
    return 0


def rtt(skill: str, n: int, describe: bool) -> int:
    """Call ``skill`` (an empty request; ``describe``: ask for its description) ``n`` times after one
    warm-up: median, min and max."""
    import asyncio
    import statistics

    from agentvln.shared.skills import SkillClient

    settings = ZenohSettings()

    async def calls(session: zenoh.Session) -> list[float]:
        client = SkillClient(session, settings.keys)

        async def one() -> None:
            if describe:  # the skill's self-description: a tiny reply, no side effect
                await client.describe(skill, timeout=30)
            else:
                await client.call(skill, {}, timeout=30)

        await one()
        took = []
        for _ in range(n):
            start = time.perf_counter()
            await one()
            took.append(time.perf_counter() - start)
        return took

    with open_session(settings) as session:
        took = asyncio.run(calls(session))
    _emit(skill=skill, n=n, median_ms=statistics.median(took) * 1000, min_ms=min(took) * 1000,
          max_ms=max(took) * 1000)
    return 0


def observe(skill: str, request: str, n: int) -> int:
    """Call ``skill`` (an ``observe``) with ``request`` ``n`` times after one warm-up, each reply decoded
    into arrays as the brain does: p50 / p95 of call and decode together, the decode alone, reply bytes."""
    import asyncio
    import statistics

    from agentvln.shared.codec import Encoding, encode
    from agentvln.shared.contracts.body import Observation, ObserveRequest
    from agentvln.shared.skills import SkillClient

    settings = ZenohSettings()
    asked = ObserveRequest.model_validate_json(request)

    async def calls(session: zenoh.Session) -> tuple[list[float], list[float], int]:
        client = SkillClient(session, settings.keys)
        size = len(encode(await client.call(skill, asked, output=Observation, timeout=30), Encoding.MSGPACK))
        took, decode = [], []
        for _ in range(n):
            start = time.perf_counter()
            reply = await client.call(skill, asked, output=Observation, timeout=30)
            mid = time.perf_counter()
            reply.decoded()
            end = time.perf_counter()
            took.append(end - start)
            decode.append(end - mid)
        return took, decode, size

    with open_session(settings) as session:
        took, decode, size = asyncio.run(calls(session))
    ms = sorted(t * 1000 for t in took)
    _emit(skill=skill, request=json.loads(request), n=n, p50_ms=round(statistics.median(ms), 2),
          p95_ms=round(ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))], 2),
          decode_p50_ms=round(statistics.median(decode) * 1000, 2), reply_bytes=size)
    return 0


def answers(skills: list[str], timeout: float) -> int:
    """Exit 0 once every one of ``skills`` answers a describe query from here (routed through the routers)."""
    import asyncio

    from agentvln.shared.skills import SkillCallError, SkillClient, SkillError

    settings = ZenohSettings()

    async def ask(session: zenoh.Session) -> list[str]:
        client = SkillClient(session, settings.keys)
        deadline, waiting = time.monotonic() + timeout, list(skills)
        while waiting and time.monotonic() < deadline:
            for skill in list(waiting):
                try:
                    await client.describe(skill, timeout=2.0)
                    waiting.remove(skill)
                except (SkillCallError, SkillError):  # not there yet, or not answering yet
                    pass
            if waiting:
                await asyncio.sleep(0.2)
        return waiting

    with open_session(settings) as session:
        silent = asyncio.run(ask(session))
    _emit(answered=[s for s in skills if s not in silent], silent=silent)
    return 1 if silent else 0


def reset(episode: str) -> None:
    """Put the body at the start of ``episode`` (what ``agentvln navigate --episode`` does first)."""
    import asyncio

    from agentvln.shared.skills import SkillClient

    settings = ZenohSettings()

    async def call(session: zenoh.Session) -> None:
        await SkillClient(session, settings.keys).call("sim/reset", {"episode_id": episode}, timeout=60)

    with open_session(settings) as session:
        asyncio.run(call(session))


def task(gateway: str, token: str, instruction: str, timeout: float, episode: str | None,
         backend: str | None = None) -> int:
    """Submit through the gateway and follow it to its end: prints the task as the gateway ends it."""
    if episode is not None:
        reset(episode)
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=gateway, headers=headers, timeout=15) as http:
        body: dict = {"instruction": instruction, **({"options": {"backend": backend}} if backend else {})}
        reply = http.post("/v1/tasks", json=body)
        if reply.status_code != 202:
            _emit(error=f"refused {reply.status_code}: {reply.text[:300]}")
            return 1
        submitted = time.monotonic()
        task_id = reply.json()["task_id"]
        _emit(submitted=submitted, task_id=task_id)
        deadline = submitted + timeout
        while time.monotonic() < deadline:
            found = http.get(f"/v1/tasks/{task_id}").json()
            if found["state"] in TERMINAL:
                _emit(ended=time.monotonic(), task=found)
                return 0
            time.sleep(0.2)
    _emit(error=f"task {task_id} did not end in {timeout} s")
    return 1


def ready(gateway: str, timeout: float) -> int:
    """Exit 0 once the gateway's /readyz is 200."""
    deadline = time.monotonic() + timeout
    last = ""
    while time.monotonic() < deadline:
        try:
            reply = httpx.get(f"{gateway}/readyz", timeout=2)
            if reply.status_code == 200:
                return 0
            last = reply.text[:300]
        except httpx.HTTPError as exc:
            last = str(exc)
        time.sleep(0.2)
    _emit(error=f"gateway not ready after {timeout} s: {last}")
    return 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("live")
    p.add_argument("--service", required=True)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--timeout", type=float, default=60.0)
    sub.add_parser("watch")
    p = sub.add_parser("task")
    p.add_argument("--gateway", required=True)
    p.add_argument("--token", required=True)
    p.add_argument("--timeout", type=float, default=180.0)
    p.add_argument("--episode", help="reset the simulator to this episode first")
    p.add_argument("--backend", help="the task's brain backend (options.backend); default: the brain's")
    p.add_argument("instruction")
    p = sub.add_parser("rtt")
    p.add_argument("--skill", required=True)
    p.add_argument("-n", type=int, default=20)
    p.add_argument("--describe", action="store_true")
    p = sub.add_parser("observe")
    p.add_argument("--skill", default="sim/observe")
    p.add_argument("--request", default="{}", help="the ObserveRequest, JSON")
    p.add_argument("-n", type=int, default=20)
    p = sub.add_parser("answers")
    p.add_argument("--skill", action="append", required=True)
    p.add_argument("--timeout", type=float, default=60.0)
    p = sub.add_parser("ready")
    p.add_argument("--gateway", required=True)
    p.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    if args.what == "live":
        return live(args.service, args.count, args.timeout)
    if args.what == "watch":
        return watch()
    if args.what == "task":
        return task(args.gateway, args.token, args.instruction, args.timeout, args.episode, args.backend)
    if args.what == "answers":
        return answers(args.skill, args.timeout)
    if args.what == "rtt":
        return rtt(args.skill, args.n, args.describe)
    if args.what == "observe":
        return observe(args.skill, args.request, args.n)
    return ready(args.gateway, args.timeout)


if __name__ == "__main__":
    sys.exit(main())

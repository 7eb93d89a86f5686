"""The oracle brain over the whole stack on val_unseen episodes: success rate, SPL, brain overhead.

    .venv/bin/python benchmarks/brain_oracle.py [--episodes 50]

Starts a router, the simulator, perception, the planner and the brain (oracle backend) as processes,
runs each episode as a task, and reads success from the simulator's ground truth (stopped within
3 m geodesic). Brain overhead per decision is the time the brain spends outside skill calls and the
policy (decoding frames, building prompts, parsing, bookkeeping), from its decision events.
Targets (issue #6): oracle SR >= 90 %; overhead <= 10 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.progress import Progress

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.sim.episodes import generate_split, save_episodes  # noqa: E402
from agentvln.shared.config import ZenohSettings  # noqa: E402
from agentvln.shared.contracts.brain import DecisionRecord  # noqa: E402
from agentvln.shared.contracts.brain import TaskEvent  # noqa: E402
from agentvln.shared.skills import SkillClient  # noqa: E402
from agentvln.shared.zenoh_session import open_session  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def run(endpoint: str, episodes: list) -> tuple[list[dict], list[float]]:
    settings = ZenohSettings(zenoh_connect=[endpoint], robot="bench")  # retries until the router listens
    session = open_session(settings)
    client = SkillClient(session, settings.keys)
    overhead: list[float] = []

    def on_event(sample) -> None:  # noqa: ANN001
        event = TaskEvent.model_validate_json(sample.payload.to_bytes())
        if isinstance(event.data, DecisionRecord) and (latency := event.data.latency):
            overhead.append(latency.brain_s)

    sub = session.declare_subscriber(settings.keys.all_task_events, on_event)
    needed = {"sim/reset", "sim/truth", "perception/perceive", "planner/navigate", "brain/submit", "brain/get"}
    deadline = time.monotonic() + 180
    while not needed <= {ref.qualified_name for ref in await client.list_skills(timeout=1.0)}:
        if time.monotonic() > deadline:  # readiness, not a fixed wait: a loaded machine starts slowly
            raise SystemExit("the services did not come up within 180 s")
        await asyncio.sleep(0.5)
    records = []
    try:
        with Progress() as progress:
            bar = progress.add_task("episodes", total=len(episodes))
            for ep in episodes:
                await client.call("sim/reset", {"episode_id": ep.episode_id}, timeout=30)
                task = await client.call("brain/submit", {"instruction": ep.instruction.instruction_text,
                                                          "episode_id": str(ep.episode_id)}, timeout=10)
                while True:
                    state = await client.call("brain/get", {"task_id": task["task_id"]}, timeout=10)
                    if state["state"] not in ("queued", "running"):
                        break
                    await asyncio.sleep(0.2)
                truth = await client.call("sim/truth", {}, timeout=30)
                stopped = state["reason"] == "stop"
                success = bool(stopped and truth["within_success"])
                shortest = ep.info["geodesic_distance"]
                spl = success * shortest / max(shortest, truth["path_length"])
                records.append({"episode": ep.episode_id, "success": success, "spl": spl, "steps": state["steps"],
                                "decisions": state["decisions"], "reason": state["reason"],
                                "final_geodesic": truth["geodesic_to_goal"]})
                progress.update(bar, advance=1, description=f"SR {np.mean([r['success'] for r in records]):.2f}")
    finally:
        sub.undeclare()
        session.close()
    return records, overhead


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--backend", default="oracle", help="oracle | rules")
    args = parser.parse_args()
    per_scene = 5
    scenes = (args.episodes + per_scene - 1) // per_scene
    episodes = [e for _, eps in generate_split("val_unseen", scenes, per_scene) for e in eps][:args.episodes]
    workdir = Path(tempfile.mkdtemp(prefix="agentvln-bench-"))
    path = workdir / "val_unseen.json.gz"
    save_episodes(path, episodes)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    agentvln = str(Path(sys.executable).parent / "agentvln")
    env = {**os.environ, "AGENTVLN_ESTOP_AUTHORITY": "none",  # no gateway here: the services run standalone
           "AGENTVLN_ZENOH_CONNECT": endpoint, "AGENTVLN_ROBOT": "bench", "AGENTVLN_LOG_LEVEL": "WARNING",
           "AGENTVLN_SIM_EPISODES_FILE": str(path), "AGENTVLN_BRAIN_BACKEND": args.backend}
    procs = [subprocess.Popen([agentvln, "router", "--listen", endpoint], env=env)]
    time.sleep(1.0)
    procs += [subprocess.Popen([agentvln, "serve", name], env=env) for name in ("sim", "perception", "planner", "brain")]
    try:
        started = time.perf_counter()
        records, overhead = asyncio.run(run(endpoint, episodes))
        wall = time.perf_counter() - started
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(15)
    sr = np.mean([r["success"] for r in records])
    spl = np.mean([r["spl"] for r in records])
    print(f"\n{args.backend} brain on {len(records)} val_unseen episodes ({platform.machine()}, {os.cpu_count()} cores)")
    print(f"SR  {sr * 100:.1f} %  (target >= 90 %)")
    print(f"SPL {spl * 100:.1f} %")
    print(f"mean steps {np.mean([r['steps'] for r in records]):.1f}, decisions {np.mean([r['decisions'] for r in records]):.1f}, "
          f"{wall / len(records):.1f} s per episode")
    print(f"brain overhead per decision: median {np.median(overhead) * 1e3:.2f} ms, p95 "
          f"{np.percentile(overhead, 95) * 1e3:.2f} ms over {len(overhead)} decisions (target <= 10 ms)")
    failures = [r for r in records if not r["success"]]
    for r in failures:
        print(f"  failed: episode {r['episode']} reason {r['reason']} final geodesic {r['final_geodesic']}")


if __name__ == "__main__":
    main()

"""`observe` across an emulated link, raw against compressed, with a loopback baseline, same run.

    sudo .venv/bin/python benchmarks/observe_link.py [--rate-mbit 100] [--delay-ms 5] [--calls 30]

The robot split's fixture (tests/robot_split.py: two network namespaces, routers peered over a veth
pair shaped with ``tc tbf``, a user-space relay for the one-way delay, shared memory off on the
server's router so frames really cross the link), with only the body (sim) on the robot. From the
server's side, and from the robot's own host as the baseline, it calls ``sim/observe`` with each
encoding and decodes every reply into arrays as the brain does: p50 / p95 of call + decode, the
decode alone, and the reply's bytes. Needs root; removes every namespace it made.

The simulator's frames are cleaner than a camera's (flat shading, exact depth), and compress far
better. ``offline`` therefore encodes one rendered frame as it is and with a camera's noise added
(colour: Gaussian, sigma 3 levels; depth: 1 % multiplicative noise and 3 % holes), in-process: the
reply's bytes, the body's encode and the consumer's decode times, and what the bytes alone take on
the shaped link (bytes x 8 / rate + both delays). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from agentvln.shared.codec import Encoding, decode, encode  # noqa: E402
from agentvln.shared.contracts.body import Observation, ObserveRequest, observation  # noqa: E402
from agentvln.shared.messages import BodyState, RGBDFrame  # noqa: E402
from tests.netns import Shape, unavailable  # noqa: E402
from tests.robot_split import Split  # noqa: E402

VARIANTS: dict[str, dict] = {
    "rgbd raw (float32 depth)": {},
    "rgbd jpeg 85 + depth uint16_mm_png": {"rgb": "jpeg", "jpeg_quality": 85, "depth_encoding": "uint16_mm_png"},
    "rgbd jpeg 85 + depth uint16_mm_zstd": {"rgb": "jpeg", "jpeg_quality": 85, "depth_encoding": "uint16_mm_zstd"},
    "rgb raw (what a VLM brain fetched before)": {"depth": False},
    "rgb png": {"depth": False, "rgb": "png"},
    "rgb jpeg 85 (a VLM brain with observe_rgb=jpeg)": {"depth": False, "rgb": "jpeg", "jpeg_quality": 85},
}


def camera_like(frame: RGBDFrame, seed: int = 0) -> RGBDFrame:
    """The frame with a camera's noise: colour sigma 3 levels, depth 1 % multiplicative and 3 % holes."""
    rng = np.random.default_rng(seed)
    rgb = (frame.rgb.astype(np.float32) + rng.normal(0.0, 3.0, frame.rgb.shape)).clip(0, 255).astype(np.uint8)
    depth = frame.depth * (1.0 + rng.normal(0.0, 0.01, frame.depth.shape)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.03] = 0.0
    return frame.model_copy(update={"rgb": rgb, "depth": depth.astype(np.float32)})


def offline(shape: Shape, repeats: int = 10) -> dict[str, dict]:
    """Bytes, encode and decode times of each variant on a rendered frame and a camera-like one."""
    from agentvln.services.sim.world import SimWorld

    world = SimWorld()
    world.load("apt1-000003")
    rendered = world.observe()
    world.close()
    state = BodyState(seq=0, x=0.0, y=0.0, yaw=0.0)
    out: dict[str, dict] = {}
    for kind, frame in (("rendered", rendered), ("camera-like", camera_like(rendered))):
        for name, body in VARIANTS.items():
            request = ObserveRequest.model_validate(body)
            enc, dec = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                payload = encode(observation(frame, state, request), Encoding.MSGPACK)
                t1 = time.perf_counter()
                Observation.model_validate(decode(payload, Encoding.MSGPACK)).decoded()
                dec.append(time.perf_counter() - t1)
                enc.append(t1 - t0)
            link_ms = len(payload) * 8 / ((shape.rate_mbit or 1e6) * 1e6) * 1000 + 2 * shape.delay_ms
            out[f"{kind}: {name}"] = {"bytes": len(payload), "encode_ms": round(float(np.median(enc)) * 1000, 2),
                                      "decode_ms": round(float(np.median(dec)) * 1000, 2),
                                      "bytes_on_link_ms": round(link_ms, 1)}
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate-mbit", type=float, default=100.0)
    parser.add_argument("--delay-ms", type=float, default=5.0)
    parser.add_argument("--calls", type=int, default=30)
    args = parser.parse_args()
    if (why := unavailable()) is not None:
        print(f"cannot run: {why}", file=sys.stderr)
        return 2
    logs = Path(tempfile.mkdtemp(prefix="agentvln-observe-link-"))
    split = Split(logs=logs, shape=Shape(rate_mbit=args.rate_mbit, delay_ms=args.delay_ms))
    report: dict = {"machine": platform.node(), "cpus": os.cpu_count(), "load_before": list(os.getloadavg()),
                    "shape": split.shape.model_dump(), "calls": args.calls, "logs": str(logs), "observe": {}}
    try:
        started = time.monotonic()
        split.build()
        split.serve(split.robot, "sim", 6)
        split.wait_live(split.server, "sim", 6)
        split.probe(split.server, "answers", "--skill=sim/observe", "--timeout", "60", timeout=90)
        report["start_s"] = round(time.monotonic() - started, 1)
        for name, request in VARIANTS.items():
            body = json.dumps(request)
            report["observe"][name] = {
                where: split.probe(host, "observe", "--request", body, "-n", str(args.calls), timeout=300)
                for where, host in (("across", split.server), ("loopback", split.robot))}
        report["offline"] = offline(split.shape)
        report["load_after"] = list(os.getloadavg())
    finally:
        report["namespaces_left"] = split.close()
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

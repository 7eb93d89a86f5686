"""The random floor policy and the rules brain's ablations, on stand-in decision inputs."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.backends.random import RandomPolicy
from agentvln.services.brain.backends.rules import RulesPolicy
from agentvln.services.brain.dialects.agentvln import parse
from agentvln.shared.messages import CameraIntrinsics, CandidateWaypoint, Pose, RGBDFrame


class Detections:
    """The one seam: what perception/detect would answer (here: nothing in view), and who asked."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    async def call(self, skill: str, request: object, *, output: type[BaseModel], timeout: float = 0) -> BaseModel:
        self.calls.append(skill)
        return output.model_validate({"objects": [], "detector": "none", "frame_seq": 0})


def decision(candidates: int, client: object = None) -> DecisionInput:
    k = CameraIntrinsics.from_hfov(64, 48, 110.0)
    frame = RGBDFrame(seq=0, stamp=0.0, intrinsics=k, pose=Pose.from_planar(0.0, 0.0, 0.0, 1.25),
                      rgb=np.zeros((48, 64, 3), np.uint8), depth=np.ones((48, 64), np.float32))
    cands = [CandidateWaypoint(id=i, pixel=(10.0 + 10 * i, 40.0), world=(1.0 + i, 0.5 * i, 0.0), distance=1.0 + i,
                               bearing=0.1 * i) for i in range(candidates)]
    return DecisionInput(instruction="walk to the sofa", prompt="", images=[], frame=frame, candidates=cands,
                         decision=0, client=client)  # type: ignore[arg-type]


async def test_random_picks_every_valid_output_and_repeats_with_its_seed() -> None:
    inp = decision(3)
    first, second, other = RandomPolicy(11), RandomPolicy(11), RandomPolicy(12)
    seq = [(await first.decide(inp)).text for _ in range(200)]
    assert seq == [(await second.decide(inp)).text for _ in range(200)]
    assert seq != [(await other.decide(inp)).text for _ in range(200)]
    assert len(set(seq)) == 7  # STOP, 3 waypoints, FORWARD, TURN_LEFT, TURN_RIGHT
    assert all(parse(text).kind in ("stop", "waypoint", "actions") for text in seq)


async def test_rules_without_self_correction_never_emits_actions() -> None:
    client = Detections()
    full, ablated = RulesPolicy(), RulesPolicy(ablations=frozenset({"self_correction"}))
    assert (await full.decide(decision(2, client))).text.startswith("<action>")  # the look-around at a new place
    outs = [(await ablated.decide(decision(2, client))).text for _ in range(5)]
    assert all(parse(o).kind == "waypoint" for o in outs), outs
    assert (await RulesPolicy(ablations=frozenset({"self_correction"})).decide(decision(0, client))).text == "STOP"


async def test_rules_without_queries_asks_perception_nothing() -> None:
    client = Detections()
    policy = RulesPolicy(ablations=frozenset({"queries"}))
    for _ in range(3):
        await policy.decide(decision(2, client))
    assert client.calls == []
    await RulesPolicy().decide(decision(2, client))
    assert client.calls == ["perception/detect"]

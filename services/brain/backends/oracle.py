"""The simulator-only expert: reads privileged ground truth (`truth`) and answers in the official grammar.

Like the official code's labeller for AgentVLN-Instruct: STOP once the goal is near; the target
pixel when the goal is visible; otherwise the candidate that most shortens the geodesic distance to
the goal; otherwise fine-grained actions along the true shortest path. It is the upper bound of the
skill layer and the dataset labeller - never a deployable policy.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from agentvln.services.brain.backends.base import DecisionInput, PolicyReply, backends, depth_of
from agentvln.services.brain.dialects.agentvln import actions_text, target_text, waypoint_text
from agentvln.shared.contracts.sim import Truth, TruthRequest
from agentvln.shared.geometry import project_to_image

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.messages import Task


class OraclePolicy:
    name = "oracle"
    needs_depth = True  # reads the frame's depth at pixels it picks

    def __init__(self, stop_radius: float = 1.0, target_range: float = 4.0, occlusion: float = 0.2) -> None:
        self.stop_radius = stop_radius
        self.target_range = target_range
        self.occlusion = occlusion

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        return PolicyReply(await self._text(inp))

    async def _text(self, inp: DecisionInput) -> str:
        points = [(c.world[0], c.world[1]) for c in inp.candidates]
        truth = await inp.client.call(f"{inp.body}/truth", TruthRequest(points=points, path=True), output=Truth,
                                      timeout=20)
        here = truth.geodesic_to_goal
        if here is None:
            return "STOP"  # no episode goal: nothing to follow
        if here <= self.stop_radius:
            return "STOP"
        goal = truth.goal
        assert goal is not None  # a geodesic to it was measured
        pixel = self._visible(inp, goal)
        if pixel is not None and here <= self.target_range:
            return target_text(pixel)
        geodesics = truth.point_geodesics or []
        scored = [(g, c) for g, c in zip(geodesics, inp.candidates, strict=True) if g is not None]
        if scored:
            best, cand = min(scored, key=lambda t: t[0])
            if best < here - 0.5:
                return waypoint_text(cand.pixel)
        return self._along_path(inp, truth.shortest_path or [goal])

    def _visible(self, inp: DecisionInput, goal: tuple[float, float]) -> tuple[float, float] | None:
        frame = inp.frame
        floor = frame.pose.position[2] - inp.geometry.camera_height
        proj = project_to_image(frame.intrinsics, frame.pose, np.array([[goal[0], goal[1], floor]]))
        if not proj.in_image[0]:
            return None
        u, v = proj.pixels[0]
        d = depth_of(frame)[int(round(v)), int(round(u))]
        if not (np.isfinite(d) and d > 0 and d + self.occlusion >= proj.depth[0]):
            return None
        return float(u), float(v)

    def _along_path(self, inp: DecisionInput, path: list[tuple[float, float]]) -> str:
        x, y = inp.frame.pose.position[0], inp.frame.pose.position[1]
        forward = inp.frame.pose.rotation[:, 2]
        yaw = math.atan2(forward[1], forward[0])
        target = next((p for p in path if math.dist(p, (x, y)) > 0.3), path[-1])
        error = math.degrees(math.atan2(math.sin(math.atan2(target[1] - y, target[0] - x) - yaw),
                                        math.cos(math.atan2(target[1] - y, target[0] - x) - yaw)))
        if abs(error) > 7.5:
            turns = min(4, max(1, round(abs(error) / 15)))
            return actions_text(["left" if error > 0 else "right"] * turns)
        steps = min(4, max(1, int(math.dist(target, (x, y)) / 0.25)))
        return actions_text(["forward"] * steps)


@backends.register("oracle")
def _oracle(settings: BrainSettings, task: Task) -> OraclePolicy:
    return OraclePolicy()

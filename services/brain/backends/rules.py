"""The `rules` brain: no VLM. It reads the instruction, looks with `detect`, explores with candidates.

- The instruction names the goal last ("... stop next to the fridge"): the last object word (any
  synonym the perception service understands) is the goal; earlier ones are landmarks to head for.
- At each new place it looks around (60 degree turns, a full circle) calling `detect`.
- A visible goal is approached with a target pixel on the floor short of it, and the task stops
  once the goal is within reach; a visible landmark steers the choice of candidate; otherwise the
  candidate farthest from where it has already been (exploration).

It uses only what skills return - never the simulator's ground truth - and answers in the
official grammar, so it runs through the same parser as every backend. A baseline, not a policy
to deploy.
"""

from __future__ import annotations

import math
import re

import numpy as np

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.dialects.agentvln import actions_text, target_text, waypoint_text
from agentvln.services.perception.detect import known_labels
from agentvln.shared.geometry import project_to_image

STOP_WITHIN = 1.3  # metres from the goal object's visible surface
APPROACH_GAP = 0.7


def mentioned_objects(instruction: str) -> list[str]:
    """Object categories in the order the instruction names them."""
    text = instruction.lower()
    labels = known_labels()
    found: list[tuple[int, str]] = []
    taken: list[tuple[int, int]] = []
    for word in sorted(labels, key=len, reverse=True):  # longest first: "coffee table" before "table"
        for m in re.finditer(rf"\b{re.escape(word)}s?\b", text):
            if any(a < m.end() and m.start() < b for a, b in taken):
                continue
            taken.append((m.start(), m.end()))
            found.append((m.start(), labels[word]))
    return [label for _, label in sorted(found)]


class RulesPolicy:
    name = "rules"

    def __init__(self, perception: str = "perception", scan_turns: int = 6, scan_spacing: float = 1.5,
                 ablations: frozenset[str] = frozenset()) -> None:
        self.perception = perception
        self.self_correction = "self_correction" not in ablations  # fine-grained actions: look around, face
        self.queries = "queries" not in ablations  # ask perception what is in view (detect)
        self.scan_turns = scan_turns
        self.scan_spacing = scan_spacing
        self.goal: str | None = None
        self.landmarks: list[str] = []
        self.visited: list[tuple[float, float]] = []
        self.scan_left = 0
        self.scan_origin: tuple[float, float] | None = None
        self.last_text = ""

    async def decide(self, inp: DecisionInput) -> str:
        text = await self._decide(inp)
        if not self.self_correction and text.startswith("<action>"):
            text = self._explore(inp) if inp.candidates else "STOP"
        last = inp.results[-1] if inp.results else ""
        if text == self.last_text and (" failed: " in last or last.endswith((": no_path", ": blocked"))):
            text = actions_text(["left"] * 2)  # the same refused call again would loop: change the view
        self.last_text = text
        return text

    async def _decide(self, inp: DecisionInput) -> str:
        if self.goal is None:
            names = mentioned_objects(inp.instruction)
            self.goal = names[-1] if names else ""
            self.landmarks = names[:-1]
        x, y = inp.frame.pose.position[0], inp.frame.pose.position[1]
        self.visited.append((x, y))
        detected = (await inp.client.call(f"{self.perception}/detect", {}, timeout=20))["objects"] if self.queries else []
        goal = [d for d in detected if self.goal and d["label"] == self.goal]
        if goal:
            best = min(goal, key=lambda d: d["distance"])
            self.scan_left = 0
            if best["distance"] <= STOP_WITHIN:
                return "STOP"
            return self._approach(inp, best)
        if self.self_correction and self._should_scan(x, y):
            return actions_text(["left"] * 4)
        for landmark in self.landmarks:
            seen = [d for d in detected if d["label"] == landmark]
            if seen and inp.candidates:
                target = min(seen, key=lambda d: d["distance"])
                cand = min(inp.candidates, key=lambda c: abs(_wrap(c.bearing - target["bearing"])))
                self.landmarks.remove(landmark)
                return waypoint_text(cand.pixel)
        if inp.candidates:
            return self._explore(inp)
        return actions_text(["left"] * 4)

    def _explore(self, inp: DecisionInput) -> str:
        """The candidate farthest from everywhere it has been."""
        cand = max(inp.candidates, key=lambda c: min(math.dist(c.world[:2], v) for v in self.visited))
        return waypoint_text(cand.pixel)

    def _should_scan(self, x: float, y: float) -> bool:
        """A full circle of looks at every new place (over ``scan_spacing`` from where the last one began)."""
        if self.scan_left > 0:
            self.scan_left -= 1
            return True
        if self.scan_origin is None or math.dist(self.scan_origin, (x, y)) > self.scan_spacing:
            self.scan_origin = (x, y)
            self.scan_left = self.scan_turns - 1
            return True
        return False

    def _approach(self, inp: DecisionInput, obj: dict) -> str:
        """A floor pixel short of the object, toward it; or turn to face it when that pixel is off-image."""
        frame = inp.frame
        cam = np.array(frame.pose.position)
        forward = frame.pose.rotation[:, 2]
        heading = math.atan2(forward[1], forward[0])
        ang = heading + obj["bearing"]
        reach = max(0.3, obj["distance"] - APPROACH_GAP)
        point = np.array([[cam[0] + reach * math.cos(ang), cam[1] + reach * math.sin(ang), cam[2] - 1.25]])
        proj = project_to_image(frame.intrinsics, frame.pose, point)
        if proj.in_image[0]:
            return target_text(tuple(proj.pixels[0]))  # type: ignore[arg-type]
        turn = "left" if obj["bearing"] > 0 else "right"
        return actions_text([turn] * max(1, min(4, round(abs(math.degrees(obj["bearing"])) / 15))))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))

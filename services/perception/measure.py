"""QD-PCoT's perception side: geometric questions about the current view, answered in words and numbers.

Structured forms: distance and bearing to a pixel, to a detected object by label, and the free
distance ahead / left / right. Natural-language questions in the forms the paper shows ("How far
is the sofa <355, 380> in front of me?", "How many meters away is the chair in front of me?") are
parsed into those forms; a question that fits none of them gets an explicit "cannot answer".
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from pydantic import BaseModel, Field
from typing import Literal

import numpy as np

from agentvln.services.perception.detect import Detection, bearing_words, known_labels, label_matches
from agentvln.services.perception.occupancy import FREE, OccupancyMap
from agentvln.services.perception.pixel import PixelOutOfImage, pixel_to_world
from agentvln.shared.messages import RGBDFrame

Direction = Literal["ahead", "left", "right"]
_PIXEL = re.compile(r"[<(\[]\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*[>)\]]")
_DIRECTIONS = {"ahead": 0.0, "left": math.pi / 2, "right": -math.pi / 2}
HELP = ("I can answer how far a pixel <u, v> or an object in view is, and how much free space there is ahead, "
        "left or right.")


@dataclass(frozen=True)
class Question:
    kind: Literal["pixel", "object", "free_space"]
    pixel: tuple[float, float] | None = None
    label: str | None = None
    direction: Direction | None = None


class Answer(BaseModel):
    """A measured answer: the `measure` skill's reply."""

    answered: bool = Field(description="false: the question could not be answered (the text says why)")
    answer: str
    kind: str | None = None
    distance: float | None = None
    bearing: float | None = None
    pixel: tuple[float, float] | None = None
    world: tuple[float, float, float] | None = None
    label: str | None = None


def parse_question(text: str) -> tuple[Question | None, str | None]:
    """The structured form of a question, or None; also the object word it mentions, if any."""
    t = text.lower()
    labels = known_labels()
    mentioned = None
    for word in sorted(labels, key=len, reverse=True):
        if re.search(rf"\b{re.escape(word)}s?\b", t):
            mentioned = labels[word]
            break
    m = _PIXEL.search(text)
    if m:
        return Question("pixel", pixel=(float(m.group(1)), float(m.group(2))), label=mentioned), mentioned
    if re.search(r"\b(free|clear|open|space|room to move)\b", t):
        for d in ("left", "right"):
            if re.search(rf"\b{d}\b", t):
                return Question("free_space", direction=d), mentioned  # type: ignore[arg-type]
        if re.search(r"\b(ahead|front|forward)\b", t):
            return Question("free_space", direction="ahead"), mentioned
    if mentioned is not None and re.search(r"\b(far|distance|meters?|metres?|away|close|near)\b", t):
        return Question("object", label=mentioned), mentioned
    return None, mentioned


def answer_pixel(frame: RGBDFrame, pixel: tuple[float, float], label: str | None = None,
                 camera_height: float = 1.25) -> Answer:
    try:
        point = pixel_to_world(frame, *pixel, camera_height=camera_height)
    except PixelOutOfImage as exc:
        return Answer(answered=False, answer=f"I cannot answer: {exc}.", kind="pixel")
    what = f"The {label.replace('_', ' ')}" if label else f"The point at <{pixel[0]:.0f}, {pixel[1]:.0f}>"
    text = f"{what} is {point.distance:.1f} meters {bearing_words(point.bearing)}."
    return Answer(answered=True, answer=text, kind="pixel", distance=point.distance, bearing=point.bearing,
                  pixel=pixel, world=point.world, label=label)


def answer_object(detections: list[Detection], label: str, pixel: tuple[float, float] | None = None) -> Answer:
    matches = [d for d in detections if label_matches(d.label, label)]
    word = label.replace("_", " ")
    if not matches:
        return Answer(answered=False, answer=f"I cannot see a {word} in the current view.", kind="object", label=label)
    if pixel is not None:
        best = min(matches, key=lambda d: math.dist(d.pixel, pixel))
    else:
        best = min(matches, key=lambda d: (abs(d.bearing), d.distance))  # "in front of me": the most central
    more = f" (I see {len(matches)}; this is the one {'nearest that pixel' if pixel else 'most in front'})" if len(matches) > 1 else ""
    text = f"The {word} is {best.distance:.1f} meters {bearing_words(best.bearing)}{more}."
    return Answer(answered=True, answer=text, kind="object", distance=best.distance, bearing=best.bearing,
                  pixel=best.pixel, world=best.world, label=best.label)


def answer_free_space(omap: OccupancyMap, x: float, y: float, heading: float, direction: Direction,
                      max_range: float = 8.0) -> Answer:
    """Metres of known free floor from the robot along a direction (stops at anything not known free)."""
    if omap.logodds.size == 0:
        return Answer(answered=False, answer="I cannot answer: nothing has been mapped yet.", kind="free_space")
    classes = omap.classes()
    res = omap.config.resolution
    ang = heading + _DIRECTIONS[direction]
    steps = np.arange(1, int(max_range / res) + 1) * res
    rows, cols = omap.cell(x + steps * math.cos(ang), y + steps * math.sin(ang))
    h, w = classes.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    ok = inside.copy()
    ok[inside] = classes[rows[inside], cols[inside]] == FREE
    blocked = np.nonzero(~ok)[0]
    free = float(steps[blocked[0] - 1]) if len(blocked) and blocked[0] > 0 else (0.0 if len(blocked) else max_range)
    where = {"ahead": "ahead of you", "left": "to your left", "right": "to your right"}[direction]
    text = (f"There are {free:.1f} meters of free space {where}." if free > 0
            else f"There is no known free space {where}.")
    return Answer(answered=True, answer=text, kind="free_space", distance=free, bearing=_DIRECTIONS[direction])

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

from typing import Literal

import numpy as np

from agentvln.services.perception.detect import Detection, bearing_words, known_labels, label_matches
from agentvln.services.perception.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyMap
from agentvln.services.perception.pixel import PixelOutOfImage, pixel_to_world
from agentvln.shared.contracts.perception import Answer
from agentvln.shared.messages import DEFAULT_GEOMETRY, RGBDFrame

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
                 camera_height: float = DEFAULT_GEOMETRY.camera_height) -> Answer:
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
    which = "nearest that pixel" if pixel else "most in front"
    more = f" (I see {len(matches)}; this is the one {which})" if len(matches) > 1 else ""
    text = f"The {word} is {best.distance:.1f} meters {bearing_words(best.bearing)}{more}."
    return Answer(answered=True, answer=text, kind="object", distance=best.distance, bearing=best.bearing,
                  pixel=best.pixel, world=best.world, label=best.label)


def ray_cells(omap: OccupancyMap, x: float, y: float, angle: float,
              max_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The map cells a ray from (x, y) crosses, in order: entry and exit distance, row and column.

    Exact traversal: the ray is cut where it crosses the grid lines, so every cell it passes
    through appears once, with the length it spends in it (no sampling step to miss or double-count).
    """
    r = omap.config.resolution
    dx, dy = math.cos(angle), math.sin(angle)
    cuts = [np.array([0.0, max_range])]
    for start, d, origin in ((x, dx, omap.origin[0]), (y, dy, omap.origin[1])):
        if abs(d) < 1e-12:
            continue
        end = start + d * max_range
        k = np.arange(math.ceil((min(start, end) - origin) / r), math.floor((max(start, end) - origin) / r) + 1)
        cuts.append((origin + k * r - start) / d)
    ts = np.unique(np.clip(np.concatenate(cuts), 0.0, max_range))
    ts = ts[np.concatenate([[True], np.diff(ts) > 1e-9])]
    t0, t1 = ts[:-1], ts[1:]
    mid = (t0 + t1) / 2
    rows, cols = omap.cell(x + mid * dx, y + mid * dy)
    return t0, t1, rows, cols


def _surface_along(omap: OccupancyMap, x: float, y: float, angle: float, t0: np.ndarray, t1: np.ndarray,
                   rows: np.ndarray, cols: np.ndarray, i: int) -> float:
    """Distance along the ray to the obstacle surface in cell ``i``, the first occupied cell it meets.

    The cell's obstacle points (``OccupancyMap.surface``) place the surface inside the cell: where they
    spread along x the surface runs along x (a wall seen from north or south) and the ray is cut at
    their mean y, otherwise at their mean x. Exact for a straight surface along a grid axis, within a
    cell for any other (a ray that clips the cell's corner meets the surface up to a cell further on).
    Without points, or for a ray parallel to the surface, the middle of the ray's path through the cell.
    """
    middle = float((t0[i] + t1[i]) / 2)
    px, py, along_x, n = (v.item() for v in omap.surface(np.array(rows[i]), np.array(cols[i])))
    d = math.sin(angle) if along_x else math.cos(angle)
    if n == 0 or abs(d) < 1e-6:
        return middle
    t = ((py - y) if along_x else (px - x)) / d
    return float(np.clip(t, t0[i], t1[i] + omap.config.resolution))  # a wall goes on into the next cell


FREE_SPACE_GAP = 3  # cells of ray length: shorter runs of unknown cells are map holes, not the end of free space
UNMAPPED_BELOW = 0.3  # metres: less known free floor than this before the unknown is "not mapped yet", not an answer
_WHERE = {"ahead": "ahead of you", "left": "to your left", "right": "to your right"}


def answer_free_space(omap: OccupancyMap, x: float, y: float, heading: float, direction: Direction,
                      max_range: float = 8.0) -> Answer:
    """Metres of free floor from (x, y) along a direction, to the surface of the first obstacle.

    The ray is traced cell by cell through the map (``ray_cells``). The first occupied cell ends it
    where the ray meets the obstacle's surface inside that cell (``_surface_along``: from the cell's
    obstacle points, exact for walls along the grid), instead of a whole cell short. Runs of unknown
    cells shorter than ``FREE_SPACE_GAP`` cells are bridged (isolated holes, and the cell the free
    space trace leaves before what depth hit), as are corner clips of an occupied cell under a
    quarter cell long. Unknown space is *not* an obstacle: a ray that runs from free into unknown
    gives the known free length as a lower bound (``bounded_by="unknown"``), and a direction with less
    than ``UNMAPPED_BELOW`` of known free floor has not been mapped: it is not answered, rather than
    answered with 0.
    """
    where = _WHERE[direction]
    if omap.logodds.size == 0:
        return Answer(answered=False, answer="I cannot answer: nothing has been mapped yet.", kind="free_space",
                      bearing=_DIRECTIONS[direction])
    c, res = omap.config, omap.config.resolution
    angle = heading + _DIRECTIONS[direction]
    t0, t1, rows, cols = ray_cells(omap, x, y, angle, max_range)
    h, w = omap.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    lo = np.zeros(len(rows), np.float32)  # outside the grid: unknown
    lo[inside] = omap.logodds[rows[inside], cols[inside]]
    cls = np.where(lo >= c.occupied_threshold, OCCUPIED, np.where(lo <= c.free_threshold, FREE, UNKNOWN))
    cls[(t0 < res) & (cls == UNKNOWN)] = FREE  # the robot stands on its own cell
    clip = (cls == OCCUPIED) & (t1 - t0 < res / 4)
    cls[clip] = UNKNOWN
    bounded_by: Literal["obstacle", "unknown", "range"] = "range"
    free, gap = max_range, None
    for i in np.nonzero(cls != FREE)[0].tolist() + [len(cls)]:
        if gap is not None and cls[i - 1] == FREE:
            gap = None  # free cells came between: the unknown run was a hole
        if i == len(cls):
            if gap is not None:
                free, bounded_by = gap, "unknown"
            break
        if cls[i] == OCCUPIED:
            free, bounded_by = (0.0 if i == 0 else _surface_along(omap, x, y, angle, t0, t1, rows, cols, i)), "obstacle"
            break
        gap = float(t0[i]) if gap is None else gap
        if t1[i] - gap > FREE_SPACE_GAP * res:
            free, bounded_by = gap, "unknown"
            break
    if bounded_by == "unknown" and free < UNMAPPED_BELOW:
        return Answer(answered=False, kind="free_space", bearing=_DIRECTIONS[direction],
                      answer=f"I cannot answer: I have not mapped the space {where} yet (turn to look).")
    if bounded_by == "obstacle":
        text = (f"There are {free:.1f} meters of free space {where}." if free > 0
                else f"There is no free space {where}: an obstacle is right there.")
    elif bounded_by == "unknown":
        text = f"There are at least {free:.1f} meters of free space {where}; I have not seen beyond that."
    else:
        text = f"There are more than {free:.1f} meters of free space {where}."
    return Answer(answered=True, answer=text, kind="free_space", distance=free, bearing=_DIRECTIONS[direction],
                  bounded_by=bounded_by)

"""Objects in view. The simulator stand-in reads instance ids from the renderer; a real detector
plugs in behind the same ``Detector`` interface.

No open-vocabulary detector with weights installable offline exists for these machines (every
maintained one - Grounding DINO, OWL-ViT, YOLO-World - downloads weights from a hub), so only the
simulator backend ships; ``Detector`` is the documented slot for one.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from agentvln.services.sim.furniture import CATEGORIES
from agentvln.shared.geometry import backproject_to_world, floor_distance_and_bearing
from agentvln.shared.messages import RGBDFrame

STRUCTURE = {"wall", "floor", "ceiling"}


@dataclass(frozen=True)
class Detection:
    label: str
    instance: int | None
    box: tuple[int, int, int, int]  # u0, v0, u1, v1 (inclusive)
    pixel: tuple[float, float]  # mask centroid
    pixels: int
    depth: float  # median depth of the mask, metres
    world: tuple[float, float, float]  # median of the mask's back-projected points
    distance: float
    bearing: float
    source: str


class Detector(ABC):
    """What a detector backend provides: labelled masks of the objects in a frame."""

    name: str

    @abstractmethod
    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None) -> list[Detection]: ...


class SimInstanceDetector(Detector):
    """Simulator stand-in: exact masks from the renderer's instance ids (not a learned detector)."""

    name = "sim-instances"

    def __init__(self, min_pixels: int = 60) -> None:
        self.min_pixels = min_pixels

    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None) -> list[Detection]:
        if frame.instance is None or categories is None:
            raise ValueError("the simulator detector needs a frame with instance ids")
        ids, counts = np.unique(frame.instance, return_counts=True)
        out = []
        for inst, count in zip(ids.tolist(), counts.tolist(), strict=True):
            label = categories.get(inst)
            if inst == 0 or label is None or label in STRUCTURE or count < self.min_pixels:
                continue
            out.append(_measure_mask(frame, frame.instance == inst, label, inst, self.name))
        return sorted(out, key=lambda d: d.distance)


def _measure_mask(frame: RGBDFrame, mask: np.ndarray, label: str, instance: int | None, source: str) -> Detection:
    vs, us = np.nonzero(mask)
    depth = frame.depth[vs, us]
    ok = np.isfinite(depth) & (depth > 0)
    vs, us, depth = vs[ok], us[ok], depth[ok]
    pts = backproject_to_world(frame.intrinsics, frame.pose, us, vs, depth)
    world = np.median(pts, axis=0)
    distance, bearing = floor_distance_and_bearing(frame.pose, world)
    return Detection(label=label, instance=instance, box=(int(us.min()), int(vs.min()), int(us.max()), int(vs.max())),
                     pixel=(float(us.mean()), float(vs.mean())), pixels=int(len(us)), depth=float(np.median(depth)),
                     world=tuple(float(c) for c in world), distance=distance, bearing=bearing, source=source)  # type: ignore[arg-type]


def label_matches(label: str, query: str) -> bool:
    """'couch' matches sofa, 'refrigerator' matches fridge: the categories' synonyms."""
    q = query.strip().lower().replace("_", " ")
    if q in (label, label.replace("_", " ")):
        return True
    words = CATEGORIES[label].words if label in CATEGORIES else ()
    return q in words or (q.endswith("s") and q[:-1] in words)


def known_labels() -> dict[str, str]:
    """Every word a person may use for an object -> the category it names."""
    out = {}
    for name, cat in CATEGORIES.items():
        out[name.replace("_", " ")] = name
        for w in cat.words:
            out[w] = name
    return out


def bearing_words(bearing: float) -> str:
    deg = math.degrees(bearing)
    side = "left" if deg > 0 else "right"
    a = abs(deg)
    if a < 10:
        return "in front of you"
    if a < 35:
        return f"in front of you, slightly to the {side}"
    if a < 70:
        return f"ahead to your {side}"
    if a <= 110:
        return f"on your {side}"
    return f"behind you to the {side}"

"""Objects in view. The simulator stand-in reads instance ids from the renderer; a real detector
plugs in behind the same ``Detector`` interface.

Two ship: ``sim-instances`` (the simulator's exact masks) and ``owlv2`` (``openvocab.py``: OWLv2, an
open-vocabulary detector, from a local model folder - for real robots, where no instance ids exist).
Others plug in as ``module:Class`` or through the ``agentvln.detectors`` entry points.

Each detection also carries colour names estimated from its mask's RGB pixels (``colour_fractions``),
so "the green armchair" can be told from a blue one with any detector that yields masks.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from agentvln.shared.contracts.vocabulary import (COLOUR_NAMES, COLOUR_WORDS, STRUCTURE, colour_score,  # noqa: F401 - re-exported
                                                   known_labels, label_matches)
from agentvln.shared.geometry import backproject_to_world, floor_distance_and_bearing
from agentvln.shared.messages import RGBDFrame
from agentvln.shared.registry import Registry

MIN_COLOUR_FRACTION = 0.05  # names covering less of the mask are left out of ``colours``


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
    colour: str | None = None  # the most frequent colour name of the mask's pixels
    colours: dict[str, float] = field(default_factory=dict)  # name -> fraction of the mask, largest first
    score: float | None = None  # a learned detector's confidence (0..1); None: the simulator's exact masks


class QueryRejected(ValueError):
    """A label an open-vocabulary detector cannot take as a text query (empty, too long, too many):
    the request's fault, answered ``invalid_input``, not a detector failure."""


class Detector(ABC):
    """What a detector backend provides: labelled masks of the objects in a frame.

    The slot for a real (open-vocabulary) detector: subclass this, or provide the same attributes, and
    name the class as ``module:Class`` in the perception ``detector`` setting (or give it a name: an
    entry point of the ``agentvln.detectors`` group, see ``detectors``). The service creates it once,
    with no arguments (load weights in ``__init__``), and calls ``detect`` from a worker thread.

    - ``name``: what ``detect`` replies report as the detector.
    - ``needs_instances``: True only for the simulator stand-in, which reads the renderer's instance ids
      (the service then asks the body for them, and passes ``categories``: instance id -> category).
    - ``detect(frame, categories, labels=None)``: the objects in ``frame``, each a ``Detection`` whose
      mask statistics ``measure_mask(frame, mask, label, None, name)`` computes from a boolean mask.
      ``labels`` are the words asked for (``measure`` by label passes one): an open-vocabulary detector
      uses them as its text prompt, any detector may skip other objects; the service filters the result by label either way.
      A label it cannot take as a query raises ``QueryRejected`` (answered ``invalid_input``); another
      ``ValueError`` means it cannot run on this frame (``no_detector``); anything else is ``detector_failed``.
    """

    name: str
    needs_instances: bool = False

    @abstractmethod
    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None,
               labels: list[str] | None = None) -> list[Detection]: ...


class SimInstanceDetector(Detector):
    """Simulator stand-in: exact masks from the renderer's instance ids (not a learned detector)."""

    name = "sim-instances"
    needs_instances = True

    def __init__(self, min_pixels: int = 60) -> None:
        self.min_pixels = min_pixels

    def detect(self, frame: RGBDFrame, categories: dict[int, str] | None,
               labels: list[str] | None = None) -> list[Detection]:
        """Each object's mask is taken inside its own bounding box, not over the whole image: one pass
        over the instance image finds every box (``find_objects``), or, asked for labels, the few
        objects of those categories find theirs from one comparison each."""
        if frame.instance is None or categories is None:
            raise ValueError("the simulator detector needs a frame with instance ids (a simulator body)")
        wanted = {i: c for i, c in categories.items() if i > 0 and c not in STRUCTURE
                  and (labels is None or any(_matches(c, q) for q in labels))}
        if labels is not None and len(wanted) <= 8:
            boxes = {i: _box(frame.instance == i) for i in wanted}
        else:
            boxes = dict(enumerate(ndimage.find_objects(frame.instance), start=1))  # ids <= 0: no object
        out = []
        for inst, box in boxes.items():
            label = wanted.get(inst)
            if box is None or label is None:
                continue
            mask = frame.instance[box] == inst
            if int(np.count_nonzero(mask)) < self.min_pixels:
                continue
            depth = frame.depth[box]
            mask &= np.isfinite(depth) & (depth > 0)
            if mask.any():
                out.append(_measure_mask(frame, mask, label, inst, self.name, window=box))
        return sorted(out, key=lambda d: d.distance)


@functools.lru_cache(maxsize=4096)
def _matches(label: str, query: str) -> bool:
    return label_matches(label, query)


def _box(mask: np.ndarray) -> tuple[slice, slice] | None:
    """The bounding box of a full-image mask as (row, column) slices; None when it is empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


MAX_STAT_PIXELS = 8192  # a mask's median depth, world point and colours use at most this many of its pixels


def _measure_mask(frame: RGBDFrame, mask: np.ndarray, label: str, instance: int | None, source: str,
                  window: tuple[slice, slice] | None = None, score: float | None = None) -> Detection:
    """A detection from a boolean mask: the whole image's, or the part inside ``window`` (row, column slices).

    Box, centroid and pixel count use every valid pixel; the medians and colour fractions use at most
    ``MAX_STAT_PIXELS`` evenly spaced ones (a large object's statistics do not change, its cost does).
    Also importable as ``measure_mask``, for detector backends.
    """
    vs, us = np.nonzero(mask)
    if window is not None:
        vs, us = vs + (window[0].start or 0), us + (window[1].start or 0)
    depth = frame.depth[vs, us]
    ok = np.isfinite(depth) & (depth > 0)
    vs, us, depth = vs[ok], us[ok], depth[ok]
    step = max(1, -(-len(vs) // MAX_STAT_PIXELS))  # medians and colours from evenly spaced pixels of a big mask
    sv, su, sd = vs[::step], us[::step], depth[::step]
    pts = backproject_to_world(frame.intrinsics, frame.pose, su, sv, sd)
    world = np.median(pts, axis=0)
    distance, bearing = floor_distance_and_bearing(frame.pose, world)
    colours = colour_fractions(frame.rgb[sv, su])
    return Detection(label=label, instance=instance, box=(int(us.min()), int(vs.min()), int(us.max()), int(vs.max())),
                     pixel=(float(us.mean()), float(vs.mean())), pixels=int(len(us)), depth=float(np.median(sd)),
                     world=tuple(float(c) for c in world), distance=distance, bearing=bearing, source=source,  # type: ignore[arg-type]
                     colour=next(iter(colours), None), colours=colours, score=score)


measure_mask = _measure_mask  # the public name, for detector backends


def name_colours(rgb: np.ndarray) -> np.ndarray:
    """Index into ``COLOUR_NAMES`` for each RGB pixel (N x 3 uint8), from hue, saturation and value.

    Hue sectors name the chromatic pixels; warm hues that are dark become brown and pale ones beige,
    pale reds pink. Unsaturated pixels are black, grey or white by brightness, so those three depend
    on exposure (a dimly lit white face reads grey); the chromatic names survive shading.
    """
    px = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 1, 3)
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV_FULL).reshape(-1, 3).astype(np.float32)
    hue, sat, val = hsv[:, 0] * (360.0 / 256.0), hsv[:, 1] / 255.0, hsv[:, 2]
    idx = {name: i for i, name in enumerate(COLOUR_NAMES)}
    names = np.select([hue < 12, hue < 42, hue < 70, hue < 170, hue < 260, hue < 300, hue < 345],
                      [idx["red"], idx["orange"], idx["yellow"], idx["green"], idx["blue"], idx["purple"], idx["pink"]],
                      idx["red"])
    warm = (hue >= 12) & (hue < 60)
    reddish = (hue >= 300) | (hue < 12)
    names = np.where(warm & (sat >= 0.45) & (val < 140), idx["brown"], names)
    names = np.where(warm & (sat < 0.45), idx["beige"], names)
    names = np.where(reddish & (sat < 0.6) & (val >= 140), idx["pink"], names)
    grey = np.where(val < 55, idx["black"], np.where(val < 150, idx["grey"], idx["white"]))
    names = np.where(sat < 0.16, grey, names)
    return np.where(val < 40, idx["black"], names)


def colour_fractions(rgb: np.ndarray) -> dict[str, float]:
    """Colour names of these pixels (N x 3 uint8) with the fraction each covers, largest first.

    Names under ``MIN_COLOUR_FRACTION`` are dropped: a multi-part object ("a bed": a brown frame, a
    blue mattress, white pillows) keeps every part's colour, a stray edge pixel does not count.
    """
    if len(rgb) == 0:
        return {}
    counts = np.bincount(name_colours(rgb), minlength=len(COLOUR_NAMES)) / len(rgb)
    order = np.argsort(-counts, kind="stable")
    return {COLOUR_NAMES[i]: round(float(counts[i]), 3) for i in order if counts[i] >= MIN_COLOUR_FRACTION}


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


DetectorFactory = Callable[[], "Detector | None"]
"""A detector class, or any callable that makes one with no arguments (None: no detector)."""


@dataclass(frozen=True)
class SettingsFactory:
    """A detector made from the perception settings (a model folder, thresholds), not from nothing:
    ``state.load_detector`` calls ``make(settings)``. Plug-ins named ``module:Class`` stay argument-free."""

    make: Callable[[Any], Detector | None]

    def __call__(self, settings: Any) -> Detector | None:
        return self.make(settings)


def _factory(obj: Any) -> DetectorFactory | SettingsFactory:
    if not callable(obj):
        raise TypeError("is not a detector class or factory (called with no arguments)")
    return obj  # type: ignore[no-any-return]


detectors: Registry[DetectorFactory | SettingsFactory] = Registry("detector", _factory, group="agentvln.detectors",
                                                                   reference="module:Class")
"""The detectors the ``detector`` setting can name; ``module:Class`` and installed entry points add others."""
detectors.add("sim-instances", lambda: SimInstanceDetector(min_pixels=1))  # the skills filter by each request's min_pixels
detectors.add("none", lambda: None)  # detect replies no_detector, measure by label is not answered
detectors.lazy("owlv2", "agentvln.services.perception.openvocab:owlv2")  # torch imported only when chosen
detectors.lazy("learned", "agentvln.services.perception.learned:learned")  # agentvln perception train's checkpoint

"""Furniture as primitive parts: 23 categories, each with plausible sizes and colours.

Each builder lays an object out around (0, 0) on the floor with its back toward +y and its front
toward -y; the generator turns it by a multiple of 90 degrees and moves it into place.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agentvln.services.sim.scene import Part, Vec3
from agentvln.shared.contracts.vocabulary import OBJECT_WORDS

COLOURS: dict[str, Vec3] = {
    "red": (0.72, 0.12, 0.12), "blue": (0.16, 0.30, 0.70), "green": (0.20, 0.55, 0.25),
    "yellow": (0.90, 0.78, 0.20), "white": (0.92, 0.92, 0.90), "black": (0.10, 0.10, 0.11),
    "grey": (0.50, 0.50, 0.52), "brown": (0.45, 0.28, 0.15), "beige": (0.85, 0.76, 0.60),
    "orange": (0.90, 0.48, 0.12), "purple": (0.45, 0.22, 0.58), "pink": (0.90, 0.55, 0.65),
    "silver": (0.75, 0.76, 0.78),
}
DARK = (0.12, 0.12, 0.12)
WOOD = (0.42, 0.27, 0.14)
CHROME = (0.80, 0.80, 0.82)
FOLIAGE = (0.15, 0.48, 0.18)
TERRACOTTA = (0.70, 0.36, 0.22)


def box(x: float, y: float, z: float, hx: float, hy: float, hz: float, rgb: Vec3) -> Part:
    return Part(kind="box", center=(x, y, z), size=(hx, hy, hz), rgb=rgb)


def cylinder(x: float, y: float, z: float, r: float, hz: float, rgb: Vec3) -> Part:
    return Part(kind="cylinder", center=(x, y, z), size=(r, hz), rgb=rgb)


def sphere(x: float, y: float, z: float, r: float, rgb: Vec3) -> Part:
    return Part(kind="sphere", center=(x, y, z), size=(r,), rgb=rgb)


def legs(hw: float, hd: float, height: float, rgb: Vec3, inset: float = 0.05, t: float = 0.025) -> list[Part]:
    return [box(sx * (hw - inset), sy * (hd - inset), height / 2, t, t, height / 2, rgb)
            for sx in (-1, 1) for sy in (-1, 1)]


@dataclass(frozen=True)
class Category:
    """How to build one kind of furniture."""

    name: str
    colours: tuple[str, ...]
    width: tuple[float, float]  # footprint along local x (min, max)
    depth: tuple[float, float]  # footprint along local y
    build: Callable[[float, float, Vec3, np.random.Generator], list[Part]]

    @property
    def words(self) -> tuple[str, ...]:
        """The words an instruction may use for it (the shared vocabulary's)."""
        return OBJECT_WORDS[self.name]

    def sample(self, rng: np.random.Generator) -> tuple[float, float, str]:
        w = round(float(rng.uniform(*self.width)), 2)
        d = round(float(rng.uniform(*self.depth)), 2)
        return w, d, str(rng.choice(self.colours))


def _sofa(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    hw, hd = w / 2, d / 2
    return [box(0, 0.05, 0.22, hw - 0.12, hd - 0.05, 0.2, c), box(0, hd - 0.1, 0.5, hw, 0.1, 0.35, c),
            box(-hw + 0.1, 0, 0.33, 0.1, hd, 0.3, c), box(hw - 0.1, 0, 0.33, 0.1, hd, 0.3, c)]


def _table(w: float, d: float, c: Vec3, rng: np.random.Generator, height: float = 0.75) -> list[Part]:
    return [box(0, 0, height - 0.02, w / 2, d / 2, 0.02, c), *legs(w / 2, d / 2, height - 0.04, c)]


def _coffee_table(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return _table(w, d, c, rng, height=0.42)


def _chair(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    hw, hd = w / 2, d / 2
    return [box(0, 0, 0.45, hw, hd, 0.03, c), box(0, hd - 0.03, 0.72, hw, 0.03, 0.25, c), *legs(hw, hd, 0.42, c)]


def _tv(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    hw, hd = w / 2, d / 2
    return [box(0, 0, 0.25, hw, hd, 0.25, c), box(0, 0.05, 0.85, hw - 0.1, 0.03, 0.33, DARK)]


def _rug(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.005, w / 2, d / 2, 0.005, c)]


def _plant(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    r = min(w, d) / 2
    return [cylinder(0, 0, 0.2, r * 0.6, 0.2, c), sphere(0, 0, 0.4 + r, r, FOLIAGE)]


def _lamp(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    r = min(w, d) / 2
    return [cylinder(0, 0, 0.02, r, 0.02, DARK), cylinder(0, 0, 0.8, 0.02, 0.78, DARK),
            cylinder(0, 0, 1.55, r * 0.9, 0.15, c)]


def _bookshelf(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    hw, hd = w / 2, d / 2
    books = [box(0, -0.02, z, hw - 0.05, hd - 0.04, 0.1, COLOURS[str(rng.choice(["red", "blue", "green", "yellow"]))])
             for z in (0.45, 0.95, 1.45)]
    return [box(0, 0.02, 0.9, hw, hd - 0.02, 0.9, c), *books]


def _counter(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.43, w / 2, d / 2, 0.43, c), box(0, -0.01, 0.89, w / 2, d / 2 + 0.01, 0.03, COLOURS["grey"])]


def _fridge(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.9, w / 2, d / 2, 0.9, c), box(w / 2 - 0.08, -d / 2 - 0.02, 1.1, 0.015, 0.02, 0.3, CHROME)]


def _oven(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.45, w / 2, d / 2, 0.45, c), box(0, -d / 2 - 0.01, 0.4, w / 2 - 0.06, 0.01, 0.25, DARK)]


def _sink(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.4, w / 2, d / 2, 0.4, c), box(0, -0.02, 0.83, w / 2 - 0.05, d / 2 - 0.07, 0.03, CHROME),
            cylinder(0, d / 2 - 0.06, 0.95, 0.02, 0.1, CHROME)]


def _bed(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    hw, hd = w / 2, d / 2
    return [box(0, 0, 0.2, hw, hd, 0.2, WOOD), box(0, -0.05, 0.48, hw - 0.05, hd - 0.1, 0.08, c),
            box(0, hd - 0.04, 0.6, hw, 0.04, 0.6, WOOD),
            box(-hw / 2, hd - 0.3, 0.6, hw / 2 - 0.1, 0.15, 0.06, COLOURS["white"]),
            box(hw / 2, hd - 0.3, 0.6, hw / 2 - 0.1, 0.15, 0.06, COLOURS["white"])]


def _nightstand(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.27, w / 2, d / 2, 0.27, c), box(0, -d / 2 - 0.005, 0.4, 0.06, 0.005, 0.01, CHROME)]


def _wardrobe(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 1.0, w / 2, d / 2, 1.0, c), box(0, -d / 2 - 0.005, 1.0, 0.008, 0.005, 0.95, DARK)]


def _dresser(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    drawers = [box(0, -d / 2 - 0.005, z, w / 2 - 0.05, 0.005, 0.005, DARK) for z in (0.3, 0.55)]
    return [box(0, 0, 0.4, w / 2, d / 2, 0.4, c), *drawers]


def _toilet(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    hd = d / 2
    return [box(0, -0.05, 0.2, w / 2 - 0.03, hd - 0.1, 0.2, c), box(0, hd - 0.08, 0.55, w / 2, 0.08, 0.2, c),
            box(0, -0.05, 0.42, w / 2, hd - 0.08, 0.02, c)]


def _bathtub(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.28, w / 2, d / 2, 0.28, c),
            box(0, 0, 0.52, w / 2 - 0.08, d / 2 - 0.08, 0.04, (0.65, 0.80, 0.90))]


def _cabinet(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.45, w / 2, d / 2, 0.45, c), box(0.1, -d / 2 - 0.01, 0.6, 0.01, 0.01, 0.08, CHROME)]


def _desk(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [*_table(w, d, c, rng, height=0.74), box(0, d / 2 - 0.12, 0.99, 0.28, 0.02, 0.17, DARK)]


def _washing_machine(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return [box(0, 0, 0.42, w / 2, d / 2, 0.42, c), box(0, -d / 2 - 0.01, 0.45, 0.17, 0.01, 0.17, DARK)]


def _armchair(w: float, d: float, c: Vec3, rng: np.random.Generator) -> list[Part]:
    return _sofa(w, d, c, rng)


CATEGORIES: dict[str, Category] = {c.name: c for c in [
    Category("sofa", ("blue", "red", "green", "grey", "beige", "brown", "black", "purple"), (1.7, 2.3), (0.8, 0.95),
             _sofa),
    Category("armchair", ("green", "orange", "red", "blue", "beige", "grey", "yellow"), (0.75, 0.9), (0.75, 0.9),
             _armchair),
    Category("coffee_table", ("brown", "black", "white"), (0.9, 1.2), (0.5, 0.65), _coffee_table),
    Category("tv", ("black", "white", "brown"), (1.0, 1.6), (0.4, 0.45), _tv),
    Category("rug", ("red", "purple", "beige", "blue", "green"), (1.4, 2.2), (1.0, 1.6), _rug),
    Category("plant", ("brown", "white", "grey", "orange"), (0.4, 0.55), (0.4, 0.55), _plant),
    Category("lamp", ("beige", "white", "yellow", "orange"), (0.35, 0.45), (0.35, 0.45), _lamp),
    Category("bookshelf", ("brown", "white", "black"), (0.8, 1.2), (0.32, 0.4), _bookshelf),
    Category("counter", ("white", "brown", "grey"), (1.4, 2.2), (0.6, 0.65), _counter),
    Category("fridge", ("white", "silver", "black"), (0.65, 0.8), (0.65, 0.7), _fridge),
    Category("oven", ("silver", "white", "black"), (0.6, 0.7), (0.6, 0.65), _oven),
    Category("sink", ("white", "grey", "brown"), (0.6, 0.9), (0.5, 0.6), _sink),
    Category("table", ("brown", "white", "black", "grey"), (1.2, 1.8), (0.8, 1.0), _table),
    Category("chair", ("brown", "black", "white", "red", "blue", "green"), (0.45, 0.5), (0.45, 0.5), _chair),
    Category("bed", ("beige", "white", "blue", "grey", "pink", "green"), (1.4, 1.8), (2.0, 2.1), _bed),
    Category("nightstand", ("white", "brown", "black"), (0.45, 0.55), (0.4, 0.45), _nightstand),
    Category("wardrobe", ("brown", "white", "grey"), (1.0, 1.6), (0.55, 0.62), _wardrobe),
    Category("dresser", ("white", "brown", "beige"), (0.9, 1.3), (0.45, 0.5), _dresser),
    Category("toilet", ("white",), (0.4, 0.45), (0.65, 0.72), _toilet),
    Category("bathtub", ("white",), (0.75, 0.8), (1.6, 1.7), _bathtub),
    Category("cabinet", ("grey", "white", "brown", "black"), (0.6, 1.0), (0.4, 0.5), _cabinet),
    Category("desk", ("brown", "white", "black"), (1.2, 1.6), (0.6, 0.75), _desk),
    Category("washing_machine", ("white", "silver"), (0.6, 0.62), (0.6, 0.62), _washing_machine),
]}
assert set(CATEGORIES) == set(OBJECT_WORDS), "every furniture category is in the shared vocabulary, and only those"

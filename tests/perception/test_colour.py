"""Colour names from a detection's masked pixels: per pixel, per mask, and on rendered objects."""

from __future__ import annotations

import numpy as np
import pytest

from agentvln.services.perception.detect import (COLOUR_NAMES, SimInstanceDetector, colour_fractions, colour_score,
                                                 name_colours)
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.world import SimWorld
from tests.perception.helpers import box_room

# Everyday sRGB values of each name (not the simulator's palette).
SWATCHES = {
    "red": (200, 30, 30), "orange": (235, 125, 30), "yellow": (235, 205, 50), "green": (40, 150, 60),
    "blue": (40, 70, 180), "purple": (120, 55, 155), "pink": (235, 145, 170), "brown": (110, 70, 40),
    "beige": (215, 195, 155), "white": (240, 240, 235), "grey": (128, 128, 130), "black": (20, 20, 22),
}


def names(pixels: list[tuple[int, int, int]]) -> list[str]:
    return [COLOUR_NAMES[i] for i in name_colours(np.array(pixels, np.uint8))]


def test_every_basic_colour_is_named() -> None:
    assert names(list(SWATCHES.values())) == list(SWATCHES)


@pytest.mark.parametrize("name", ["red", "orange", "yellow", "green", "blue", "purple"])
def test_chromatic_names_survive_shading(name: str) -> None:
    """A face turned from the light is darker, not another colour (down to 60 % of the light)."""
    rgb = np.array(SWATCHES[name], float)
    assert set(names([tuple(int(c) for c in rgb * s) for s in (1.0, 0.85, 0.7, 0.6)])) == {name}


def test_a_mask_keeps_each_part_colour_and_drops_stray_pixels() -> None:
    """A bed: 70 % blue mattress, 27 % brown frame, and 3 % of edge pixels that count for nothing."""
    pixels = np.array([SWATCHES["blue"]] * 70 + [SWATCHES["brown"]] * 27 + [SWATCHES["yellow"]] * 3, np.uint8)
    fractions = colour_fractions(pixels)
    assert fractions == {"blue": 0.7, "brown": 0.27}
    assert list(fractions) == ["blue", "brown"]  # largest first
    assert colour_fractions(np.zeros((0, 3), np.uint8)) == {}


def test_colour_words_people_use() -> None:
    fractions = {"grey": 0.5, "white": 0.3, "blue": 0.2}
    assert colour_score(fractions, "gray") == pytest.approx(0.5)
    assert colour_score(fractions, "Silver") == pytest.approx(0.8)  # grey or white: no specular cue to tell
    assert colour_score(fractions, "blue") == pytest.approx(0.2)
    assert colour_score(fractions, "red") == 0.0
    assert colour_score(fractions, "sparkly") == 0.0


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    yield w
    w.close()


def test_rendered_objects_get_their_colour(world: SimWorld) -> None:
    """The stand-in detector's masks over the renderer's shaded pixels: each object named by its colour
    (a blue sofa, a green armchair, a grey cabinet, a brown table), so a wrong name fails here."""
    scene = box_room(7.0, 5.0, furniture=[("sofa", 5.0, 4.3, 2), ("armchair", 4.5, 1.2, 1), ("cabinet", 6.6, 2.5, 1),
                                          ("table", 3.5, 2.8, 0)])
    world.use(scene, NavGrid(scene), 0.8, 2.5, 0.0)
    frame = world.observe(instances=True)
    detections = {d.label: d for d in SimInstanceDetector().detect(frame, scene.instance_categories())}
    expected = {o.category: o.colour for o in scene.furniture}
    assert set(detections) == set(expected)
    for label, colour in expected.items():
        d = detections[label]
        assert d.colour == colour, (label, d.colours)
        assert d.colours[colour] >= 0.5, (label, d.colours)
        assert abs(sum(d.colours.values()) - 1.0) <= 0.1  # only stray names (< 5 % each) are left out

"""pixel_to_world, measure and detect, against known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.perception.detect import SimInstanceDetector, bearing_words, label_matches
from agentvln.services.perception.measure import answer_free_space, answer_object, answer_pixel, parse_question
from agentvln.services.perception.occupancy import OccupancyMap
from agentvln.services.perception.pixel import PixelOutOfImage, pixel_to_world
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.world import SimWorld
from tests.perception.helpers import box_room

WALL_FACE = 6.0 - 0.05


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    yield w
    w.close()


@pytest.fixture
def facing_wall(world: SimWorld):
    """3 m from the east wall's face, looking at it; a white fridge 2 m ahead on the left."""
    scene = box_room(6.0, 4.0, furniture=[("fridge", WALL_FACE - 1.0, 3.2, 3)])
    world.use(scene, NavGrid(scene), WALL_FACE - 3.0, 1.6, 0.0)
    return world, scene


def test_pixel_to_world_within_3cm_at_3m(facing_wall) -> None:
    world, _ = facing_wall
    frame = world.observe()
    for u, v in [(320, 240), (300, 200), (350, 260), (330, 150)]:
        p = pixel_to_world(frame, u, v)
        assert p.method == "depth" and abs(p.world[0] - WALL_FACE) <= 0.03
        assert p.depth == pytest.approx(3.0, abs=0.03)
    floor = pixel_to_world(frame, 320, 400)
    assert abs(floor.world[2]) < 0.02  # the floor
    expected = 1.25 * frame.intrinsics.fy / (400 - frame.intrinsics.cy)
    assert floor.distance == pytest.approx(expected, rel=0.02)


def test_missing_depth_falls_back_to_the_floor_ray(facing_wall) -> None:
    world, _ = facing_wall
    frame = world.observe()
    holed = frame.model_copy(update={"depth": frame.depth.copy()})
    holed.depth[380:420, 300:340] = np.nan
    p = pixel_to_world(holed, 320, 400)
    q = pixel_to_world(frame, 320, 400)
    assert p.method == "floor_ray" and math.dist(p.world, q.world) < 0.03
    holed.depth[190:290, 280:360] = 0.0  # the whole patch around (320, 200)
    with pytest.raises(PixelOutOfImage, match="horizon"):
        pixel_to_world(holed, 320, 200)  # above the horizon, no depth: no answer rather than a guess


@pytest.mark.parametrize(("u", "v"), [(-1, 10), (640, 10), (10, 480), (math.nan, 3), (3, math.inf)])
def test_pixels_outside_the_image_are_refused(facing_wall, u: float, v: float) -> None:
    world, _ = facing_wall
    with pytest.raises(PixelOutOfImage):
        pixel_to_world(world.observe(), u, v)


def test_free_space_ahead_within_5_percent(facing_wall) -> None:
    world, _ = facing_wall
    omap = OccupancyMap()
    for _ in range(3):
        omap.integrate(world.observe())
    x, y = world.body.x, world.body.y
    ahead = answer_free_space(omap, x, y, 0.0, "ahead")
    true_free = WALL_FACE - x  # the wall face; the map stops at the occupied cell's edge
    assert ahead.answered and abs(ahead.distance - true_free) <= 0.05 * true_free
    assert "meters of free space ahead of you" in ahead.answer


def test_measure_an_object_within_5_percent(facing_wall) -> None:
    world, scene = facing_wall
    frame = world.observe(instances=True)
    detections = SimInstanceDetector().detect(frame, scene.instance_categories())
    fridge = [d for d in detections if d.label == "fridge"]
    assert len(fridge) == 1
    answer = answer_object(detections, "refrigerator")  # a synonym
    # the fridge's front face is 1 m from the wall, i.e. 2 m ahead of the camera, 1.6 m to the left
    obj = next(o for o in scene.furniture if o.category == "fridge")
    front_x = min(p.center[0] - p.size[0] for p in obj.parts if p.kind == "box")
    true = math.hypot(front_x - world.body.x, obj.position[1] - world.body.y)
    assert answer.answered and abs(answer.distance - true) <= 0.05 * true
    assert "fridge" in answer.answer or "refrigerator" in answer.answer
    assert "left" in answer.answer
    missing = answer_object(detections, "sofa")
    assert not missing.answered and "cannot see a sofa" in missing.answer


def test_answer_pixel_sentence(facing_wall) -> None:
    world, _ = facing_wall
    a = answer_pixel(world.observe(), (320, 240), "wall")
    assert a.answered and a.answer == "The wall is 3.0 meters in front of you."
    assert not answer_pixel(world.observe(), (900, 10)).answered


@pytest.mark.parametrize(("question", "kind", "detail"), [
    ("How far is the sofa <355, 380> in front of me?", "pixel", (355.0, 380.0)),
    ("How many meters away is the chair in front of me?", "object", "chair"),
    ("How far away is the refrigerator?", "object", "fridge"),
    ("what is the distance to the couch", "object", "sofa"),
    ("How much free space is ahead?", "free_space", "ahead"),
    ("Is there room to move on my left?", "free_space", "left"),
    ("How much clear space to the right?", "free_space", "right"),
    ("how far is (120, 44)", "pixel", (120.0, 44.0)),
])
def test_questions_in_the_papers_forms_are_understood(question: str, kind: str, detail: object) -> None:
    parsed, _ = parse_question(question)
    assert parsed is not None and parsed.kind == kind
    assert detail in (parsed.pixel, parsed.label, parsed.direction)


@pytest.mark.parametrize("question", ["What colour is the sky?", "Tell me a joke", "Where is the dragon?", ""])
def test_unanswerable_questions_are_recognised(question: str) -> None:
    parsed, _ = parse_question(question)
    assert parsed is None


def test_words_for_bearings_and_labels() -> None:
    assert bearing_words(0.0) == "in front of you"
    assert bearing_words(math.radians(20)) == "in front of you, slightly to the left"
    assert bearing_words(math.radians(-50)) == "ahead to your right"
    assert bearing_words(math.radians(90)) == "on your left"
    assert label_matches("sofa", "couch") and label_matches("tv", "television") and not label_matches("bed", "sofa")

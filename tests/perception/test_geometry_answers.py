"""pixel_to_world, measure and detect, against known geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.perception.detect import STRUCTURE, SimInstanceDetector, bearing_words, label_matches
from agentvln.services.perception.measure import answer_free_space, answer_object, answer_pixel, parse_question
from agentvln.services.perception.occupancy import OccupancyMap
from agentvln.services.perception.pixel import PixelOutOfImage, pixel_to_world
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.world import SimWorld
from tests.perception.helpers import box_room, scan, true_free_distance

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


@pytest.mark.parametrize(("x", "y", "yaw"), [(2.5, 2.0, 0.0), (2.5, 1.6, 0.0), (3.1, 2.3, 0.4), (1.7, 1.1, -1.0),
                                         (4.2, 2.9, 2.5)])
def test_free_space_ahead_left_and_right_within_5_percent_after_a_scan(world: SimWorld, x: float, y: float,
                                                                       yaw: float) -> None:
    """A full turn in a 6 x 4 m box, then each direction against the simulator's exact ray to the walls."""
    scene = box_room(6.0, 4.0)
    grid = NavGrid(scene)
    world.use(scene, grid, x, y, yaw)
    omap = OccupancyMap()
    scan(world, omap)
    frame = world.observe()
    cam = frame.pose.position
    heading = math.atan2(frame.pose.rotation[1, 2], frame.pose.rotation[0, 2])
    for direction, offset in (("ahead", 0.0), ("left", math.pi / 2), ("right", -math.pi / 2)):
        answer = answer_free_space(omap, cam[0], cam[1], heading, direction)
        true = true_free_distance(grid, cam[0], cam[1], heading + offset)
        assert answer.answered and answer.bounded_by == "obstacle", (direction, answer)
        assert abs(answer.distance - true) <= 0.05 * true, (direction, answer.distance, true)
        assert abs(answer.distance - true) <= 0.05  # within a cell of the surface (it stopped 0.1 m short)


def test_an_unmapped_direction_is_not_answered(facing_wall) -> None:
    world, _ = facing_wall
    omap = OccupancyMap()
    assert not answer_free_space(omap, 1.0, 1.0, 0.0, "left").answered  # nothing mapped at all
    omap.integrate(world.observe())  # one view, looking east: left and right are unseen
    x, y = world.body.x, world.body.y
    for direction in ("left", "right"):
        answer = answer_free_space(omap, x, y, 0.0, direction)
        assert not answer.answered and answer.distance is None, answer
        assert "not mapped" in answer.answer and "to your " + direction in answer.answer
    assert answer_free_space(omap, x, y, 0.0, "ahead").answered


def test_free_space_into_unknown_is_a_lower_bound() -> None:
    """Free for 1.5 m, then unmapped: "at least 1.5 m", not an obstacle at 1.5 m and not 0."""
    omap = OccupancyMap()
    omap._ensure(np.array([0.0, 4.0]), np.array([0.0, 4.0]))
    rows, cols = omap.cell(np.arange(1.0, 2.5, 0.01), np.full(150, 2.0))
    omap.logodds[rows, cols] = -2.0  # a free strip from x = 1.0 to 2.5 along y = 2
    answer = answer_free_space(omap, 1.0, 2.0, 0.0, "ahead")
    assert answer.answered and answer.bounded_by == "unknown"
    assert answer.distance == pytest.approx(1.5, abs=0.05) and "at least 1.5 meters" in answer.answer
    omap.logodds[rows[-1], cols[-1] + 1] = 2.0  # an obstacle right after the strip
    closed = answer_free_space(omap, 1.0, 2.0, 0.0, "ahead")
    assert closed.bounded_by == "obstacle" and closed.distance == pytest.approx(1.5, abs=0.05)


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


def test_the_detector_matches_one_full_image_mask_per_object(world: SimWorld) -> None:
    """Boxes, centroids and pixel counts are exact; medians from at most MAX_STAT_PIXELS pixels agree
    within a centimetre; asking for labels measures only those objects, the same way."""
    world.load("apt1-000005")
    categories = world.scene.instance_categories()
    detector = SimInstanceDetector()
    compared = 0
    for _ in range(12):
        frame = world.observe(instances=True)
        ids, counts = np.unique(frame.instance, return_counts=True)
        reference = {}
        for inst, count in zip(ids.tolist(), counts.tolist(), strict=True):
            label = categories.get(inst)
            if inst > 0 and label is not None and label not in STRUCTURE and count >= 60:
                mask = frame.instance == inst
                vs, us = np.nonzero(mask & np.isfinite(frame.depth) & (frame.depth > 0))
                reference[inst] = (label, (int(us.min()), int(vs.min()), int(us.max()), int(vs.max())),
                                   (float(us.mean()), float(vs.mean())), len(us), float(np.median(frame.depth[vs, us])))
        found = detector.detect(frame, categories)
        assert sorted(d.instance for d in found) == sorted(reference)
        for d in found:
            label, box, pixel, pixels, depth = reference[d.instance]
            assert (d.label, d.box, d.pixels) == (label, box, pixels)
            assert d.pixel == pytest.approx(pixel) and d.depth == pytest.approx(depth, abs=0.01)
            only = detector.detect(frame, categories, labels=[d.label])
            assert d in only and all(o.label == d.label for o in only)
            compared += 1
        world.act("turn", math.radians(30))
    assert compared >= 10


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

"""The occupancy map and the candidates, against the simulator's ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agentvln.services.perception.candidates import (CandidateConfig, Proposal, candidates_from_map, order_and_space,
                                                     select_candidates, visible_candidates)
from agentvln.services.perception.occupancy import FREE, OCCUPIED, MapConfig, OccupancyMap
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.world import SimWorld
from agentvln.shared.geometry import camera_pose, project_to_image
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame
from tests.perception.helpers import box_room, depth_points, explored_iou, scan, seen_pixel


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    yield w
    w.close()


@pytest.mark.parametrize("scene_id", ["apt1-000002", "apt1-000007", "apt1-000011", "apt1-500003"])
def test_map_agrees_with_true_navigability(world: SimWorld, scene_id: str) -> None:
    world.load(scene_id)
    omap = OccupancyMap()
    scan(world, omap)
    for _ in range(8):  # walk a little and look again
        world.act("forward", 0.5)
    scan(world, omap, turns=12)
    assert explored_iou(omap, world.grid) >= 0.9
    assert omap.explored().sum() * 0.05**2 > 8.0  # it saw a real area, not a sliver


def test_free_and_occupied_cells_match_geometry(world: SimWorld) -> None:
    scene = box_room(5.0, 4.0)
    world.use(scene, NavGrid(scene), 2.5, 2.0, 0.0)
    omap = OccupancyMap()
    scan(world, omap)
    classes = omap.classes()
    rows, cols = np.nonzero(classes == OCCUPIED)
    xs, ys = omap.center(rows, cols)
    near_wall = np.minimum.reduce([np.abs(xs - 0.05), np.abs(xs - 4.95), np.abs(ys - 0.05), np.abs(ys - 3.95)])
    assert (near_wall < 0.1).mean() > 0.97  # occupied cells are the walls
    rows, cols = np.nonzero(classes == FREE)
    xs, ys = omap.center(rows, cols)
    assert ((xs > 0) & (xs < 5) & (ys > 0) & (ys < 4)).all()  # nothing free outside the room


def test_noise_and_invalid_depth_do_not_corrupt_the_map(world: SimWorld) -> None:
    scene = box_room(5.0, 4.0)
    world.use(scene, NavGrid(scene), 2.5, 2.0, 0.3)
    frame = world.observe()
    clean = OccupancyMap()
    clean.integrate(frame)
    noisy = frame.model_copy(update={"depth": frame.depth.copy()})
    noisy.depth[::7, ::5] = np.nan
    noisy.depth[3::11, ::3] = np.inf
    noisy.depth[100:120, 200:260] = 0.0
    other = OccupancyMap()
    other.integrate(noisy)
    agree = (clean.classes() == other.classes()).mean()
    assert agree > 0.995
    rng = np.random.default_rng(0)
    jitter = OccupancyMap()
    for _ in range(10):  # depth noise (1 % of range): log-odds keep the map steady
        d = frame.depth * (1 + rng.normal(0, 0.01, frame.depth.shape)).astype(np.float32)
        jitter.integrate(frame.model_copy(update={"depth": d}))
    assert ((jitter.classes() == FREE) & (clean.classes() == OCCUPIED)).sum() < 20


def test_memory_is_bounded() -> None:
    omap = OccupancyMap(MapConfig(max_extent=20.0, chunk=4.0))
    omap._ensure(np.array([0.0, 1.0]), np.array([0.0, 1.0]))
    for far in (50.0, -80.0, 300.0):
        omap._ensure(np.array([far]), np.array([far]))
    assert max(omap.shape) * omap.config.resolution <= 20.0 + 1e-9


@pytest.mark.parametrize("scene_id", ["apt1-000002", "apt1-000005", "apt1-500001"])
def test_candidates_are_free_visible_and_reproject(world: SimWorld, scene_id: str) -> None:
    """Checked against the simulator, not against the code that made them: the true navigability
    grid says the point is free; the rendered depth says the camera sees that floor point at that pixel."""
    world.load(scene_id)
    omap = OccupancyMap()
    config = CandidateConfig()
    seen = 0
    for _ in range(12):
        frame = world.observe()
        omap.integrate(frame)
        candidates = candidates_from_map(omap, frame, config)
        assert len(candidates) <= config.max_candidates
        assert [c.id for c in candidates] == list(range(len(candidates)))
        for c in candidates:
            x, y, z = c.world
            assert world.grid.navigable[world.grid.cell_of(x, y)], c  # truly navigable for the robot's disc
            assert abs(z) < 0.02  # on the floor
            # Visible, not occluded: the depth rendered at the candidate's pixel back-projects onto the
            # candidate's floor point (an obstacle in front would give a nearer point off the floor).
            u, v = (int(round(p)) for p in c.pixel)
            _, _, at_pixel = depth_points(frame, u, v, 0)
            hit = at_pixel[0, 0]
            assert abs(hit[2]) < 0.03, (c, hit)
            assert math.hypot(hit[0] - frame.pose.position[0], hit[1] - frame.pose.position[1]) == \
                pytest.approx(c.distance, rel=0.05)
            # Re-projection: the pixel where the renderer shows that point is within 2 px of c.pixel.
            su, sv, gap = seen_pixel(frame, c.world, c.pixel)
            assert gap < 0.03 * c.distance and math.hypot(su - c.pixel[0], sv - c.pixel[1]) <= 2.0, (c, su, sv, gap)
            assert c.distance >= config.min_distance
        for a in candidates:
            for b in candidates:
                if a.id < b.id:
                    assert math.dist(a.world, b.world) >= config.min_spacing - 1e-9
        sources = [c.source for c in candidates]
        assert sources == sorted(sources, key=lambda s: s != "frontier")  # frontiers first
        seen += len(candidates)
        world.act("turn", math.radians(30))
    assert seen >= 12


def test_the_occlusion_test_rejects_a_candidate_behind_an_obstacle(world: SimWorld) -> None:
    """A fridge 2 m ahead: a floor point behind it projects into the image but is hidden; one before it is not."""
    scene = box_room(6.0, 4.0, furniture=[("fridge", 3.5, 2.0, 0)])
    world.use(scene, NavGrid(scene), 1.5, 2.0, 0.0)
    frame = world.observe()
    config = CandidateConfig()
    before, behind = Proposal(2.9, 2.0, "path", 0.0), Proposal(4.6, 2.0, "path", 0.0)
    proj = project_to_image(frame.intrinsics, frame.pose, np.array([[p.x, p.y, 0.0] for p in (before, behind)]))
    assert proj.in_image.all()  # both are in the field of view: only the depth can tell them apart
    kept = visible_candidates([before, behind], frame, 0.0, config)
    assert [c.world[:2] for c in kept] == [(2.9, 2.0)]
    assert visible_candidates([behind], frame, 0.0, config) == []
    # with the tolerance wider than the fridge-to-point gap, the hidden point would pass: the test is the depth
    loose = CandidateConfig(occlusion_tolerance=3.0)
    assert len(visible_candidates([behind], frame, 0.0, loose)) == 1


def test_a_fully_explored_room_still_offers_open_directions(world: SimWorld) -> None:
    scene = box_room(6.0, 4.0)
    world.use(scene, NavGrid(scene), 1.5, 2.0, 0.0)
    omap = OccupancyMap()
    scan(world, omap)
    frame = world.observe()
    candidates = candidates_from_map(omap, frame, CandidateConfig())
    assert candidates and all(c.source == "path" for c in candidates)
    assert max(c.distance for c in candidates) > 2.5  # toward the far wall, not just at the feet


def test_a_hidden_proposal_does_not_suppress_a_visible_one_within_the_spacing() -> None:
    """Visibility first (the official order): a long frontier behind a wall 2 m ahead, 0.4 m from a shorter one
    in front of it, used to win the spacing and then be dropped as hidden, taking the visible one with it."""
    k = CameraIntrinsics.from_hfov(64, 48, 110.0)
    frame = RGBDFrame(seq=1, stamp=0.0, intrinsics=k, pose=camera_pose(Pose.from_planar(0.0, 0.0, 0.0), 1.25),
                      rgb=np.zeros((48, 64, 3), np.uint8), depth=np.full((48, 64), 2.0, np.float32))
    config = CandidateConfig()
    hidden, visible = Proposal(2.3, 0.0, "frontier", length=3.0), Proposal(1.9, 0.05, "frontier", length=1.0)
    assert math.dist((hidden.x, hidden.y), (visible.x, visible.y)) < config.min_spacing
    assert visible_candidates(order_and_space([hidden, visible], (0.0, 0.0), config), frame, 0.0, config) == []  # old
    (kept,) = select_candidates([hidden, visible], frame, 0.0, (0.0, 0.0), config)
    assert kept.world[:2] == (1.9, 0.05) and kept.id == 0

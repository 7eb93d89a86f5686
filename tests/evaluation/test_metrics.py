"""The metrics against cases worked out by hand."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agentvln.evaluation.metrics import dedupe, densify, dtw, episode_metrics, ndtw, path_length, summarize


def test_dtw_by_hand() -> None:
    # a = (0,0) (1,0) (2,0); b = (0,1) (2,1): best warping (0,0)-(0,1), (1,0)-(0,1) or (2,1), (2,0)-(2,1)
    # costs 1 + sqrt(2) + 1
    assert dtw([(0, 0), (1, 0), (2, 0)], [(0, 1), (2, 1)]) == pytest.approx(2 + math.sqrt(2))
    assert dtw([(0, 0)], [(3, 4)]) == pytest.approx(5.0)
    assert dtw([(0, 0), (1, 0)], [(0, 0), (1, 0)]) == 0.0


def test_ndtw_and_duplicates() -> None:
    ref = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]
    assert ndtw(ref, ref) == 1.0
    # turning in place repeats positions: they add nothing
    assert ndtw([(0, 0), (0, 0), (1, 0), (1, 0), (2, 0)], ref) == 1.0
    # one metre off along the whole path: DTW = 3 (three matched pairs), nDTW = exp(-3 / (3 * 3))
    assert ndtw([(0, 1), (1, 1), (2, 1)], ref) == pytest.approx(math.exp(-1 / 3))
    assert dedupe([(0, 0), (0, 0), (1, 1)]) == [(0.0, 0.0), (1.0, 1.0)]


def test_the_reference_is_densified_to_the_forward_step() -> None:
    assert densify([(0, 0), (1, 0)]) == [(0, 0), (0.25, 0), (0.5, 0), (0.75, 0), (1, 0)]
    assert densify([(0, 0), (0.1, 0), (0.1, 0)]) == [(0.0, 0.0), (0.1, 0.0)]
    # walking the reference exactly, step by step, gives nDTW 1 even though R2R's waypoints are 2 m apart
    walk = [(x * 0.25, 0.0) for x in range(17)]
    m = episode_metrics(trajectory=walk, geodesics=[4 - x * 0.25 for x in range(17)], goal=(4.0, 0.0),
                        reference=[(0, 0), (2, 0), (4, 0)], shortest=4.0, stopped=True, final_geodesic=0.0)
    assert m.ndtw == pytest.approx(1.0) and m.sdtw == pytest.approx(1.0)


def test_a_successful_episode() -> None:
    # start (0,0), goal (6,0); the agent walks 0 -> 4 -> 4,2 -> 5,2 and stops 1.0+ m off (geodesic given)
    traj = [(0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (5.0, 2.0)]
    geo = [6.0, 2.0, 2.9, 2.2]
    m = episode_metrics(trajectory=traj, geodesics=geo, goal=(6.0, 0.0), reference=[(0, 0), (3, 0), (6, 0)],
                        shortest=6.0, stopped=True, final_geodesic=2.2)
    assert m.path_length == pytest.approx(7.0)
    assert (m.ne, m.sr, m.os) == (2.2, 1.0, 1.0)
    assert m.spl == pytest.approx(6.0 / 7.0)
    assert m.official_spl == pytest.approx(6.0 / 7.0)  # reference length 6 too
    assert m.official_os == 1.0  # Euclidean min: (4,0) is 2 m from the goal
    assert m.sdtw == pytest.approx(m.ndtw) and 0 < m.ndtw < 1


def test_oracle_success_without_success_and_the_official_variants_differ() -> None:
    # passes 2.5 m (geodesic) from the goal, then wanders off and stops 5 m away
    traj = [(0.0, 0.0), (3.5, 0.0), (0.0, 0.0)]
    m = episode_metrics(trajectory=traj, geodesics=[6.0, 2.5, 6.0], goal=(6.0, 0.0), reference=[(0, 0), (0, 5), (6, 5)],
                        shortest=6.0, stopped=True, final_geodesic=6.0)
    assert (m.sr, m.os, m.spl, m.sdtw) == (0.0, 1.0, 0.0, 0.0)
    # a wall: geodesic 3.5 at (2.9, 0), but Euclidean only 2.9 from the goal at (5.8, 0)
    m2 = episode_metrics(trajectory=[(0.0, 0.0), (2.9, 0.0)], geodesics=[6.0, 3.5], goal=(5.8, 0.0), reference=[],
                         shortest=6.0, stopped=False, final_geodesic=3.5)
    assert (m2.os, m2.official_os) == (0.0, 1.0)
    # the official SPL divides by the reference path (16 m here) instead of the geodesic (6 m)
    m3 = episode_metrics(trajectory=[(0.0, 0.0), (0.0, 5.0), (6.0, 5.0), (6.0, 1.0)], geodesics=[6.0, 8.0, 4.0, 1.0],
                         goal=(6.0, 0.0), reference=[(0, 0), (0, 5), (6, 5), (6, 0)], shortest=6.0, stopped=True,
                         final_geodesic=1.0)
    assert m3.spl == pytest.approx(6.0 / 15.0) and m3.official_spl == pytest.approx(16.0 / 16.0)


def test_no_stop_is_no_success_and_the_boundary_is_strict() -> None:
    base = dict(trajectory=[(0.0, 0.0), (1.0, 0.0)], geodesics=[4.0, 3.0], goal=(4.0, 0.0), reference=[(0, 0), (4, 0)],
                shortest=4.0)
    assert episode_metrics(**base, stopped=False, final_geodesic=1.0).sr == 0.0
    at_edge = episode_metrics(**base, stopped=True, final_geodesic=3.0)
    assert (at_edge.sr, at_edge.os) == (0.0, 0.0)  # habitat-lab: distance < 3 m
    with pytest.raises(ValueError):
        episode_metrics(**{**base, "geodesics": [1.0]}, stopped=True, final_geodesic=1.0)


def test_summary_means() -> None:
    base = dict(trajectory=[(0.0, 0.0), (1.0, 0.0)], geodesics=[2.0, 1.0], goal=(2.0, 0.0), reference=[(0, 0), (2, 0)],
                shortest=2.0)
    a = episode_metrics(**base, stopped=True, final_geodesic=1.0)
    b = episode_metrics(**base, stopped=False, final_geodesic=1.0)
    s = summarize([a, b])
    assert s["episodes"] == 2 and s["sr"] == 0.5 and s["os"] == 1.0
    assert summarize([]) == {"episodes": 0}


points = st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=12)


@given(points, points)
def test_dtw_properties(a: list, b: list) -> None:
    assert dtw(a, b) == pytest.approx(dtw(b, a), rel=1e-9, abs=1e-9)
    assert dtw(a, a) == 0.0
    assert 0.0 < ndtw(a, b) <= 1.0
    assert path_length(a) >= 0


def test_rxr_ce_episodes_are_accepted(tmp_path) -> None:  # noqa: ANN001
    """RxR-CE's extra fields (language, timed instructions, ...) are kept, not required."""
    import json

    from agentvln.services.sim.episodes import load_episodes

    rxr = {"episodes": [{
        "episode_id": "1", "trajectory_id": 4, "scene_id": "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb",
        "start_position": [1.0, 0.1, 2.0], "start_rotation": [0, 0.7, 0, 0.7],
        "goals": [{"position": [3.0, 0.1, 5.0], "radius": 3.0}], "reference_path": [[1, 0.1, 2], [3, 0.1, 5]],
        "instruction": {"instruction_id": "7", "instruction_text": "Walk to the stairs.", "language": "en-US",
                        "annotator_id": "2", "edit_distance": 0.1, "timed_instruction": [{"word": "Walk"}]},
        "info": {"geodesic_distance": 3.6}}]}
    path = tmp_path / "rxr.json"
    path.write_text(json.dumps(rxr))
    (ep,) = load_episodes(path)
    assert ep.scene_key == "zsNo4HB9uLZ" and ep.instruction.instruction_text == "Walk to the stairs."
    assert ep.goal == (3.0, -5.0) and len(ep.reference) == 2

"""The sample plan: ranks disjoint, epochs covered, a global batch that does not depend on the
process count, resumes that continue, and a co-training draw at the asked fraction."""

from __future__ import annotations

from collections import Counter

import pytest

from agentvln.training.sampling import SamplePlan


def _global(plan: SamplePlan, start: int, stop: int, world: int) -> list[list[int]]:
    """Per step, the union of every rank's indices (in rank order)."""
    ranks = [dict(plan.steps(start, stop, r, world)) for r in range(world)]
    return [sorted(i for r in ranks for i in r[s]) for s in range(start, stop)]


@pytest.mark.parametrize("world", [1, 2, 4])
def test_ranks_see_disjoint_samples_that_cover_each_epoch(world: int) -> None:
    plan = SamplePlan(n_nav=24, batch_size=8, seed=3)
    ranks = [dict(plan.steps(0, 6, r, world)) for r in range(world)]
    for s in range(6):
        seen = [i for r in ranks for i in r[s]]
        assert all(len(r[s]) == 8 // world for r in ranks)
        assert len(set(seen)) == 8  # disjoint across ranks
    for epoch in (range(0, 3), range(3, 6)):
        assert sorted(i for s in epoch for r in ranks for i in r[s]) == list(range(24))


def test_the_global_batch_does_not_depend_on_the_process_count() -> None:
    plan = SamplePlan(n_nav=10, batch_size=4, seed=1)  # 4 does not divide 10: steps straddle epochs
    assert _global(plan, 0, 9, 1) == _global(plan, 0, 9, 2) == _global(plan, 0, 9, 4)
    assert Counter(i for b in _global(plan, 0, 5, 2) for i in b) == Counter({i: 2 for i in range(10)})


def test_a_resume_continues_where_the_run_stopped_with_any_process_count() -> None:
    plan = SamplePlan(n_nav=12, batch_size=4, seed=7)
    whole = _global(plan, 0, 6, 2)
    assert _global(plan, 0, 2, 2) + _global(plan, 2, 6, 2) == whole
    assert _global(plan, 0, 2, 2) + _global(plan, 2, 6, 4) == whole


def test_the_order_is_seeded() -> None:
    a, b = SamplePlan(n_nav=30, batch_size=1, seed=0), SamplePlan(n_nav=30, batch_size=1, seed=1)
    assert a.epoch(0) == SamplePlan(n_nav=30, batch_size=1, seed=0).epoch(0)
    assert a.epoch(0) != b.epoch(0) and a.epoch(0) != a.epoch(1)


def test_a_batch_that_does_not_split_over_the_processes_is_refused() -> None:
    with pytest.raises(ValueError, match="does not split over 3"):
        next(SamplePlan(n_nav=8, batch_size=4).steps(0, 1, 0, 3))


def test_cotraining_takes_its_fraction_of_each_epoch_without_repeats_until_exhausted() -> None:
    plan = SamplePlan(n_nav=30, n_cotrain=25, cotrain_ratio=0.25, batch_size=5, seed=2)
    assert plan.cotrain_per_epoch() == 10 and plan.epoch_size() == 40  # 10 / 40 = 0.25
    epochs = [plan.epoch(e) for e in range(5)]
    for order in epochs:
        assert sorted(i for i in order if i < 30) == list(range(30))
        assert sum(i >= 30 for i in order) == 10
    drawn = [i - 30 for order in epochs for i in order if i >= 30]
    assert sorted(drawn[:20]) == sorted(set(drawn[:20]))  # epochs 0-1: 20 distinct of 25
    assert Counter(drawn) == Counter({i: 2 for i in range(25)})  # 50 draws: every sample exactly twice
    assert plan.total_steps(1) == 8


def test_without_a_ratio_the_whole_cotraining_set_joins_each_epoch() -> None:
    plan = SamplePlan(n_nav=6, n_cotrain=4, batch_size=2)
    assert sorted(plan.epoch(0)) == list(range(10)) and plan.total_steps(3) == 15
    with pytest.raises(ValueError, match="needs co-training samples"):
        SamplePlan(n_nav=6, cotrain_ratio=0.5, batch_size=2)

"""Which samples each rank trains on at each optimizer step: a pure function of the step.

The run is one global stream of sample indices, epoch after epoch, each epoch a seeded shuffle of
the navigation samples plus that epoch's draw of co-training samples. Optimizer step ``s`` consumes
stream positions ``s*B .. s*B+B-1`` (``B`` the global batch); rank ``r`` of ``N`` takes every
``N``-th of them starting at ``r``. So the ranks of one step see disjoint samples, the steps of an
epoch cover it exactly once (when ``B`` divides it), the global batch does not depend on ``N``,
and a resume at step ``s`` (with any ``N``) continues where the run left off: nothing is stored
but the step.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

from pydantic import BaseModel, Field, model_validator


class SamplePlan(BaseModel):
    """Index space: ``0 .. n_nav-1`` navigation samples, ``n_nav .. n_nav+n_cotrain-1`` co-training."""

    n_nav: int = Field(ge=1)
    n_cotrain: int = Field(default=0, ge=0)
    cotrain_ratio: float | None = Field(default=None, ge=0, lt=1,
                                        description="fraction of each epoch; None: the whole co-training set")
    batch_size: int = Field(ge=1, description="global: samples per optimizer step over all ranks")
    seed: int = 0

    @model_validator(mode="after")
    def _ratio_needs_data(self) -> SamplePlan:
        if self.cotrain_ratio and not self.n_cotrain:
            raise ValueError("a co-training ratio needs co-training samples")
        return self

    def cotrain_per_epoch(self) -> int:
        """``m`` with ``m / (n_nav + m) = ratio`` (rounded), or the whole co-training set."""
        if not self.n_cotrain:
            return 0
        if self.cotrain_ratio is None:
            return self.n_cotrain
        return round(self.cotrain_ratio * self.n_nav / (1 - self.cotrain_ratio))

    def epoch_size(self) -> int:
        return self.n_nav + self.cotrain_per_epoch()

    def total_steps(self, epochs: float) -> int:
        return max(1, math.ceil(self.epoch_size() * epochs / self.batch_size))

    def epoch(self, e: int) -> list[int]:
        """Epoch ``e``'s order: its navigation samples and co-training draw, shuffled by ``(seed, e)``."""
        order = list(range(self.n_nav)) + [self.n_nav + i for i in self._cotrain_draw(e)]
        random.Random(f"{self.seed}/epoch/{e}").shuffle(order)
        return order

    def _cotrain_draw(self, e: int) -> list[int]:
        """Successive epochs take successive slices of a stream of seeded permutations of the co-training
        set, so a large set is walked through without repeats before any sample comes back."""
        m = self.cotrain_per_epoch()
        if not m:
            return []
        start, stop = e * m, (e + 1) * m
        drawn: list[int] = []
        for cycle in range(start // self.n_cotrain, (stop - 1) // self.n_cotrain + 1):
            perm = list(range(self.n_cotrain))
            random.Random(f"{self.seed}/cotrain/{cycle}").shuffle(perm)
            base = cycle * self.n_cotrain
            drawn += perm[max(start - base, 0):min(stop - base, self.n_cotrain)]
        return drawn

    def steps(self, start: int, stop: int, rank: int = 0, world: int = 1) -> Iterator[tuple[int, list[int]]]:
        """``(step, this rank's indices)`` for optimizer steps ``start .. stop-1``."""
        if self.batch_size % world:
            raise ValueError(f"the batch of {self.batch_size} does not split over {world} processes")
        size = self.epoch_size()
        e, order = -1, []
        for step in range(start, stop):
            positions = range(step * self.batch_size + rank, (step + 1) * self.batch_size, world)
            out = []
            for p in positions:
                if p // size != e:
                    e = p // size
                    order = self.epoch(e)
                out.append(order[p % size])
            yield step, out

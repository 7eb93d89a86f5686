"""VLN-CE episode metrics, and the official AgentVLN variants kept apart and labelled.

VLN-CE (Krantz et al. 2020; habitat-lab measures) with success distance d = 3 m:

- NE: geodesic distance from the final position to the goal.
- SR: the agent stopped and NE < d.
- OS: the smallest geodesic distance to the goal along the trajectory < d.
- SPL: SR * L* / max(L*, L), L* the geodesic start-goal distance, L the length travelled.
- nDTW: exp(-DTW(P, R) / (|R| * d)), exact DTW with Euclidean point cost; P the positions with
  consecutive duplicates dropped, R the reference path densified to one point per 0.25 m. VLN-CE
  compares against the per-step ground-truth locations (its ``*_gt.json`` "locations"), not the
  sparse R2R waypoints (2 m apart); densifying the reference stands in for those.
- SDTW: SR * nDTW.

The official AgentVLN evaluation differs (docs/benchmarks.md): its OS uses the Euclidean distance
and its SPL takes L* as the reference path's length. Those are ``official_os`` / ``official_spl``.
Strict ``<`` follows habitat-lab's Success and OracleSuccess.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, Field

from agentvln.shared.geometry import path_length, subdivide

__all__ = ["EpisodeMetrics", "densify", "dedupe", "dtw", "episode_metrics", "ndtw", "path_length", "summarize"]

SUCCESS_DISTANCE = 3.0
REFERENCE_SPACING = 0.25  # the forward step: what a per-step ground-truth trajectory would hold
Point = tuple[float, float]


class EpisodeMetrics(BaseModel):
    ne: float = Field(description="navigation error: final geodesic distance to the goal, metres")
    sr: float = Field(description="success: stopped within the success distance (0 or 1)")
    os: float = Field(description="oracle success: came within the success distance at some point")
    spl: float
    ndtw: float
    sdtw: float
    path_length: float
    official_os: float = Field(description="AgentVLN's OS: Euclidean distance along the trajectory")
    official_spl: float = Field(description="AgentVLN's SPL: L* = the reference path's length")


def dedupe(points: Sequence[Point], tol: float = 1e-6) -> list[Point]:
    """Consecutive repeats dropped (turning in place adds no DTW cost, as in VLN-CE's NDTW)."""
    out: list[Point] = []
    for p in points:
        if not out or math.dist(out[-1], p) > tol:
            out.append((float(p[0]), float(p[1])))
    return out


def dtw(a: Sequence[Point], b: Sequence[Point]) -> float:
    """Exact dynamic time warping, summing Euclidean distances of matched points (O(|a| |b|))."""
    if not a or not b:
        return math.inf
    pa, pb = np.asarray(a, float), np.asarray(b, float)
    cost = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    acc = np.full((len(pa) + 1, len(pb) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(pa) + 1):
        row, prev = acc[i], acc[i - 1]
        c = cost[i - 1]
        for j in range(1, len(pb) + 1):
            row[j] = c[j - 1] + min(prev[j], row[j - 1], prev[j - 1])
    return float(acc[-1, -1])


def densify(points: Sequence[Point], spacing: float = REFERENCE_SPACING) -> list[Point]:
    """The polyline without repeats, with points inserted so no gap exceeds ``spacing`` (vertices kept)."""
    return subdivide(dedupe(points), spacing, tolerance=1e-9)


def ndtw(trajectory: Sequence[Point], reference: Sequence[Point], d: float = SUCCESS_DISTANCE) -> float:
    ref = dedupe(reference)
    if not ref:
        return 0.0
    return float(math.exp(-dtw(dedupe(trajectory), ref) / (len(ref) * d)))


def episode_metrics(*, trajectory: Sequence[Point], geodesics: Sequence[float | None], goal: Point,
                    reference: Sequence[Point], shortest: float, stopped: bool, final_geodesic: float,
                    d: float = SUCCESS_DISTANCE) -> EpisodeMetrics:
    """All metrics of one episode.

    ``trajectory`` is every position from the start to the end, ``geodesics`` the geodesic
    distance to the goal of each (None where unreachable), ``shortest`` the geodesic start-goal
    distance, ``stopped`` whether the agent called STOP (a budget or a failure is not a stop).
    """
    if len(trajectory) != len(geodesics):
        raise ValueError("one geodesic distance per trajectory point")
    travelled = path_length(trajectory)
    success = float(stopped and final_geodesic < d)
    finite = [g for g in geodesics if g is not None and math.isfinite(g)]
    oracle = float(bool(finite) and min(finite) < d)
    euclid = min((math.dist(p, goal) for p in trajectory), default=math.inf)
    ref_len = path_length(reference) if len(reference) >= 2 else shortest
    n = ndtw(trajectory, densify(reference), d) if reference else 0.0
    return EpisodeMetrics(
        ne=final_geodesic, sr=success, os=oracle,
        spl=success * shortest / max(shortest, travelled) if shortest > 0 else success,
        ndtw=n, sdtw=success * n, path_length=travelled,
        official_os=float(euclid < d),
        official_spl=success * ref_len / max(ref_len, travelled) if ref_len > 0 else success)


def summarize(records: Sequence[EpisodeMetrics]) -> dict[str, float]:
    """Means over episodes (and the count)."""
    if not records:
        return {"episodes": 0}
    fields = list(EpisodeMetrics.model_fields)
    out: dict[str, float] = {"episodes": len(records)}
    for f in fields:
        out[f] = float(np.mean([getattr(r, f) for r in records]))
    return out

"""Global planning on a 400 x 400 costmap: pyastar2d (the planner's choice) against the references,
and the full cost of one replan, costmap fetch from perception included.

    .venv/bin/python benchmarks/planner.py             # in-process parts only
    .venv/bin/python benchmarks/planner.py --zenoh     # and the real map call over a router

The costmap is a generated apartment's true navigability at 5 cm, tiled 2 x 2 and cropped to
400 x 400 cells (20 m x 20 m), with openings between the tiles; start and goal are the farthest pair
of the largest free region. References in the same run: scikit-fmm (the fast marching method, the
library the issue names beside pyastar2d: `pip install -e '.[bench]'`), SciPy's Dijkstra on the
8-connected grid graph (exact, C), and a plain heapq A* in Python.

Per replan, `navigate` fetches perception's `map` (perception: classify the log-odds grid, distance
transform, costmap, msgpack) and plans on it (planner: decode, A* weights with keep-out zones, A*,
smoothing). Both halves are timed in-process on a 400 x 400 perception map made from the same
costmap; with --zenoh also end to end: a router, perception's real `map` skill served by
`agentvln serve` over that map, and the planner's own `_grid` + `_plan` calling it.
Target (issue #5): a global plan <= 10 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import heapq
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agentvln.services.planner.search import Grid, KeepOut, astar, smooth, weights  # noqa: E402
from agentvln.services.sim.generator import generate  # noqa: E402
from agentvln.services.sim.navigation import NavGrid  # noqa: E402
from benchmarks.timing import median_ms  # noqa: E402


def costmap() -> np.ndarray:
    nav = NavGrid(generate(6)).navigable
    tile = np.zeros((200, 200), bool)
    h, w = min(200, nav.shape[0]), min(200, nav.shape[1])
    tile[:h, :w] = nav[:h, :w]
    big = np.block([[tile, tile], [tile, tile]])
    big[:, 190:210] = big[:, 190:210] | (big[:, 185:186] & big[:, 215:216])  # openings between tiles
    big[190:210, :] = big[190:210, :] | (big[185:186, :] & big[215:216, :])
    return np.where(big, 0, 254).astype(np.uint8)


def python_astar(w: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    h, wd = w.shape
    best = {start: 0.0}
    queue = [(0.0, 0.0, start)]
    steps = [(dr, dc, math.hypot(dr, dc)) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    while queue:
        _, g, cell = heapq.heappop(queue)
        if cell == goal:
            return g
        if g > best.get(cell, math.inf):
            continue
        for dr, dc, step in steps:
            r, c = cell[0] + dr, cell[1] + dc
            if 0 <= r < h and 0 <= c < wd and math.isfinite(w[r, c]):
                ng = g + step * w[r, c]
                if ng < best.get((r, c), math.inf):
                    best[(r, c)] = ng
                    heapq.heappush(queue, (ng + math.dist((r, c), goal), ng, (r, c)))
    return math.inf


def scipy_graph(w: np.ndarray) -> tuple[csr_matrix, np.ndarray]:
    ok = np.isfinite(w)
    index = np.full(w.shape, -1)
    index[ok] = np.arange(ok.sum())
    r, c = np.nonzero(ok)
    src, dst, cost = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        rr, cc = r + dr, c + dc
        inside = (rr < w.shape[0]) & (cc >= 0) & (cc < w.shape[1])
        good = inside.copy()
        good[inside] = ok[rr[inside], cc[inside]]
        src.append(index[r[good], c[good]])
        dst.append(index[rr[good], cc[good]])
        cost.append(np.full(good.sum(), math.hypot(dr, dc)))
    n = int(ok.sum())
    g = csr_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n))
    return g, index


def fmm_plan(w: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> tuple[float, list[tuple[int, int]]]:
    """scikit-fmm: the travel-time field from the goal (speed 1 / weight, impassable cells masked),
    then steepest descent from the start to read the path off it: (geodesic in cells, path cells)."""
    import skfmm

    phi = np.ones(w.shape)
    phi[goal] = -1.0
    blocked = ~np.isfinite(w)
    speed = np.where(blocked, 1.0, 1.0 / np.where(blocked, 1.0, w))
    field = skfmm.travel_time(np.ma.MaskedArray(phi, blocked), speed, dx=1.0)
    t = np.ma.filled(field, np.inf)
    path, cell = [start], start
    h, wd = t.shape
    for _ in range(h * wd):
        if cell == goal or t[cell] <= t[goal] + 1.0:
            break
        r, c = cell
        r0, r1, c0, c1 = max(r - 1, 0), min(r + 2, h), max(c - 1, 0), min(c + 2, wd)
        k = int(np.argmin(t[r0:r1, c0:c1]))
        nxt = (r0 + k // (c1 - c0), c0 + k % (c1 - c0))
        if t[nxt] >= t[cell]:
            break  # a local minimum (does not happen on a travel-time field)
        path.append(nxt)
        cell = nxt
    path.append(goal)
    return float(t[start]), path


def length(cells: list[tuple[int, int]]) -> float:
    return float(sum(math.dist(a, b) for a, b in zip(cells, cells[1:], strict=False)))


# -- perception's half of a replan ------------------------------------------------------------------------

def perception_map(cost: np.ndarray):  # noqa: ANN201 - an OccupancyMap
    """A perception occupancy map of the same apartment, 400 x 400 cells, all explored: occupied where
    the costmap's lethal cells are more than the robot radius from free ones (the costmap is the disc's
    navigability, already grown by the radius), free elsewhere."""
    from agentvln.services.perception.occupancy import MapConfig, OccupancyMap

    m = OccupancyMap(MapConfig(resolution=0.05))
    occupied = ndimage.distance_transform_edt(cost == 254) * 0.05 > 0.18
    m.logodds = np.where(occupied, 2.0, -2.0).astype(np.float32)
    m.origin, m.frames, m.updated_at = (0.0, 0.0), 1, time.time()
    return m


def map_reply(m, radius: float = 0.18, margin: float = 0.1) -> bytes:  # noqa: ANN001
    """What perception's `map` skill does for {"raw": true, "png": false}: classes, distance transform,
    costmap, the reply model, msgpack."""
    from agentvln.services.perception.occupancy import UNKNOWN
    from agentvln.services.perception.skills import MapResult, costmap
    from agentvln.shared.codec import Encoding, encode

    classes = m.classes()
    clearance = m.clearance(classes)
    result = MapResult(resolution=m.config.resolution, origin=m.origin, shape=classes.shape, grid=classes,
                       costmap=costmap(classes, clearance, radius, margin), png=None,
                       explored_m2=float((classes != UNKNOWN).sum()) * m.config.resolution ** 2, frames=m.frames,
                       updated_at=m.updated_at)
    return encode(result, Encoding.MSGPACK)


class _Perception:
    """The planner's seam to perception (``state.perception``), answered from bytes or a live client."""

    def __init__(self, settings: Any, reply: bytes | None = None, client: Any = None) -> None:
        self.settings, self.reply, self.client = settings, reply, client

    async def perception(self, skill: str, request: dict[str, Any], timeout: float = 10.0) -> Any:
        from agentvln.shared.codec import Encoding, decode

        if self.client is not None:
            return await self.client.call(f"perception/{skill}", request, timeout=timeout)
        return decode(self.reply, Encoding.MSGPACK)


def keepout_zones(grid: Grid, path: list[tuple[int, int]], settings: Any) -> list[list[tuple[float, float]]]:
    """Two 0.4 m square zones on the A* route (at a third and two thirds), each moved along it until
    the route can still get around it."""
    from agentvln.services.planner.skills import _plan

    zones: list[list[tuple[float, float]]] = []
    start, goal = grid.center(*path[0]), grid.center(*path[-1])
    for fraction in (1 / 3, 2 / 3):
        for shift in range(0, len(path) // 6, 5):
            x, y = grid.center(*path[int(fraction * len(path)) + shift])
            zone = [(x - 0.2, y - 0.2), (x + 0.2, y - 0.2), (x + 0.2, y + 0.2), (x - 0.2, y + 0.2)]
            state = SimpleNamespace(settings=settings, keepout=KeepOut([*zones, zone], 0.18, 0.1))
            if isinstance(_plan(state, grid, start, goal, False), list):  # type: ignore[arg-type]
                zones.append(zone)
                break
    assert len(zones) == 2, "no place for the benchmark's keep-out zones"
    return zones


def replan_state(settings: Any, zones: KeepOut, reply: bytes | None = None, client: Any = None) -> Any:
    return SimpleNamespace(settings=settings, keepout=zones,
                           perception=_Perception(settings, reply, client).perception)


# -- the same over Zenoh: perception's real `map` skill, served --------------------------------------------

@contextlib.asynccontextmanager
async def _bench_lifespan(settings: Any, session: Any) -> AsyncIterator[Any]:
    from agentvln.services.perception.state import PerceptionState

    state = PerceptionState(settings, None)
    state.map = perception_map(costmap())
    yield state


def _service() -> Any:
    from agentvln.services.perception.settings import PerceptionSettings
    from agentvln.services.perception.skills import skills
    from agentvln.shared.service import Service

    return Service(name="perception", skills=skills, settings=PerceptionSettings, lifespan=_bench_lifespan,
                   description="perception's skills over a fixed 400 x 400 map (benchmark)")


def __getattr__(name: str) -> Any:  # `agentvln serve benchmarks/planner.py:SERVICE`, built only when asked for
    if name == "SERVICE":
        return _service()
    raise AttributeError(name)


async def zenoh_replans(endpoint: str, n: int, start_xy: tuple[float, float], goal_xy: tuple[float, float],
                        zones: KeepOut) -> tuple[float, float]:
    """Median ms of the real map call (the planner's `_grid`), and of `_grid` + `_plan`."""
    from agentvln.services.planner.settings import PlannerSettings
    from agentvln.services.planner.skills import _grid, _plan
    from agentvln.shared.config import ZenohSettings
    from agentvln.shared.skills import SkillClient
    from agentvln.shared.zenoh_session import open_session

    zs = ZenohSettings(zenoh_connect=[endpoint], robot="bench", zenoh_connect_retry=True)
    session = open_session(zs)
    try:
        client = SkillClient(session, zs.keys)
        for _ in range(100):
            with contextlib.suppress(Exception):
                await client.call("perception/map", {"png": False}, timeout=2)
                break
            await asyncio.sleep(0.2)
        state = replan_state(PlannerSettings(), zones, client=client)
        fetch, full = [], []
        for _ in range(n):
            t = time.perf_counter()
            grid = await _grid(state)  # type: ignore[arg-type]
            fetch.append(time.perf_counter() - t)
            t = time.perf_counter()
            grid = await _grid(state)  # type: ignore[arg-type]
            path = _plan(state, grid, start_xy, goal_xy, False)  # type: ignore[arg-type]
            full.append(time.perf_counter() - t)
            assert isinstance(path, list), (path, grid.cost.shape, grid.origin)
        return float(np.median(fetch) * 1e3), float(np.median(full) * 1e3)
    finally:
        session.close()


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def run_zenoh(n: int, start_xy: tuple[float, float], goal_xy: tuple[float, float], zones: KeepOut) -> tuple[float, float]:
    agentvln = str(Path(sys.executable).parent / "agentvln")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "AGENTVLN_ZENOH_CONNECT": endpoint, "AGENTVLN_ROBOT": "bench", "AGENTVLN_LOG_LEVEL": "WARNING"}
    procs = [subprocess.Popen([agentvln, "router", "--listen", endpoint], env=env)]
    try:
        time.sleep(1.0)
        procs.append(subprocess.Popen([agentvln, "serve", f"{Path(__file__).resolve()}:SERVICE"], env=env))
        return asyncio.run(zenoh_replans(endpoint, n, start_xy, goal_xy, zones))
    finally:
        for proc in reversed(procs):  # only the processes started here, by their handles
            proc.terminate()
        for proc in procs:
            proc.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--zenoh", action="store_true", help="also time the map call over a router")
    parser.add_argument("--calls", type=int, default=30, help="map calls over Zenoh")
    args = parser.parse_args()

    cost = costmap()
    grid = Grid(cost=cost, resolution=0.05, origin=(0.0, 0.0))
    w = weights(grid, allow_unknown=False)
    labels, count = ndimage.label(np.isfinite(w), structure=np.ones((3, 3)))
    largest = np.argmax(np.bincount(labels.ravel())[1:]) + 1
    free = np.argwhere(labels == largest)
    start = tuple(int(v) for v in free[0])
    goal = tuple(int(v) for v in free[np.argmax(np.hypot(*(free - free[0]).T))])
    path = astar(w, start, goal)
    assert path is not None
    t_astar = median_ms(lambda: astar(w, start, goal), 20)
    t_plan = median_ms(lambda: smooth(astar(w, start, goal), w), 20)
    t_weights = median_ms(lambda: weights(grid, allow_unknown=False), 20)
    graph, index = scipy_graph(w)
    t_dijkstra = median_ms(lambda: dijkstra(graph, directed=False, indices=int(index[start])), 5)
    t_python = median_ms(lambda: python_astar(w, start, goal), 1)
    smoothed = smooth(path, w)
    print(f"global plan on a {cost.shape[0]}x{cost.shape[1]} costmap ({platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}); path of {len(path)} cells, {len(smoothed)} after smoothing, "
          f"{length(smoothed) * 0.05:.2f} m")
    print(f"pyastar2d A*                      {t_astar:8.2f} ms")
    print(f"pyastar2d A* + smoothing          {t_plan:8.2f} ms (target <= 10)")
    print(f"costmap -> weights (per replan)   {t_weights:8.2f} ms")
    try:
        import skfmm

        geodesic, fmm_cells = fmm_plan(w, start, goal)
        phi = np.ones(w.shape)
        phi[goal] = -1.0
        masked = np.ma.MaskedArray(phi, ~np.isfinite(w))
        t_fmm_field = median_ms(lambda: skfmm.travel_time(masked, np.ones(w.shape), dx=1.0), 5)
        t_fmm = median_ms(lambda: fmm_plan(w, start, goal), 5)
        print(f"scikit-fmm {getattr(skfmm, '__version__', '?')} travel-time field  {t_fmm_field:8.2f} ms  "
              f"x{t_fmm_field / t_plan:.1f} A* + smoothing")
        print(f"scikit-fmm field + descent path   {t_fmm:8.2f} ms  x{t_fmm / t_plan:.1f} A* + smoothing; geodesic "
              f"{geodesic * 0.05:.2f} m (A* + smoothing {length(smoothed) * 0.05:.2f} m, descent path "
              f"{length(fmm_cells) * 0.05:.2f} m)")
    except ImportError:
        print("scikit-fmm                        not installed: pip install -e '.[bench]'")
    print(f"scipy Dijkstra (8-connected, C)   {t_dijkstra:8.2f} ms  x{t_dijkstra / t_astar:.1f} pyastar2d")
    print(f"heapq A* in Python                {t_python:8.1f} ms  x{t_python / t_astar:.0f} pyastar2d")

    # one replan, both halves in-process, with two keep-out zones configured
    from agentvln.services.planner.settings import PlannerSettings
    from agentvln.services.planner.skills import _grid, _plan

    settings = PlannerSettings()
    polygons = keepout_zones(grid, path, settings)
    zones = KeepOut(polygons, settings.robot_radius, settings.keepout_margin)
    start_xy, goal_xy = grid.center(*start), grid.center(*goal)
    omap = perception_map(cost)
    t_classes = median_ms(omap.classes, 20)
    classes = omap.classes()
    t_clearance = median_ms(lambda: omap.clearance(classes), 20)
    reply = map_reply(omap)
    t_reply = median_ms(lambda: map_reply(omap), 20)
    state = replan_state(settings, zones, reply=reply)
    t_decode = median_ms(lambda: asyncio.run(_grid(state)), 20)  # type: ignore[arg-type]
    fetched = asyncio.run(_grid(state))  # type: ignore[arg-type]
    t_field = median_ms(lambda: KeepOut(polygons, 0.18, 0.1).field(fetched), 10)
    zones.field(fetched)
    t_keepout_weights = median_ms(lambda: weights(fetched, allow_unknown=False, keepout=zones), 20)
    around = _plan(state, fetched, start_xy, goal_xy, False)  # type: ignore[arg-type]
    assert isinstance(around, list), around
    t_replan_plan = median_ms(lambda: _plan(state, fetched, start_xy, goal_xy, False), 20)  # type: ignore[arg-type]
    print(f"\none replan, in-process ({len(reply):,} B map reply; two keep-out zones):")
    print(f"  perception: classes {t_classes:.2f} ms, distance transform {t_clearance:.2f} ms; "
          f"whole reply (+ costmap, model, msgpack) {t_reply:8.2f} ms")
    print(f"  planner: decode + checks -> Grid {t_decode:.2f} ms; keep-out field {t_field:.2f} ms (once per map "
          f"size, cached); weights with zones {t_keepout_weights:.2f} ms")
    print(f"  planner: _plan (weights, A*, smoothing, final segment) {t_replan_plan:8.2f} ms")
    print(f"  total in-process                  {t_reply + t_decode + t_replan_plan:8.2f} ms (+ transport)")
    if args.zenoh:
        fetch, full = run_zenoh(args.calls, start_xy, goal_xy, zones)
        print(f"over Zenoh (router, `agentvln serve` of perception's map skill), median of {args.calls}:")
        print(f"  map call (_grid)                  {fetch:8.2f} ms")
        print(f"  map call + _plan = one replan     {full:8.2f} ms; per step at replan_every "
              f"{settings.replan_every}: {full / settings.replan_every:.2f} ms")


if __name__ == "__main__":
    main()

"""Procedural apartments: seeded, deterministic, 3-8 rooms of real types joined by doorways.

The floor plan is a binary space partition of a rectangle; doorways join a random spanning tree
of the rooms that share enough wall (plus sometimes an extra loop); furniture is placed per room
type - against walls, in corners, free-standing, and in companion groups (chairs around a table,
a coffee table before the sofa, nightstands beside the bed) - and every placement is checked to
keep the room's doorways connected for the agent.

Scene ids name the generator version and the seed: ``apt1-000042``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from agentvln.services.sim.furniture import CATEGORIES, COLOURS
from agentvln.services.sim.scene import (
    DOOR_HEIGHT,
    WALL_HEIGHT,
    WALL_THICKNESS,
    Doorway,
    Part,
    Room,
    Scene,
    SceneObject,
    rotate_part,
    yaw_of_quarter,
)

GENERATOR = "apt1"
_SCENE_ID = re.compile(r"^apt1-(\d{6,})$")
MIN_ROOM = 2.4
DOOR_WIDTH = 1.0
AGENT_RADIUS = 0.18  # placement keeps doorways connected for this disc (+ a margin)
_RES = 0.05

# (category, placement, min, max); placement: wall | corner | free
ROOM_FURNITURE: dict[str, list[tuple[str, str, int, int]]] = {
    "living_room": [("sofa", "wall", 1, 1), ("tv", "wall", 1, 1), ("armchair", "free", 0, 2), ("rug", "free", 0, 1),
                    ("plant", "corner", 1, 2), ("lamp", "corner", 0, 1), ("bookshelf", "wall", 0, 1)],
    "kitchen": [("counter", "wall", 1, 1), ("fridge", "wall", 1, 1), ("oven", "wall", 1, 1), ("sink", "wall", 1, 1),
                ("table", "free", 0, 1), ("plant", "corner", 0, 1), ("cabinet", "wall", 0, 1)],
    "bedroom": [("bed", "wall", 1, 1), ("wardrobe", "wall", 1, 1), ("dresser", "wall", 0, 1),
                ("lamp", "corner", 0, 1), ("plant", "corner", 0, 1), ("rug", "free", 0, 1)],
    "bathroom": [("toilet", "wall", 1, 1), ("sink", "wall", 1, 1), ("bathtub", "wall", 0, 1),
                 ("washing_machine", "wall", 0, 1), ("cabinet", "wall", 0, 1)],
    "office": [("desk", "wall", 1, 1), ("bookshelf", "wall", 1, 2), ("cabinet", "wall", 0, 1),
               ("armchair", "free", 0, 1), ("plant", "corner", 0, 1), ("lamp", "corner", 0, 1)],
    "dining_room": [("table", "free", 1, 1), ("cabinet", "wall", 0, 1), ("plant", "corner", 1, 2),
                    ("lamp", "corner", 0, 1), ("bookshelf", "wall", 0, 1)],
    "hallway": [("cabinet", "wall", 0, 1), ("plant", "corner", 0, 1), ("rug", "free", 0, 1)],
}
ROOM_ORDER = ["living_room", "kitchen", "bedroom", "bathroom", "office", "dining_room", "bedroom", "hallway"]
FLOORS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "living_room": ((0.55, 0.38, 0.22), (0.50, 0.34, 0.20)), "dining_room": ((0.60, 0.42, 0.25), (0.55, 0.38, 0.22)),
    "kitchen": ((0.80, 0.80, 0.78), (0.45, 0.45, 0.47)), "bathroom": ((0.85, 0.90, 0.95), (0.35, 0.50, 0.70)),
    "bedroom": ((0.55, 0.45, 0.50), (0.52, 0.42, 0.47)), "office": ((0.45, 0.45, 0.40), (0.42, 0.42, 0.37)),
    "hallway": ((0.65, 0.50, 0.32), (0.60, 0.46, 0.30)),
}
WALL_COLOURS = {"living_room": (0.90, 0.88, 0.82), "kitchen": (0.95, 0.95, 0.92), "bedroom": (0.75, 0.85, 0.92),
                "bathroom": (0.88, 0.93, 0.93), "office": (0.90, 0.90, 0.80), "dining_room": (0.93, 0.86, 0.80),
                "hallway": (0.88, 0.86, 0.84)}


def scene_id_for(seed: int) -> str:
    if seed < 0:
        raise ValueError("scene seeds are non-negative")
    return f"{GENERATOR}-{seed:06d}"


def seed_of(scene_id: str) -> int:
    """The seed named by a scene id; a clear error for anything this generator did not make."""
    match = _SCENE_ID.match(scene_id or "")
    if not match:
        raise ValueError(f"unknown scene {scene_id!r}: scene ids look like '{GENERATOR}-000042'")
    return int(match.group(1))


@dataclass
class _Rect:
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def w(self) -> float:
        return self.x1 - self.x0

    @property
    def h(self) -> float:
        return self.y1 - self.y0


def generate(seed: int) -> Scene:
    """The apartment of ``seed``: the same seed gives the same scene, on any machine."""
    scene_id = scene_id_for(seed)
    for attempt in range(50):
        rng = np.random.default_rng([seed, attempt, 0x617074])
        scene = _try_generate(rng, seed, scene_id)
        if scene is not None:
            return scene
    raise RuntimeError(f"could not generate {scene_id}")  # pragma: no cover - never seen


def _try_generate(rng: np.random.Generator, seed: int, scene_id: str) -> Scene | None:
    n = int(rng.integers(3, 9))
    area = n * float(rng.uniform(11.0, 17.0))
    aspect = float(rng.uniform(1.1, 1.8))
    width = round(math.sqrt(area * aspect), 1)
    depth = round(area / width, 1)
    rects, walls = _partition(rng, width, depth, n)
    if rects is None:
        return None
    rooms = _assign_types(rng, rects)
    doors = _doors(rng, rooms)
    if doors is None:
        return None
    objects = _structure(rooms, doors, walls, width, depth)
    placer = _Placer(rng, rooms, doors, width, depth, first_instance=len(objects) + 1)
    for room in sorted(rooms, key=lambda r: r.area):  # small rooms first: they are the hard ones
        if not placer.furnish(room):
            return None
    floors = {r.index: FLOORS[r.type] for r in rooms}
    return Scene(scene_id=scene_id, generator=GENERATOR, seed=seed, width=width, depth=depth, rooms=rooms,
                 doors=doors, objects=objects + placer.objects, floor_colours=floors)


def _partition(rng: np.random.Generator, width: float, depth: float,
               n: int) -> tuple[list[_Rect] | None, list[tuple[str, float, float, float]]]:
    rects = [_Rect(0.0, 0.0, width, depth)]
    walls: list[tuple[str, float, float, float]] = [
        ("y", 0.0, 0.0, width), ("y", depth, 0.0, width), ("x", 0.0, 0.0, depth), ("x", width, 0.0, depth)]
    while len(rects) < n:
        splittable = [r for r in rects if max(r.w, r.h) >= 2 * MIN_ROOM]
        if not splittable:
            return None, walls
        splittable.sort(key=lambda r: -r.w * r.h)
        r = splittable[int(rng.integers(0, min(2, len(splittable))))]
        vertical = r.w >= r.h if abs(r.w - r.h) > 0.8 else bool(rng.integers(0, 2))
        if (r.w if vertical else r.h) < 2 * MIN_ROOM:
            vertical = not vertical
        length = r.w if vertical else r.h
        at = round(float(rng.uniform(max(MIN_ROOM, 0.35 * length), min(length - MIN_ROOM, 0.65 * length))), 1)
        rects.remove(r)
        if vertical:
            c = r.x0 + at
            rects += [_Rect(r.x0, r.y0, c, r.y1), _Rect(c, r.y0, r.x1, r.y1)]
            walls.append(("x", c, r.y0, r.y1))
        else:
            c = r.y0 + at
            rects += [_Rect(r.x0, r.y0, r.x1, c), _Rect(r.x0, c, r.x1, r.y1)]
            walls.append(("y", c, r.x0, r.x1))
    return rects, walls


def _assign_types(rng: np.random.Generator, rects: list[_Rect]) -> list[Room]:
    order = sorted(range(len(rects)), key=lambda i: -rects[i].w * rects[i].h)
    types = ROOM_ORDER[:len(rects)]
    assigned: dict[int, str] = {order[0]: "living_room"}
    rest_types = [t for t in types[1:]]
    if "bathroom" in rest_types:
        assigned[order[-1]] = "bathroom"
        rest_types.remove("bathroom")
    narrow = [i for i in order if i not in assigned and max(rects[i].w, rects[i].h) / min(rects[i].w, rects[i].h) > 2.0]
    if "hallway" in rest_types and narrow:
        assigned[narrow[0]] = "hallway"
        rest_types.remove("hallway")
    rng.shuffle(rest_types)
    for i in order:
        if i not in assigned:
            assigned[i] = rest_types.pop()
    return [Room(index=i, type=assigned[i], x0=r.x0, y0=r.y0, x1=r.x1, y1=r.y1) for i, r in enumerate(rects)]


def _doors(rng: np.random.Generator, rooms: list[Room]) -> list[Doorway] | None:
    shared: list[tuple[int, int, str, float, float, float]] = []
    for a in rooms:
        for b in rooms:
            if a.index >= b.index:
                continue
            for axis, ca, cb, lo, hi in (("x", a.x1, b.x0, max(a.y0, b.y0), min(a.y1, b.y1)),
                                         ("x", b.x1, a.x0, max(a.y0, b.y0), min(a.y1, b.y1)),
                                         ("y", a.y1, b.y0, max(a.x0, b.x0), min(a.x1, b.x1)),
                                         ("y", b.y1, a.y0, max(a.x0, b.x0), min(a.x1, b.x1))):
                if abs(ca - cb) < 1e-6 and hi - lo >= DOOR_WIDTH + 0.6:
                    shared.append((a.index, b.index, axis, ca, lo, hi))
    order = list(rng.permutation(len(shared)))
    parent = list(range(len(rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen, extras = [], []
    for k in order:
        a, b = find(shared[k][0]), find(shared[k][1])
        if a != b:
            parent[a] = b
            chosen.append(shared[k])
        else:
            extras.append(shared[k])
    if len({find(i) for i in range(len(rooms))}) != 1:
        return None
    if extras and rng.random() < 0.35:
        chosen.append(extras[0])
    doors = []
    for a, b, axis, coord, lo, hi in chosen:
        margin = DOOR_WIDTH / 2 + 0.3
        center = round(float(rng.uniform(lo + margin, hi - margin)), 2)
        doors.append(Doorway(rooms=(a, b), axis=axis, coord=coord, center=center, width=DOOR_WIDTH))
    return doors


def _structure(rooms: list[Room], doors: list[Doorway], walls: list[tuple[str, float, float, float]],
               width: float, depth: float) -> list[SceneObject]:
    """Walls with doorway gaps and lintels, one floor and one ceiling per room."""
    objects: list[SceneObject] = []
    t, h = WALL_THICKNESS, WALL_HEIGHT

    def add(category: str, parts: list[Part], position: tuple[float, float], room: int = -1) -> None:
        objects.append(SceneObject(instance=len(objects) + 1, category=category, room=room, parts=parts,
                                   position=position))

    wall_rgb = (0.90, 0.89, 0.86)
    for axis, coord, lo, hi in walls:
        gaps = sorted((d.center - d.width / 2, d.center + d.width / 2) for d in doors
                      if d.axis == axis and abs(d.coord - coord) < 1e-6 and lo < d.center < hi)
        pieces, cursor = [], lo
        for g0, g1 in gaps:
            pieces.append((cursor, g0))
            cursor = g1
        pieces.append((cursor, hi))
        parts = []
        for p0, p1 in pieces:
            e0 = t / 2 if abs(p0 - lo) < 1e-9 else 0.0  # overlap the corners, never narrow a doorway
            e1 = t / 2 if abs(p1 - hi) < 1e-9 else 0.0
            a0, a1 = p0 - e0, p1 + e1
            if a1 - a0 <= 1e-6:
                continue
            mid, half = (a0 + a1) / 2, (a1 - a0) / 2
            parts.append(_wall_box(axis, coord, mid, half, 0.0, h, wall_rgb))
        for g0, g1 in gaps:
            parts.append(_wall_box(axis, coord, (g0 + g1) / 2, (g1 - g0) / 2, DOOR_HEIGHT, h, wall_rgb))
        centre = (coord, (lo + hi) / 2) if axis == "x" else ((lo + hi) / 2, coord)
        add("wall", parts, centre)
    for room in rooms:
        cx, cy = room.center
        hx, hy = (room.x1 - room.x0) / 2, (room.y1 - room.y0) / 2
        add("floor", [Part(kind="box", center=(cx, cy, -0.01), size=(hx, hy, 0.01), rgb=FLOORS[room.type][0])],
            (cx, cy), room.index)
        add("ceiling", [Part(kind="box", center=(cx, cy, h + 0.01), size=(hx, hy, 0.01), rgb=(0.95, 0.95, 0.95))],
            (cx, cy), room.index)
    return objects


def _wall_box(axis: str, coord: float, mid: float, half: float, z0: float, z1: float,
              rgb: tuple[float, float, float]) -> Part:
    hz, cz = (z1 - z0) / 2, (z0 + z1) / 2
    if axis == "x":
        return Part(kind="box", center=(coord, mid, cz), size=(WALL_THICKNESS / 2, half, hz), rgb=rgb)
    return Part(kind="box", center=(mid, coord, cz), size=(half, WALL_THICKNESS / 2, hz), rgb=rgb)


class _Placer:
    """Places furniture room by room, keeping every doorway of a room reachable."""

    def __init__(self, rng: np.random.Generator, rooms: list[Room], doors: list[Doorway], width: float,
                 depth: float, first_instance: int) -> None:
        self.rng = rng
        self.rooms = rooms
        self.doors = doors
        self.next_instance = first_instance
        self.objects: list[SceneObject] = []
        self._rects: dict[int, list[tuple[float, float, float, float]]] = {r.index: [] for r in rooms}

    # -- per room ---------------------------------------------------------------------------

    def furnish(self, room: Room, attempts: int = 8) -> bool:
        """Furnish a room so that it has every must-have of its type; False if that cannot be done."""
        required = {c for c, _, lo, _ in ROOM_FURNITURE[room.type] if lo > 0}
        for _ in range(attempts):
            kept, instance = len(self.objects), self.next_instance
            self._furnish_once(room)
            if required <= {o.category for o in self.objects[kept:]}:
                return True
            del self.objects[kept:]
            self.next_instance = instance
            self._rects[room.index] = []
        return False

    def _furnish_once(self, room: Room) -> None:
        for category, mode, lo, hi in ROOM_FURNITURE[room.type]:
            present = sum(1 for o in self.objects if o.room == room.index and o.category == category)
            for k in range(max(0, int(self.rng.integers(lo, hi + 1)) - present)):
                placed = self._place(room, category, mode, tries=80 if k < lo else 25)
                if placed is not None:
                    self._companions(room, placed)

    def _companions(self, room: Room, obj: SceneObject) -> None:
        x, y = obj.position
        quarter = round(obj.yaw / (math.pi / 2)) % 4
        hx, hy = self._half(obj)
        if obj.category == "table":
            for dx, dy in ((0, -1), (0, 1), (-1, 0), (1, 0)):
                if self.rng.random() < 0.7:
                    reach = (hy if dy else hx) + 0.18
                    self._place_at(room, "chair", (x + dx * reach, y + dy * reach), _facing(-dx, -dy))
        elif obj.category == "desk":
            fx, fy = _front(quarter)
            self._place_at(room, "chair", (x + fx * (hy + 0.2), y + fy * (hy + 0.2)), _facing(-fx, -fy))
        elif obj.category == "sofa" and self.rng.random() < 0.85:
            fx, fy = _front(quarter)
            reach = (hy if fy else hx) + 0.7
            self._place_at(room, "coffee_table", (x + fx * reach, y + fy * reach), quarter)
        elif obj.category == "counter":  # a kitchen row: sink and oven beside the counter, same wall
            fx, fy = _front(quarter)
            sx, sy = -fy, fx
            half_len = hx if sx else hy
            back = (x - fx * (hy if fy else hx), y - fy * (hy if fy else hx))
            for category, sign in (("sink", 1), ("oven", -1)):
                w, d, colour = CATEGORIES[category].sample(self.rng)
                along = half_len + w / 2 + 0.02
                pos = (back[0] + fx * (d / 2 + 0.01) + sign * sx * along, back[1] + fy * (d / 2 + 0.01) + sign * sy * along)
                self._place_at(room, category, pos, quarter, (w, d, colour))
        elif obj.category == "bed":
            fx, fy = _front(quarter)
            sx, sy = -fy, fx  # along the headboard wall
            along = (hx if sx else hy) + 0.3
            back = -(hy if fy else hx) + 0.25
            for sign in (-1, 1):
                if self.rng.random() < 0.8:
                    pos = (x + sign * sx * along + fx * back, y + sign * sy * along + fy * back)
                    self._place_at(room, "nightstand", pos, quarter)

    def _place(self, room: Room, category: str, mode: str, tries: int = 25) -> SceneObject | None:
        spec = CATEGORIES[category]
        w, d, colour = spec.sample(self.rng)
        ix0, iy0, ix1, iy1 = _interior(room)
        for _ in range(tries):
            if mode == "free":
                quarter = int(self.rng.integers(0, 4))
                hx, hy = (w / 2, d / 2) if quarter % 2 == 0 else (d / 2, w / 2)
                margin = 0.6
                if ix1 - ix0 < 2 * (hx + margin) or iy1 - iy0 < 2 * (hy + margin):
                    return None
                pos = (float(self.rng.uniform(ix0 + hx + margin, ix1 - hx - margin)),
                       float(self.rng.uniform(iy0 + hy + margin, iy1 - hy - margin)))
            else:
                side = int(self.rng.integers(0, 4))  # 0 north, 1 west, 2 south, 3 east: back toward that wall
                quarter = (0, 1, 2, 3)[side]
                hx, hy = (w / 2, d / 2) if quarter % 2 == 0 else (d / 2, w / 2)
                lo, hi = (ix0 + hx, ix1 - hx) if side in (0, 2) else (iy0 + hy, iy1 - hy)
                if hi <= lo:
                    continue
                if mode == "corner":
                    along = lo + 0.02 if self.rng.random() < 0.5 else hi - 0.02
                else:
                    along = float(self.rng.uniform(lo, hi))
                off = {0: iy1 - hy - 0.01, 2: iy0 + hy + 0.01, 1: ix0 + hx + 0.01, 3: ix1 - hx - 0.01}[side]
                pos = (along, off) if side in (0, 2) else (off, along)
            obj = self._place_at(room, category, pos, quarter, (w, d, colour))
            if obj is not None:
                return obj
        return None

    def _place_at(self, room: Room, category: str, pos: tuple[float, float], quarter: int,
                  sized: tuple[float, float, str] | None = None) -> SceneObject | None:
        spec = CATEGORIES[category]
        w, d, colour = sized or spec.sample(self.rng)
        parts = [rotate_part(p, quarter, pos) for p in spec.build(w, d, COLOURS[colour], self.rng)]
        obj = SceneObject(instance=self.next_instance, category=category, colour=colour, room=room.index,
                          parts=parts, position=(round(pos[0], 3), round(pos[1], 3)), yaw=yaw_of_quarter(quarter))
        rect = _bounds(parts)
        if not self._fits(room, rect, flat=category == "rug"):
            return None
        if category != "rug" and not self._keeps_room_connected(room, rect):
            return None
        if category != "rug":
            self._rects[room.index].append(rect)
        self.objects.append(obj)
        self.next_instance += 1
        return obj

    # -- checks -----------------------------------------------------------------------------

    def _fits(self, room: Room, rect: tuple[float, float, float, float], flat: bool) -> bool:
        ix0, iy0, ix1, iy1 = _interior(room)
        x0, y0, x1, y1 = rect
        if x0 < ix0 - 1e-6 or y0 < iy0 - 1e-6 or x1 > ix1 + 1e-6 or y1 > iy1 + 1e-6:
            return False
        if flat:
            return all(not _overlap(rect, z) for z in self._door_zones(room))
        gap = 0.05
        grown = (x0 - gap, y0 - gap, x1 + gap, y1 + gap)
        return not any(_overlap(grown, r) for r in self._rects[room.index] + self._door_zones(room))

    def _door_zones(self, room: Room) -> list[tuple[float, float, float, float]]:
        zones = []
        for door in self.doors:
            if room.index not in door.rooms:
                continue
            half, reach = door.width / 2 + 0.1, 0.8
            if door.axis == "x":
                inward = 1 if abs(room.x0 - door.coord) < 1e-6 else -1
                xs = sorted((door.coord, door.coord + inward * reach))
                zones.append((xs[0], door.center - half, xs[1], door.center + half))
            else:
                inward = 1 if abs(room.y0 - door.coord) < 1e-6 else -1
                ys = sorted((door.coord, door.coord + inward * reach))
                zones.append((door.center - half, ys[0], door.center + half, ys[1]))
        return zones

    def _keeps_room_connected(self, room: Room, new: tuple[float, float, float, float]) -> bool:
        ix0, iy0, ix1, iy1 = _interior(room)
        cols, rows = int(round((ix1 - ix0) / _RES)), int(round((iy1 - iy0) / _RES))
        free = np.ones((rows, cols), bool)
        for x0, y0, x1, y1 in [*self._rects[room.index], new]:
            c0, c1 = int((x0 - ix0) / _RES), int(math.ceil((x1 - ix0) / _RES))
            r0, r1 = int((y0 - iy0) / _RES), int(math.ceil((y1 - iy0) / _RES))
            free[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = False
        padded = np.pad(free, 1, constant_values=False)  # the walls
        clear = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * _RES > AGENT_RADIUS + 0.08
        labels, _ = ndimage.label(clear)
        seeds = []
        for door in self.doors:
            if room.index not in door.rooms:
                continue
            x, y = door.position
            if door.axis == "x":
                x += 0.35 if abs(room.x0 - door.coord) < 1e-6 else -0.35
            else:
                y += 0.35 if abs(room.y0 - door.coord) < 1e-6 else -0.35
            r, c = int((y - iy0) / _RES), int((x - ix0) / _RES)
            if not (0 <= r < rows and 0 <= c < cols) or labels[r, c] == 0:
                return False
            seeds.append(labels[r, c])
        if len(set(seeds)) > 1:
            return False
        if not seeds:
            return True
        return bool((labels == seeds[0]).sum() >= 0.6 * clear.sum())

    @staticmethod
    def _half(obj: SceneObject) -> tuple[float, float]:
        x0, y0, x1, y1 = _bounds(obj.parts)
        return (x1 - x0) / 2, (y1 - y0) / 2


def _interior(room: Room) -> tuple[float, float, float, float]:
    t = WALL_THICKNESS / 2
    return room.x0 + t, room.y0 + t, room.x1 - t, room.y1 - t


def _bounds(parts: list[Part]) -> tuple[float, float, float, float]:
    xs0, ys0, xs1, ys1 = [], [], [], []
    for p in parts:
        hx, hy = (p.size[0], p.size[1]) if p.kind == "box" else (p.size[0], p.size[0])
        xs0.append(p.center[0] - hx)
        xs1.append(p.center[0] + hx)
        ys0.append(p.center[1] - hy)
        ys1.append(p.center[1] + hy)
    return min(xs0), min(ys0), max(xs1), max(ys1)


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _front(quarter: int) -> tuple[int, int]:
    """World direction an object's front faces after a quarter turn (local front is -y)."""
    return {0: (0, -1), 1: (1, 0), 2: (0, 1), 3: (-1, 0)}[quarter % 4]


def _facing(dx: int, dy: int) -> int:
    """The quarter turn whose front faces world direction (dx, dy)."""
    return {(0, -1): 0, (1, 0): 1, (0, 1): 2, (-1, 0): 3}[(dx, dy)]

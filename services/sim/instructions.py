"""R2R-style instructions generated from a path through a scene.

The path is read as events in order - leaving a room, entering one, turns, landmarks passed on
the left or right - and each event is said in one of several phrasings with synonyms, so no single
parser template fits them all. Every landmark named is beside the path (within ``LANDMARK_REACH``
of it), and the stop landmark is named so that it is unambiguous in the scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agentvln.services.sim.furniture import CATEGORIES
from agentvln.services.sim.navigation import NavGrid, _segment_hits_rects
from agentvln.services.sim.scene import Scene, SceneObject

LANDMARK_REACH = 1.2  # metres from the path to the object's footprint
TURN_DEG = 35.0


@dataclass(frozen=True)
class Landmark:
    instance: int
    name: str
    side: str  # left | right | ahead
    arc: float  # metres along the path where it is passed


@dataclass(frozen=True)
class Instruction:
    text: str
    landmarks: list[Landmark]
    goal_phrase: str
    rooms: list[int]


def footprint_distance(obj: SceneObject, points: np.ndarray) -> np.ndarray:
    """Distance from points to the object's footprint (its blocking parts; any part for flat ones)."""
    parts = [p for p in obj.parts if p.blocks_floor] or obj.parts
    best = np.full(len(points), np.inf)
    for p in parts:
        x, y = p.center[0], p.center[1]
        if p.kind == "box":
            dx = np.maximum(np.abs(points[:, 0] - x) - p.size[0], 0.0)
            dy = np.maximum(np.abs(points[:, 1] - y) - p.size[1], 0.0)
            d = np.hypot(dx, dy)
        else:
            d = np.maximum(np.hypot(points[:, 0] - x, points[:, 1] - y) - p.size[0], 0.0)
        best = np.minimum(best, d)
    return best


def goal_phrase(scene: Scene, obj: SceneObject) -> str | None:
    """How to name the goal so that it is unambiguous, or None when it cannot be."""
    same = [o for o in scene.furniture if o.name == obj.name]
    if len(same) == 1:
        return f"the {_word(obj)}" if _word_unique(scene, obj) else f"the {obj.colour} {_word(obj)}"
    room = scene.rooms[obj.room]
    in_room = [o for o in same if o.room == obj.room]
    rooms_of_type = [r for r in scene.rooms if r.type == room.type]
    if len(in_room) == 1 and len(rooms_of_type) == 1:
        return f"the {obj.colour} {_word(obj)} in the {room.name}"
    return None


def _word(obj: SceneObject) -> str:
    return CATEGORIES[obj.category].words[0] if obj.category in CATEGORIES else obj.category.replace("_", " ")


def _word_unique(scene: Scene, obj: SceneObject) -> bool:
    return sum(1 for o in scene.furniture if o.category == obj.category) == 1


def _synonym(rng: np.random.Generator, obj: SceneObject, with_colour: bool = True) -> str:
    words = CATEGORIES[obj.category].words if obj.category in CATEGORIES else (obj.category,)
    word = str(rng.choice(words))
    return f"{obj.colour} {word}" if with_colour and obj.colour else word


def _densify(path: list[tuple[float, float]], step: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    pts, arcs = [np.array(path[0], float)], [0.0]
    for a, b in zip(path, path[1:], strict=False):
        a_, b_ = np.array(a, float), np.array(b, float)
        n = max(1, int(math.ceil(np.linalg.norm(b_ - a_) / step)))
        for k in range(1, n + 1):
            p = a_ + (b_ - a_) * k / n
            arcs.append(arcs[-1] + float(np.linalg.norm(p - pts[-1])))
            pts.append(p)
    return np.array(pts), np.array(arcs)


def landmarks_along(scene: Scene, path: list[tuple[float, float]], exclude: set[int]) -> list[Landmark]:
    """Objects passed within reach of the path, with the side they are on."""
    pts, arcs = _densify(path)
    total = arcs[-1]
    found = []
    for obj in scene.furniture:
        if obj.instance in exclude or obj.category == "rug":
            continue
        d = footprint_distance(obj, pts)
        i = int(np.argmin(d))
        if d[i] > LANDMARK_REACH or arcs[i] < 0.5 or arcs[i] > total - 1.0:
            continue
        here = scene.room_at(float(pts[i, 0]), float(pts[i, 1]))
        if here is None or here.index != obj.room:  # passed from another room: not "on the way"
            continue
        j = min(i + 1, len(pts) - 1)
        h = pts[j] - pts[max(i - 1, 0)]
        v = np.array(obj.position) - pts[i]
        cross = h[0] * v[1] - h[1] * v[0]
        ahead = float(np.dot(h, v)) > 0.8 * np.linalg.norm(h) * np.linalg.norm(v)
        side = "ahead" if ahead else ("left" if cross > 0 else "right")
        found.append(Landmark(obj.instance, obj.name, side, float(arcs[i])))
    return sorted(found, key=lambda m: m.arc)


def _events(scene: Scene, path: list[tuple[float, float]], start_yaw: float,
            landmarks: list[Landmark]) -> list[tuple[float, str, object]]:
    pts, arcs = _densify(path)
    events: list[tuple[float, str, object]] = []
    first = np.array(path[1]) - np.array(path[0])
    turn0 = math.degrees(_angle_between(start_yaw, math.atan2(first[1], first[0])))
    if abs(turn0) > 120:
        events.append((0.0, "turn", "around"))
    elif abs(turn0) > 50:
        events.append((0.0, "turn", "left" if turn0 > 0 else "right"))
    rooms = [scene.room_at(float(x), float(y)) for x, y in pts]
    previous = rooms[0]
    for k in range(1, len(pts)):
        room = rooms[k]
        if room is not None and previous is not None and room.index != previous.index:
            events.append((float(arcs[k]), "room", (previous, room)))
        if room is not None:
            previous = room
    for arc, turn in _turns(path):
        events.append((arc, "turn", "left" if turn > 0 else "right"))
    for m in landmarks:
        events.append((m.arc, "landmark", m))
    return sorted(events, key=lambda e: e[0])


def _turns(path: list[tuple[float, float]], merge: float = 1.0) -> list[tuple[float, float]]:
    """(arc length, degrees) of each turn; bends closer together than ``merge`` metres count as one."""
    turns: list[tuple[float, float]] = []
    acc, pending, pending_at, last_vertex = 0.0, 0.0, 0.0, -math.inf
    for a, b, c in zip(path, path[1:], path[2:], strict=False):
        acc += math.dist(a, b)
        bend = math.degrees(_angle_between(math.atan2(b[1] - a[1], b[0] - a[0]), math.atan2(c[1] - b[1], c[0] - b[0])))
        if acc - last_vertex > merge and abs(pending) >= TURN_DEG:
            turns.append((pending_at, pending))
            pending = 0.0
        if acc - last_vertex > merge:
            pending, pending_at = 0.0, acc
        pending += bend
        last_vertex = acc
    if abs(pending) >= TURN_DEG:
        turns.append((pending_at, pending))
    return turns


def _angle_between(a: float, b: float) -> float:
    return math.atan2(math.sin(b - a), math.cos(b - a))


_WALK = ["walk", "go", "head", "move", "continue"]
_LEAVE = ["{walk} out of the {room}", "exit the {room}", "leave the {room}"]
_ENTER = ["enter the {room}", "go into the {room}", "walk into the {room}", "{walk} through the doorway into the {room}"]
_PASS = ["pass the {obj} on your {side}", "walk past the {obj} on your {side}", "keep the {obj} on your {side}",
         "go by the {obj}, which is on your {side}"]
_PASS_AHEAD = ["{walk} towards the {obj}", "{walk} past the {obj}", "head for the {obj}"]
_TURN = ["turn {dir}", "make a {dir}", "take a {dir} turn", "turn to your {dir}"]
_AROUND = ["turn around", "turn back", "face the other way"]
_STOP = ["stop next to {goal}", "stop by {goal}", "wait beside {goal}", "stop in front of {goal}",
         "your goal is {goal}", "stop once you reach {goal}", "wait near {goal}"]
_JOIN = [", then ", " and ", ". Then ", ", ", ". After that, ", ". "]


def generate_instruction(rng: np.random.Generator, scene: Scene, path: list[tuple[float, float]], start_yaw: float,
                         goal: SceneObject, max_landmarks: int = 3) -> Instruction | None:
    """An instruction for walking ``path`` to ``goal``, or None when the goal cannot be named unambiguously."""
    phrase = goal_phrase(scene, goal)
    if phrase is None:
        return None
    all_marks = landmarks_along(scene, path, exclude={goal.instance})
    marks = _spread(rng, all_marks, max_landmarks)
    clauses: list[str] = []
    walk = lambda: str(rng.choice(_WALK))  # noqa: E731
    rooms_entered: list[int] = []
    for i, (_, kind, what) in enumerate(_events(scene, path, start_yaw, marks)):
        if kind == "turn":
            text = str(rng.choice(_AROUND)) if what == "around" else str(rng.choice(_TURN)).format(dir=what)
        elif kind == "room":
            left, entered = what  # type: ignore[misc]
            rooms_entered.append(entered.index)
            if i == 0 or (not clauses and rng.random() < 0.7):
                text = str(rng.choice(_LEAVE)).format(walk=walk(), room=left.name)
            else:
                text = str(rng.choice(_ENTER)).format(walk=walk(), room=entered.name)
        else:
            m: Landmark = what  # type: ignore[assignment]
            obj = scene.object(m.instance)
            name = _synonym(rng, obj)
            text = (str(rng.choice(_PASS_AHEAD)).format(walk=walk(), obj=name) if m.side == "ahead"
                    else str(rng.choice(_PASS)).format(obj=name, side=m.side))
        if not clauses or clauses[-1] != text:
            clauses.append(text)
    clauses = _trim(clauses)
    goal_room = scene.rooms[goal.room]
    stop = str(rng.choice(_STOP)).format(goal=phrase)
    if "in the" not in phrase and rng.random() < 0.5 and goal.room in rooms_entered:
        stop += f" in the {goal_room.name}"
    clauses.append(stop)
    return Instruction(text=_join(rng, clauses), landmarks=marks, goal_phrase=phrase, rooms=rooms_entered)


def _trim(clauses: list[str], most: int = 6) -> list[str]:
    """Keep instructions R2R-sized: drop turn clauses (not rooms or landmarks) beyond ``most``."""
    turn_words = ("turn", "make a", "take a", "face the")
    while len(clauses) > most:
        turns = [i for i, c in enumerate(clauses) if c.startswith(turn_words) and i > 0]
        if not turns:
            break
        clauses.pop(turns[-1])
    return clauses


def _spread(rng: np.random.Generator, marks: list[Landmark], k: int) -> list[Landmark]:
    if len(marks) <= k:
        return marks
    picks = sorted(rng.choice(len(marks), size=k, replace=False))
    return [marks[i] for i in picks]


def _join(rng: np.random.Generator, clauses: list[str]) -> str:
    text = clauses[0]
    for clause in clauses[1:]:
        sep = str(rng.choice(_JOIN))
        text += sep + (clause[0].upper() + clause[1:] if sep.endswith(". ") else clause)
    text = text[0].upper() + text[1:]
    return text if text.endswith(".") else text + "."


def goal_candidates(scene: Scene) -> list[SceneObject]:
    return [o for o in scene.furniture if o.category != "rug" and goal_phrase(scene, o) is not None]


def goal_point(grid: NavGrid, obj: SceneObject, rng: np.random.Generator, reach: float = 0.6) -> tuple[float, float] | None:
    """A navigable spot beside the object, where "stop next to it" is true, or None when there is none.

    Beside: within ``reach`` of the object's footprint, in the object's own room, and with no wall
    on the straight line to the nearest point of the footprint (an object against a wall is not
    "next to" the cells on the wall's other side). The draw is uniform over those cells; it is made
    as one draw over every navigable cell within reach followed, only when that one is not beside
    the object, by a second draw among the ones that are, so a goal point that was beside its object
    before walls were taken into account is drawn exactly as it was.
    """
    cells = np.argwhere(grid.navigable)
    centres = (cells[:, ::-1] + 0.5) * grid.resolution
    d = footprint_distance(obj, centres)
    near = np.nonzero(d <= reach)[0]
    if len(near) == 0:
        return None
    i = int(rng.choice(near))
    beside = near[beside_object(grid.scene, obj, centres[near])]
    if len(beside) == 0:
        return None
    if i not in beside:
        i = int(rng.choice(beside))
    return float(centres[i, 0]), float(centres[i, 1])


def nearest_footprint_point(obj: SceneObject, points: np.ndarray) -> np.ndarray:
    """For each point, the nearest point of the object's footprint (the parts ``footprint_distance`` uses)."""
    parts = [p for p in obj.parts if p.blocks_floor] or obj.parts
    pts = np.atleast_2d(np.asarray(points, float))
    best, best_d = np.zeros_like(pts), np.full(len(pts), np.inf)
    for p in parts:
        x, y = p.center[0], p.center[1]
        if p.kind == "box":
            q = np.stack([np.clip(pts[:, 0], x - p.size[0], x + p.size[0]),
                          np.clip(pts[:, 1], y - p.size[1], y + p.size[1])], axis=1)
        else:
            v = pts - (x, y)
            n = np.hypot(v[:, 0], v[:, 1])
            scale = np.where(n > p.size[0], p.size[0] / np.maximum(n, 1e-12), 1.0)
            q = np.array([x, y]) + v * scale[:, None]
        d = np.hypot(*(pts - q).T)
        closer = d < best_d
        best[closer], best_d[closer] = q[closer], d[closer]
    return best


def beside_object(scene: Scene, obj: SceneObject, points: np.ndarray) -> np.ndarray:
    """Which points are in the object's room with no wall between them and the nearest point of its footprint."""
    pts = np.atleast_2d(np.asarray(points, float))
    if not 0 <= obj.room < len(scene.rooms):
        return np.zeros(len(pts), bool)
    room = scene.rooms[obj.room]
    ok = (pts[:, 0] >= room.x0) & (pts[:, 0] <= room.x1) & (pts[:, 1] >= room.y0) & (pts[:, 1] <= room.y1)
    walls = _wall_rects(scene)
    if len(walls):
        targets = nearest_footprint_point(obj, pts)
        for k in np.nonzero(ok)[0]:
            ok[k] = not _segment_hits_rects(pts[k], targets[k], walls).any()
    return ok


def _wall_rects(scene: Scene) -> np.ndarray:
    """Floor footprints (x0, y0, x1, y1) of the wall pieces that block a robot (not the lintels over doorways)."""
    rects = [(p.center[0] - p.size[0], p.center[1] - p.size[1], p.center[0] + p.size[0], p.center[1] + p.size[1])
             for o in scene.objects if o.category == "wall" for p in o.parts if p.kind == "box" and p.blocks_floor]
    return np.array(rects, float).reshape(-1, 4)

"""The `rules` brain: no VLM. It reads the instruction, looks with `detect`, explores with candidates.

- The instruction is read into an ordered route: objects (with a colour word when one is said:
  "the green armchair") and rooms entered; the last object named is the goal, a room named right
  after it ("... the sink in the kitchen") is where the goal stands; an opening turn ("turn around")
  says which way the route starts.
- Every `detect` goes into a memory of objects in world coordinates with their colour evidence
  (the colour names of their masks, over every view), so an object seen once can be returned to.
- The goal is an object of the goal's category whose colour matches the colour word and whose
  neighbours do not say it is in another room (objects typical of a room tell which room it is).
  A matching goal is approached with a floor target short of it, or faced first when it is out of
  view; the task stops once it is within reach.
- Otherwise it heads for the furthest route item already seen (a landmark, or objects typical of a
  room to enter), else explores: the frontier (a candidate remembered from any earlier view) that
  is new, near, and along the way the route starts. It looks around (three 90 degree turns) at
  each new place, not at every stop.

It uses only what skills return - never the simulator's ground truth - and answers in the
official grammar, so it runs through the same parser as every backend. A baseline, not a policy
to deploy.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from agentvln.services.brain.backends.base import DecisionInput, Outcome, PolicyReply, backends, depth_of
from agentvln.services.brain.dialects.agentvln import actions_text, target_text, waypoint_text
from agentvln.shared.contracts.perception import DetectedObject, DetectRequest, DetectResult
from agentvln.shared.contracts.vocabulary import COLOUR_WORDS, colour_score, known_labels
from agentvln.shared.geometry import project_to_image
from agentvln.shared.messages import DEFAULT_GEOMETRY

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.messages import Task

STOP_WITHIN = 1.0  # metres from the goal object's visible middle: near its centre, so whichever side
# of it "next to" means is not far round
APPROACH_GAP = 0.5  # the floor target stops this short of the object
SCAN_TURNS = 3  # a look-around: three quarter turns (with a 110 degree view, the full circle)
SCAN_SPACING = 2.5  # metres from every earlier look-around before the next one
SAME_OBJECT = (0.5, 1.2)  # metres: sightings of one category closer than half the object's width
# (within these bounds) are one object: two plants either side of a wall stay two
VIEW_WEIGHT = 1500.0  # pixels: one view's colours count with at most this weight
GIVE_UP_TRIES, GIVE_UP_WITHIN = 4, 2.0  # approaches that left it this near (metres) will do
MAX_APPROACHES = 8  # approaches of one object before it is given up (unless nothing better turns up)
FAR_GOAL = 3.5  # metres: a goal farther than this is headed for by a candidate when one gets nearer
COLOUR_MATCH = 0.2  # at least this much of an object's pixels must be the colour named
MIN_COLOUR = 0.05  # late in the task, a partial match still needs this much of the colour named
ROOM_RADIUS = 3.0  # metres: neighbours this close vote for the room an object stands in
ROOM_PRESENT = 0.2  # votes for a room (one typical object within 4 m) that place an object in it
UNPLACED_STEPS = 200  # after this many primitives a goal not placed in its room will do
ROOM_EVIDENCE = 1.0  # votes for another room (three typical objects about 2 m away) that rule an object out
PASSED = 1.8  # metres: a route item this close has been reached
VISITED = 1.0  # metres: a frontier this close to where the robot has stood is explored
FAILED_NEAR = 0.75  # metres: a candidate this near a point a move from here failed to reach is skipped
BLOCKED_STEPS = 12  # primitives a blocked move spends at least (the planner's no-progress window)
FALLBACK_STEPS = 330  # after this many primitives, the best partial goal match will do

# Room words -> room kinds; and objects that (by common knowledge) tell a room's kind.
ROOM_WORDS: dict[str, str] = {
    "living room": "living_room", "lounge": "living_room", "sitting room": "living_room", "kitchen": "kitchen",
    "bedroom": "bedroom", "bathroom": "bathroom", "washroom": "bathroom", "restroom": "bathroom",
    "office": "office", "study": "office", "dining room": "dining_room", "hallway": "hallway", "hall": "hallway",
    "corridor": "hallway", "entrance": "hallway",
}
ROOM_OBJECTS: dict[str, tuple[str, ...]] = {
    "kitchen": ("fridge", "oven", "counter", "sink"), "bathroom": ("toilet", "bathtub", "washing_machine", "sink"),
    "bedroom": ("bed", "nightstand", "wardrobe", "dresser"), "living_room": ("sofa", "tv", "coffee_table", "armchair"),
    "office": ("desk", "bookshelf"), "dining_room": ("table", "chair"), "hallway": (),
}
log = logging.getLogger(__name__)
_LEAVING = re.compile(r"\b(leave|leaving|exit|exiting|out of|from)\s+(the\s+)?$")
_OPENING_TURN = re.compile(r"^\W*(?:turn|make|take|face|rotate|spin|go)\b[^,.;]*?\b(around|back|other way|left|right)\b")


# -- reading the instruction -------------------------------------------------------------------

@dataclass(frozen=True)
class Mention:
    """An object or a room the instruction names, where it names it."""

    kind: Literal["object", "room"]
    name: str  # object category or room kind
    at: int  # character offset in the instruction
    end: int
    colour: str | None = None  # objects: the colour word said before it
    leaving: bool = False  # rooms: "leave the kitchen" names where the route starts, not a place to reach


@dataclass(frozen=True)
class Route:
    goal: Mention | None
    goal_room: str | None  # the room kind said right after the goal ("the sink in the kitchen")
    items: list[Mention]  # landmarks and rooms to reach, in order, before the goal
    opening_turn: float | None  # radians (left positive) the route starts with; None: none said


def mentioned_objects(instruction: str) -> list[str]:
    """Object categories in the order the instruction names them."""
    return [m.name for m in _objects(instruction.lower())]


def _objects(text: str) -> list[Mention]:
    labels = known_labels()
    found: list[Mention] = []
    for word in sorted(labels, key=len, reverse=True):  # longest first: "coffee table" before "table"
        for m in re.finditer(rf"\b{re.escape(word)}s?\b", text):
            if any(f.at < m.end() and m.start() < f.end for f in found):
                continue
            found.append(Mention("object", labels[word], m.start(), m.end(), colour=_colour_before(text, m.start())))
    return sorted(found, key=lambda f: f.at)


def _colour_before(text: str, at: int) -> str | None:
    """A colour word among the two words before an object word ("the light grey sofa", "the white one")."""
    for word in reversed(re.findall(r"[a-z]+", text[max(0, at - 30):at])[-2:]):
        if word in COLOUR_WORDS:
            return word
    return None


def _rooms(text: str, taken: list[Mention]) -> list[Mention]:
    found: list[Mention] = []
    for word in sorted(ROOM_WORDS, key=len, reverse=True):
        for m in re.finditer(rf"\b{re.escape(word)}s?\b", text):
            if any(f.at < m.end() and m.start() < f.end for f in [*taken, *found]):
                continue  # "kitchen counter" is an object
            leaving = bool(_LEAVING.search(text[max(0, m.start() - 20):m.start()]))
            found.append(Mention("room", ROOM_WORDS[word], m.start(), m.end(), leaving=leaving))
    return found


def read_instruction(instruction: str) -> Route:
    """The route an instruction describes: its goal (with colour and room), landmarks and rooms, first turn."""
    text = instruction.lower()
    objects = _objects(text)
    rooms = _rooms(text, objects)
    goal = objects[-1] if objects else None
    goal_room = None
    if goal is not None:
        after = [r for r in rooms if r.at >= goal.end and not re.search(r"[.;]", text[goal.end:r.at])]
        if after and re.match(r"\W*(in|inside|of|within)\b", text[goal.end:after[0].at]):
            goal_room = after[0].name
    items = sorted([m for m in objects[:-1]] + [r for r in rooms if not r.leaving and (goal is None or r.at < goal.at)],
                   key=lambda m: m.at)
    return Route(goal=goal, goal_room=goal_room, items=items, opening_turn=_opening_turn(text, objects, rooms))


def _opening_turn(text: str, objects: list[Mention], rooms: list[Mention]) -> float | None:
    """The turns the instruction starts with, before it names anything ("turn around, then turn left")."""
    first = min([m.at for m in [*objects, *rooms]], default=len(text))
    turns = [m.group(1) for clause in re.split(r"[,.;]|\bthen\b|\band\b", text[:first])
             if (m := _OPENING_TURN.search(clause))]
    if not turns:
        return None
    return _wrap(sum({"left": math.pi / 2, "right": -math.pi / 2}.get(t, math.pi) for t in turns))


# -- what it has seen ---------------------------------------------------------------------------

@dataclass
class Seen:
    """One object in the memory: where, its colour evidence over views, and how recently seen."""

    label: str
    xy: tuple[float, float]
    colour_pixels: dict[str, float] = field(default_factory=dict)  # colour name -> pixels of that colour
    pixels: float = 0.0
    weight: float = 0.0  # the views' colour weights, summed
    views: int = 0
    seen_at: set[int] = field(default_factory=set)  # the decisions whose view showed it
    stand: int = 0  # index of the stand (RulesPolicy.stands) it was last seen from

    @property
    def colours(self) -> dict[str, float]:
        return {k: v / self.weight for k, v in self.colour_pixels.items()} if self.weight else {}

    def add(self, obj: DetectedObject, decision: int) -> None:
        """One more sighting. Each view's colours count with its pixels capped, so the many pixels of a
        close-up (a plant seen from above hides its pot) do not outvote the views that show the colour."""
        n = float(obj.pixels)
        w = self.pixels / (self.pixels + n)
        self.xy = (self.xy[0] * w + obj.world[0] * (1 - w), self.xy[1] * w + obj.world[1] * (1 - w))
        weight = min(n, VIEW_WEIGHT)
        for name, frac in obj.colours.items():
            self.colour_pixels[name] = self.colour_pixels.get(name, 0.0) + frac * weight
        self.pixels += n
        self.weight += weight
        self.views += 1
        self.seen_at.add(decision)


def room_votes(obj: Seen, memory: list[Seen]) -> dict[str, float]:
    """Which kind of room an object stands in, by the typical objects near it - not by its own kind:
    a bookshelf is typical of an office, yet "the bookshelf in the office" says there are others."""
    votes: dict[str, float] = {}
    for other in memory:
        d = math.dist(obj.xy, other.xy)
        if d > ROOM_RADIUS or other.label == obj.label or not (obj.seen_at & other.seen_at):
            continue  # far, the same kind, or never in one view with it (a wall may be between)
        kinds = [k for k, typical in ROOM_OBJECTS.items() if other.label in typical]
        for k in kinds:
            votes[k] = votes.get(k, 0.0) + 1.0 / len(kinds) / (1.0 + d)
    return votes


# -- the policy ---------------------------------------------------------------------------------

class RulesPolicy:
    name = "rules"
    needs_depth = True  # reads the frame's depth at pixels it picks

    def __init__(self, perception: str = "perception", scan_turns: int = SCAN_TURNS, scan_spacing: float = SCAN_SPACING,
                 ablations: frozenset[str] = frozenset()) -> None:
        self.perception = perception
        self.geometry = DEFAULT_GEOMETRY  # the body's, from each decision's input
        self.self_correction = "self_correction" not in ablations  # fine-grained actions: look around, face
        self.queries = "queries" not in ablations  # ask perception what is in view (detect)
        self.scan_turns = scan_turns
        self.scan_spacing = scan_spacing
        self.route: Route | None = None
        self.memory: list[Seen] = []
        self.frontiers: list[tuple[float, float]] = []
        self.visited: list[tuple[float, float]] = []
        self.stands: list[tuple[float, float]] = []  # the places it has stood, in order (the way back)
        self.scans: list[tuple[float, float]] = []
        self.scan_left = 0
        self.reached = 0  # route items reached (or skipped)
        self.direct: set[int] = set()  # indices of the route items reached themselves, not skipped
        self.start: tuple[float, float, float] | None = None  # x, y, heading at the first decision
        self.approaches: dict[int, int] = {}  # id(Seen) -> approach attempts
        self.steps = 0.0  # primitives spent, estimated from how the pose changed
        self.last_pose: tuple[float, float, float] | None = None
        self.last_text = ""
        self.turns = 0  # decisions in a row that only turned (look-arounds aside)
        self.scanned = False  # this decision is a look-around turn
        self.faced: list[tuple[tuple[float, float], tuple[float, float]]] = []  # (from, target) turned to face
        self.given_up: list[tuple[tuple[float, float], tuple[float, float]]] = []  # (from, target) not reachable
        self.pending: tuple[tuple[float, float], tuple[float, float]] | None = None  # (from, to) of the last move
        self.failed: list[tuple[tuple[float, float], tuple[float, float]]] = []  # moves that ended blocked
        self.failures = 0  # moves in a row that failed

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        text = await self._decide(inp)
        if not self.self_correction and text.startswith("<action>"):
            text = self._explore(inp, *self._pose(inp)) if inp.candidates else "STOP"
            if text.startswith("<action>"):  # every candidate already failed from here: try one anyway
                text = waypoint_text(inp.candidates[0].pixel)
        last = inp.results[-1] if inp.results else None
        if text == self.last_text and last is not None and (last.failed or last.reason in ("no_path", "blocked")):
            text = actions_text(["left"] * 2)  # the same refused call again would loop: change the view
        self.last_text = text
        if not self.scanned:
            self.turns = self.turns + 1 if text.startswith("<action>") else 0
        if log.isEnabledFor(logging.DEBUG):
            log.debug("decision %d at %s: %s | %s", inp.decision, tuple(round(v, 2) for v in self._pose(inp)), text,
                      self._summary())
        return PolicyReply(text)

    def _summary(self) -> str:
        goal = self.route.goal if self.route else None
        same = [s for s in self.memory if goal and s.label == goal.name]
        return (f"steps~{self.steps:.0f} reached {self.reached} goal {goal and (goal.colour, goal.name)} "
                f"seen {[(round(s.xy[0], 1), round(s.xy[1], 1), {k: round(v, 2) for k, v in s.colours.items()}) for s in same]} "
                f"frontiers {len(self.frontiers)} chosen {(g := self._goal()) and (round(g.xy[0], 1), round(g.xy[1], 1))}")

    # -- one decision ------------------------------------------------------------------------

    async def _decide(self, inp: DecisionInput) -> str:
        self.scanned = False
        self.geometry = inp.geometry
        if self.route is None:
            self.route = read_instruction(inp.instruction)
        x, y, heading = self._pose(inp)
        if self.start is None:
            self.start = (x, y, heading)
        self.visited.append((x, y))
        if not self.stands or math.dist(self.stands[-1], (x, y)) > 0.3:
            self.stands.append((x, y))
        self._count_steps(x, y, heading)
        self._check_last_move(inp.results[-1] if inp.results else None)
        detected = (await inp.client.call(f"{self.perception}/detect", DetectRequest(), output=DetectResult,
                                          timeout=20)).objects if self.queries else []
        live = self._remember(detected, inp)
        self._remember_frontiers(inp, x, y)
        self._advance_route(x, y)
        goal = self._goal()
        if goal is not None:
            return self._go_to_goal(inp, goal, live.get(id(goal)), x, y, heading)
        if self.self_correction and self._should_scan(x, y):
            self.scanned = True
            return actions_text(["left"] * round(90 / self.geometry.turn_step_deg))
        return self._explore(inp, x, y, heading)

    def _check_last_move(self, result: Outcome | None) -> None:
        """A move that ended blocked or without a path is not tried again from there."""
        if self.pending is None:
            return
        if result is not None and (result.failed or result.reason in ("blocked", "no_path")):
            self.failed.append(self.pending)
            self.failures += 1
            self.steps += BLOCKED_STEPS
            to = self.pending[1]
            self.frontiers = [f for f in self.frontiers if math.dist(f, to) > FAILED_NEAR]
        else:
            self.failures = 0
        self.pending = None

    def _usable(self, inp: DecisionInput, x: float, y: float) -> list:
        """The candidates in view, less those a move from here already failed to reach."""
        tried = [to for frm, to in self.failed if math.dist(frm, (x, y)) < FAILED_NEAR]
        return [c for c in inp.candidates if all(math.dist(c.world[:2], to) > FAILED_NEAR for to in tried)]

    def _move(self, pixel: tuple[float, float], to: tuple[float, float], x: float, y: float, target: bool = False) -> str:
        """The output for a move to a floor point, remembered so that its outcome can be checked."""
        self.pending = ((x, y), to)
        return target_text(pixel) if target else waypoint_text(pixel)

    def _count_steps(self, x: float, y: float, heading: float) -> None:
        """The budget spent so far, estimated from the poses and the body's primitive sizes."""
        if self.last_pose is not None:
            px, py, ph = self.last_pose
            g = self.geometry
            self.steps += (1.3 * math.dist((x, y), (px, py)) / g.forward_step
                           + abs(math.degrees(_wrap(heading - ph))) / g.turn_step_deg)
        self.last_pose = (x, y, heading)

    @staticmethod
    def _pose(inp: DecisionInput) -> tuple[float, float, float]:
        pose = inp.frame.pose
        forward = pose.rotation[:, 2]
        return pose.position[0], pose.position[1], math.atan2(forward[1], forward[0])

    def _remember(self, detected: list[DetectedObject], inp: DecisionInput) -> dict[int, DetectedObject]:
        """Fold this view's detections into the memory; returns id(Seen) -> the detection seen now."""
        live: dict[int, DetectedObject] = {}
        fx = inp.frame.intrinsics.fx
        for obj in detected:
            xy = (obj.world[0], obj.world[1])
            width = (obj.box[2] - obj.box[0] + 1) / fx * obj.depth
            near = min(SAME_OBJECT[1], max(SAME_OBJECT[0], 0.5 * width))
            same = [s for s in self.memory if s.label == obj.label and math.dist(s.xy, xy) < near]
            seen = min(same, key=lambda s: math.dist(s.xy, xy)) if same else None
            if seen is None:
                seen = Seen(obj.label, xy)
                self.memory.append(seen)
            seen.add(obj, inp.decision)
            seen.stand = len(self.stands) - 1
            if id(seen) not in live or obj.distance < live[id(seen)].distance:
                live[id(seen)] = obj
        return live

    def _remember_frontiers(self, inp: DecisionInput, x: float, y: float) -> None:
        for c in inp.candidates:
            xy = (c.world[0], c.world[1])
            if all(math.dist(xy, f) > 0.5 for f in self.frontiers):
                self.frontiers.append(xy)
        self.frontiers = [f for f in self.frontiers if min(math.dist(f, v) for v in self.visited) > VISITED]

    # -- the goal ------------------------------------------------------------------------------

    def _goal(self) -> Seen | None:
        """The remembered object that best fits the goal; a partial fit only late in the task.

        "The bookshelf in the office" hints there are others: one with nothing near it that says
        office waits until the route named before it is (nearly) done, or the task is well on.
        """
        route = self.route
        if route is None or route.goal is None:
            return None
        same = [s for s in self.memory if s.label == route.goal.name]
        fits = [s for s in same if self._fits(s, route)]
        placed = [s for s in fits if not route.goal_room or self._in_room(s, route.goal_room)]
        if placed:
            return max(placed, key=lambda s: self._fit_score(s, route))
        if fits and (self._route_done(route) or self.steps >= UNPLACED_STEPS):
            return max(fits, key=lambda s: self._fit_score(s, route))
        some = [s for s in same if not route.goal.colour or colour_score(s.colours, route.goal.colour) >= MIN_COLOUR]
        if some and self.steps >= FALLBACK_STEPS:
            return max(some, key=lambda s: self._fit_score(s, route))
        return None

    def _fits(self, obj: Seen, route: Route) -> bool:
        """The colour named is there, and the object's neighbours do not put it in another room."""
        assert route.goal is not None
        if route.goal.colour and colour_score(obj.colours, route.goal.colour) < COLOUR_MATCH:
            return False
        if route.goal_room:
            votes = room_votes(obj, self.memory)
            here = votes.get(route.goal_room, 0.0)
            elsewhere = max((v for k, v in votes.items() if k != route.goal_room), default=0.0)
            if elsewhere >= ROOM_EVIDENCE and here < 0.5 * elsewhere:
                return False
        return self.approaches.get(id(obj), 0) < MAX_APPROACHES

    def _route_done(self, route: Route) -> bool:
        """The route named before the goal is (nearly) walked, and the goal's room entered if it names it."""
        rooms = [i for i, m in enumerate(route.items) if m.kind == "room" and m.name == route.goal_room]
        return self.reached >= len(route.items) - 1 and (not rooms or bool(self.direct & set(rooms)))

    def _in_room(self, obj: Seen, room: str) -> bool:
        """Objects typical of that kind of room were seen with it."""
        return room_votes(obj, self.memory).get(room, 0.0) >= ROOM_PRESENT

    def _fit_score(self, obj: Seen, route: Route) -> float:
        assert route.goal is not None
        score = colour_score(obj.colours, route.goal.colour) if route.goal.colour else 0.0
        if route.goal_room:
            score += 0.5 * room_votes(obj, self.memory).get(route.goal_room, 0.0)
        return score + 0.01 * min(obj.views, 10)

    def _go_to_goal(self, inp: DecisionInput, goal: Seen, live: DetectedObject | None, x: float, y: float, heading: float) -> str:
        """Stop within reach; approach it when in view; face it when not; head its way when hidden."""
        self.scan_left = 0
        distance = live.distance if live else math.dist((x, y), goal.xy)
        tries = self.approaches.get(id(goal), 0)
        if distance <= STOP_WITHIN or (tries >= GIVE_UP_TRIES and distance <= GIVE_UP_WITHIN):
            return "STOP"  # within reach; or near, and the way closer is blocked (a wall, furniture)
        if live is not None:
            if live.distance > FAR_GOAL or self.failures:
                # far (the floor short of it may be unmapped) or the last try failed: a candidate its way
                step = self._toward(self._usable(inp, x, y), goal.xy, x, y)
                if step is not None:
                    return step
            self.approaches[id(goal)] = tries + 1
            return self._approach(inp, live)
        bearing = _wrap(math.atan2(goal.xy[1] - y, goal.xy[0] - x) - heading)
        if abs(bearing) > math.radians(40) and self.self_correction and not _near_pair(self.faced, (x, y), goal.xy):
            self.faced.append(((x, y), goal.xy))
            return _turn_towards(bearing, self.geometry.turn_step_deg)  # once from here: it may be hidden from here
        return (self._toward(self._usable(inp, x, y), goal.xy, x, y) or self._retrace(inp, goal.stand, x, y, heading)
                or self._explore(inp, x, y, heading))

    def _retrace(self, inp: DecisionInput, stand: int, x: float, y: float, heading: float) -> str | None:
        """Back the way it came to where it stood when it saw something: the earliest stand on the way
        back that is in view with open floor to it, else face the next stand once."""
        back = [p for p in reversed(self.stands[stand:]) if math.dist(p, (x, y)) > 1.0]
        if not back:
            return None
        for p in reversed(back):  # the stand nearest the sighting first
            pixel = _floor_pixel(inp, p)
            if pixel is not None:
                return self._move(pixel, p, x, y, target=True)
        hop = back[0]
        bearing = _wrap(math.atan2(hop[1] - y, hop[0] - x) - heading)
        if self.self_correction and abs(bearing) > math.radians(40) and not _near_pair(self.faced, (x, y), hop):
            self.faced.append(((x, y), hop))
            return _turn_towards(bearing, self.geometry.turn_step_deg)
        return None

    def _approach(self, inp: DecisionInput, obj: DetectedObject) -> str:
        """A floor pixel short of the object, toward it; the object itself (the planner docks beside it)
        when that floor is under the camera or did not work; turn to face it when it is off to the side."""
        frame = inp.frame
        cam = np.array(frame.pose.position)
        x, y = float(cam[0]), float(cam[1])
        forward = frame.pose.rotation[:, 2]
        ang = math.atan2(forward[1], forward[0]) + obj.bearing
        reach = max(0.3, obj.distance - APPROACH_GAP)
        short = (x + reach * math.cos(ang), y + reach * math.sin(ang))
        pixel = _floor_pixel(inp, short)
        if pixel is not None and not self.failures:
            return self._move(pixel, short, x, y, target=True)
        if abs(obj.bearing) < math.radians(35):
            return self._move(tuple(obj.pixel), (obj.world[0], obj.world[1]), x, y, target=True)
        return _turn_towards(obj.bearing, self.geometry.turn_step_deg)

    # -- the route and exploration ---------------------------------------------------------------

    def _advance_route(self, x: float, y: float) -> None:
        """A route object within reach counts as reached, and so does everything named before it; a
        room only when it is the next item (a route may pass two bedrooms: the first is not the second)."""
        assert self.route is not None
        for i in range(len(self.route.items) - 1, self.reached - 1, -1):
            spot = self._where(self.route.items[i], x, y) if self._may_reach(i) else None
            if spot is not None and math.dist(spot, (x, y)) < PASSED:
                self.reached = i + 1
                self.direct.add(i)
                return

    def _may_reach(self, i: int) -> bool:
        assert self.route is not None
        return self.route.items[i].kind == "object" or i == self.reached

    def _where(self, item: Mention, x: float, y: float) -> tuple[float, float] | None:
        """Where a route item is, if seen: the one object that fits it, or the nearest object typical of the room."""
        if item.kind == "object":
            fits = [s for s in self.memory if s.label == item.name and
                    (not item.colour or colour_score(s.colours, item.colour) >= COLOUR_MATCH)]
            return fits[0].xy if len(fits) == 1 else None  # several: cannot tell which
        goal = self.route.goal.name if self.route and self.route.goal else None
        typical = [s for s in self.memory if s.label in ROOM_OBJECTS.get(item.name, ()) and s.label != goal]
        return min((s.xy for s in typical), key=lambda xy: math.dist(xy, (x, y)), default=None)

    def _next_spot(self, x: float, y: float) -> tuple[float, float] | None:
        """The furthest route item ahead that has been seen (later items first: they are nearer the goal)."""
        assert self.route is not None
        for i in range(len(self.route.items) - 1, self.reached - 1, -1):
            spot = self._where(self.route.items[i], x, y) if self._may_reach(i) else None
            if spot is not None:
                return spot
        return None

    def _explore(self, inp: DecisionInput, x: float, y: float, heading: float) -> str:
        """Toward the next seen route item, else the best remembered frontiers; face one when out of view.

        A target faced once from here that still no candidate gets nearer is given up from here;
        with no target left it takes the candidate that reaches the most new ground, and with no
        candidate in view it drives onto open floor after two turns in a row.
        """
        usable = self._usable(inp, x, y)
        for target in self._targets(x, y):
            if _near_pair(self.given_up, (x, y), target):
                continue
            step = self._toward(usable, target, x, y)
            if step is not None:
                return step
            bearing = _wrap(math.atan2(target[1] - y, target[0] - x) - heading)
            if self.self_correction and abs(bearing) > math.radians(40) and not _near_pair(self.faced, (x, y), target):
                self.faced.append(((x, y), target))
                return _turn_towards(bearing, self.geometry.turn_step_deg)
            self.given_up.append(((x, y), target))
        if usable:
            cand = self._newest_ground(usable)
            return self._move(cand.pixel, (cand.world[0], cand.world[1]), x, y)
        if self.self_correction and self.failures >= 2:
            self.failures = 0
            return _turn_towards(math.pi, self.geometry.turn_step_deg)  # stuck against something: face the other way
        if self.self_correction and self.turns >= 2:
            floor = _open_floor(inp)
            if floor is not None:
                return self._move(floor[0], floor[1], x, y, target=True)
        return actions_text(["left"] * round(90 / self.geometry.turn_step_deg))

    def _targets(self, x: float, y: float) -> list[tuple[float, float]]:
        """Where to head, best first: the next seen route item, then the three best frontiers."""
        spot = self._next_spot(x, y)
        return ([spot] if spot is not None else []) + self._best_frontiers(x, y)[:3]

    def _newest_ground(self, candidates: list):  # noqa: ANN202 - a CandidateWaypoint
        """The candidate farthest from everywhere it has stood (capped: beyond 3 m all are new)."""
        return max(candidates, key=lambda c: min(3.0, min(math.dist(c.world[:2], v) for v in self.visited)))

    def _best_frontiers(self, x: float, y: float) -> list[tuple[float, float]]:
        """New ground, not far, and along the way the route starts (its opening turn, else straight on)."""
        assert self.start is not None and self.route is not None
        sx, sy, sh = self.start
        leaving_start = math.dist((x, y), (sx, sy)) < 3.0 and self.reached == 0
        wanted = sh + (self.route.opening_turn or 0.0)

        def score(f: tuple[float, float]) -> float:
            novelty = min(3.0, min(math.dist(f, v) for v in self.visited))
            value = novelty - 0.35 * math.dist(f, (x, y))
            if leaving_start:
                value += 1.5 * math.cos(_wrap(math.atan2(f[1] - sy, f[0] - sx) - wanted))
            return value

        return sorted(self.frontiers, key=score, reverse=True)

    def _toward(self, candidates: list, spot: tuple[float, float], x: float, y: float) -> str | None:
        """The candidate that gets nearest the spot, if it gets nearer than standing still."""
        here = math.dist((x, y), spot)
        best = min(candidates, key=lambda c: math.dist(c.world[:2], spot), default=None)
        if best is None or math.dist(best.world[:2], spot) > here - 0.5:
            return None
        return self._move(best.pixel, (best.world[0], best.world[1]), x, y)

    def _should_scan(self, x: float, y: float) -> bool:
        """A full look around at every new place (over ``scan_spacing`` from every earlier one)."""
        if self.scan_left > 0:
            self.scan_left -= 1
            return True
        if all(math.dist(s, (x, y)) > self.scan_spacing for s in self.scans):
            self.scans.append((x, y))
            self.scan_left = self.scan_turns - 1
            return True
        return False


def _near_pair(pairs: list[tuple[tuple[float, float], tuple[float, float]]], here: tuple[float, float],
               target: tuple[float, float]) -> bool:
    """Whether (here, target) is one of the pairs, give or take a metre from and ``FAILED_NEAR`` to."""
    return any(math.dist(frm, here) < 1.0 and math.dist(to, target) < FAILED_NEAR for frm, to in pairs)


def _turn_towards(bearing: float, turn_deg: float) -> str:
    """Primitive turns (of ``turn_deg``) that face a bearing (radians, left positive), at most 180 degrees at once."""
    n = max(1, min(round(180 / turn_deg), round(abs(math.degrees(bearing)) / turn_deg)))
    return actions_text(["left" if bearing > 0 else "right"] * n)


def _floor_pixel(inp: DecisionInput, xy: tuple[float, float]) -> tuple[float, float] | None:
    """The pixel of a floor point, if it is in view and depth shows nothing in front of it."""
    frame = inp.frame
    point = np.array([[xy[0], xy[1], frame.pose.position[2] - inp.geometry.camera_height]])
    proj = project_to_image(frame.intrinsics, frame.pose, point)
    if not proj.in_image[0]:
        return None
    size = (frame.intrinsics.width, frame.intrinsics.height)
    u, v = (int(np.clip(round(c), 0, n - 1)) for c, n in zip(proj.pixels[0], size, strict=True))
    seen = float(depth_of(frame)[v, u])
    return (float(u), float(v)) if np.isfinite(seen) and seen >= 0.9 * float(proj.depth[0]) else None


def _open_floor(inp: DecisionInput) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The pixel (and floor point) of the farthest floor ahead, within 40 degrees, that depth shows unobstructed."""
    pose = inp.frame.pose
    forward = pose.rotation[:, 2]
    heading = math.atan2(forward[1], forward[0])
    for reach in (3.0, 2.0, 1.2):
        for off in np.radians([0, 15, -15, 30, -30, 40, -40]):
            xy = (pose.position[0] + reach * math.cos(heading + off), pose.position[1] + reach * math.sin(heading + off))
            pixel = _floor_pixel(inp, xy)
            if pixel is not None:
                return pixel, xy
    return None


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@backends.register("rules")
def _rules(settings: BrainSettings, task: Task) -> RulesPolicy:
    """A fresh memory per task; the task's ablations switch off fine-grained actions or perception queries."""
    return RulesPolicy(perception=settings.perception, ablations=frozenset(task.options.ablations or ()))

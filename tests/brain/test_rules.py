"""The rules brain: its reading of instructions (the simulator's phrasings, and others) and its choice of goal."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel
import pytest

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.backends.rules import RulesPolicy, mentioned_objects, read_instruction
from agentvln.services.brain.dialects.agentvln import parse
from agentvln.services.sim.episodes import generate_split
from agentvln.shared.geometry import camera_pose, floor_distance_and_bearing, project_to_image
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame


@pytest.mark.parametrize(("instruction", "expected"), [
    ("Walk past the blue sofa, turn left into the kitchen and stop at the fridge.", ["sofa", "fridge"]),
    ("Go by the coffee table and wait beside the white refrigerator.", ["coffee_table", "fridge"]),
    ("Head for the couch, then stop in front of the potted plant.", ["sofa", "plant"]),
    ("Leave the bathroom; your goal is the washing machine in the kitchen.", ["washing_machine"]),
    ("Turn around. Pass the beds on your right and stop next to the bedside table.", ["bed", "nightstand"]),
    ("Just go somewhere nice.", []),
])
def test_objects_in_the_order_they_are_named(instruction: str, expected: list[str]) -> None:
    assert mentioned_objects(instruction) == expected


def test_the_goal_of_generated_instructions_is_found() -> None:
    """On the simulator's own episodes the last object named is the goal's category."""
    episodes = [e for _, eps in generate_split("val_unseen", 6, 5) for e in eps]
    hits = sum(mentioned_objects(e.instruction.instruction_text)[-1:] == [e.info["goal_category"]] for e in episodes)
    assert hits / len(episodes) >= 0.95


# -- reading a route ----------------------------------------------------------------------------

def test_the_route_keeps_colours_rooms_and_the_opening_turn() -> None:
    route = read_instruction("Turn around, walk past the grey plant on your left and go into the kitchen. "
                             "Stop by the white fridge in the kitchen.")
    assert route.goal is not None and (route.goal.name, route.goal.colour) == ("fridge", "white")
    assert route.goal_room == "kitchen"
    assert [(m.kind, m.name, m.colour) for m in route.items] == [("object", "plant", "grey"), ("room", "kitchen", None)]
    assert route.opening_turn == pytest.approx(math.pi)


@pytest.mark.parametrize(("instruction", "goal", "colour", "room", "items", "turn"), [
    ("Head out of the bedroom, then find the red couch in the lounge and wait there.",
     "sofa", "red", "living_room", [], None),  # the room left is where it starts, not a place to reach
    ("Make a right. Continue down the corridor past the gray cupboards; the goal is the desk in the study.",
     "desk", None, "office", [("room", "hallway"), ("object", "cabinet")], -math.pi / 2),
    ("Go forward to the kitchen counter and wait by the silver cooker.",
     "oven", "silver", None, [("object", "counter")], None),  # "kitchen counter" is an object, not a room
])
def test_routes_from_phrasings_the_simulator_never_uses(instruction: str, goal: str, colour: str | None,
                                                        room: str | None, items: list, turn: float | None) -> None:
    route = read_instruction(instruction)
    assert route.goal is not None and (route.goal.name, route.goal.colour, route.goal_room) == (goal, colour, room)
    assert [(m.kind, m.name) for m in route.items] == items
    assert route.opening_turn == (pytest.approx(turn) if turn is not None else None)


def test_the_goal_colour_of_generated_instructions_is_the_goal_objects() -> None:
    """Where the simulator's instruction says the goal's colour, the route reads that colour."""
    checked = 0
    for scene, episodes in generate_split("val_seen", 6, 5):
        for e in episodes:
            goal = read_instruction(e.instruction.instruction_text).goal
            assert goal is not None and goal.name == e.info["goal_category"]
            if goal.colour is not None:
                assert goal.colour == scene.object(e.info["goal_instance"]).colour, e.instruction.instruction_text
                checked += 1
    assert checked >= 5


# -- choosing the goal --------------------------------------------------------------------------

K = CameraIntrinsics.from_hfov(640, 480, 110.0)
POSE = camera_pose(Pose.from_planar(0.0, 0.0, 0.0), 1.25)  # at the origin, looking along +x


def seen(label: str, x: float, y: float, colours: dict[str, float]) -> dict:
    """A detection as perception/detect returns it, for an object standing at (x, y)."""
    world = np.array([x, y, 0.4])
    distance, bearing = floor_distance_and_bearing(POSE, world)
    u, v = project_to_image(K, POSE, world[None]).pixels[0]
    return {"label": label, "instance": None, "box": (int(u) - 40, int(v) - 40, int(u) + 40, int(v) + 40),
            "pixel": (float(u), float(v)), "pixels": 6400, "depth": distance, "world": tuple(world),
            "distance": distance, "bearing": bearing, "colour": next(iter(colours)), "colours": colours}


class Detect:
    """perception/detect's stand-in: the same objects in view at every call."""

    def __init__(self, objects: list[dict]) -> None:
        self.objects = objects

    async def call(self, skill: str, request: object, *, output: type[BaseModel], timeout: float = 0) -> BaseModel:
        assert skill == "perception/detect"  # validated like SkillClient.call(output=...) does
        return output.model_validate({"objects": self.objects, "detector": "test", "frame_seq": 0})


def view(instruction: str, objects: list[dict]) -> DecisionInput:
    frame = RGBDFrame(seq=0, stamp=0.0, intrinsics=K, pose=POSE, rgb=np.zeros((480, 640, 3), np.uint8),
                      depth=np.full((480, 640), 20.0, np.float32))  # nothing in front of the floor
    return DecisionInput(instruction=instruction, prompt="", images=[], frame=frame, candidates=[], decision=0,
                         client=Detect(objects))  # type: ignore[arg-type]


def side(output: str) -> str:
    parsed = parse(output)
    assert parsed.kind == "target" and parsed.pixel is not None, output
    return "left" if parsed.pixel[0] < K.cx else "right"


BLUE_NEAR = seen("armchair", 0.8, 0.3, {"blue": 0.9, "black": 0.1})  # within reach, on the left
GREEN_FAR = seen("armchair", 2.5, -1.2, {"green": 0.85, "black": 0.15})  # 2.8 m away, on the right


async def test_the_colour_named_picks_the_goal_over_a_nearer_one_of_its_kind() -> None:
    """The old policy stopped at the first armchair within reach; the green one is the goal."""
    out = (await RulesPolicy().decide(view("Pass the table and stop next to the green armchair.", [BLUE_NEAR, GREEN_FAR]))).text
    assert out != "STOP" and side(out) == "right"
    out = (await RulesPolicy().decide(view("Pass the table and stop next to the blue armchair.", [BLUE_NEAR, GREEN_FAR]))).text
    assert out == "STOP"


async def test_no_object_of_the_colour_named_is_not_the_goal() -> None:
    out = (await RulesPolicy().decide(view("Stop by the red armchair.", [BLUE_NEAR, GREEN_FAR]))).text
    assert parse(out).kind == "actions"  # looks around for it instead of approaching either


async def test_the_room_named_picks_the_goal_by_what_stands_near_it() -> None:
    """Two black bookshelves: one seen with a desk (an office), one with a sofa and a tv (a living room)."""
    office = [seen("bookshelf", 3.0, 1.5, {"black": 0.8, "red": 0.2}), seen("desk", 3.5, 2.6, {"brown": 1.0})]
    living = [seen("bookshelf", 3.0, -1.5, {"black": 0.8, "blue": 0.2}), seen("sofa", 2.6, -2.6, {"grey": 1.0}),
              seen("tv", 3.6, -2.8, {"black": 1.0})]
    instruction = "Walk into the office and stop in front of the black bookshelf in the office."
    assert side((await RulesPolicy().decide(view(instruction, living + office))).text) == "left"
    instruction = "Walk into the living room and stop in front of the black bookshelf in the living room."
    assert side((await RulesPolicy().decide(view(instruction, office + living))).text) == "right"

"""The one scene description everything in the simulator is derived from.

An apartment is rooms (axis-aligned rectangles), doorways, wall pieces and furniture objects, each
object a handful of primitive parts (boxes, vertical cylinders, spheres) with a category, a colour
name and the room it stands in. The MuJoCo model, the navigability grid, collision, geodesics and
the words of the instructions all come from this one structure, so they cannot disagree.

World frame: metres, z up, the apartment spans [0, width] x [0, depth] on the floor.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from agentvln.shared.contracts.vocabulary import STRUCTURE

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]

WALL_HEIGHT = 2.6
WALL_THICKNESS = 0.1
DOOR_HEIGHT = 2.1
OBSTACLE_BAND = (0.05, 1.5)  # parts overlapping these heights block a floor robot


class Part(BaseModel):
    """One primitive. ``size`` is MuJoCo's: box half-extents; cylinder (radius, half-height); sphere (radius,)."""

    model_config = ConfigDict(frozen=True)

    kind: Literal["box", "cylinder", "sphere"]
    center: Vec3
    size: tuple[float, ...]
    rgb: Vec3

    @property
    def z_range(self) -> tuple[float, float]:
        half = {"box": lambda s: s[2], "cylinder": lambda s: s[1], "sphere": lambda s: s[0]}[self.kind](self.size)
        return self.center[2] - half, self.center[2] + half

    @property
    def blocks_floor(self) -> bool:
        lo, hi = self.z_range
        return hi > OBSTACLE_BAND[0] and lo < OBSTACLE_BAND[1]

    @property
    def radius_xy(self) -> float:
        return self.size[0]


class SceneObject(BaseModel):
    """A named thing in the scene: furniture, or structure (walls, floors, ceilings)."""

    model_config = ConfigDict(frozen=True)

    instance: int = Field(ge=1, description="instance id in the segmentation image")
    category: str
    colour: str = ""
    room: int = Field(default=-1, description="index of the room it stands in; -1 for structure between rooms")
    parts: list[Part]
    position: Vec2 = Field(description="centre of its footprint on the floor")
    yaw: float = 0.0

    @property
    def name(self) -> str:
        """What an instruction calls it: 'blue sofa'."""
        word = self.category.replace("_", " ")
        return f"{self.colour} {word}".strip()

    @property
    def is_structure(self) -> bool:
        return self.category in STRUCTURE_CATEGORIES


STRUCTURE_CATEGORIES = STRUCTURE


class Room(BaseModel):
    model_config = ConfigDict(frozen=True)

    index: int
    type: str
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def name(self) -> str:
        return self.type.replace("_", " ")

    @property
    def center(self) -> Vec2:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1


class Doorway(BaseModel):
    """A gap in the wall on the line ``axis = coord`` ('x': a wall at x = coord), centred at ``center``."""

    model_config = ConfigDict(frozen=True)

    rooms: tuple[int, int]
    axis: Literal["x", "y"]
    coord: float
    center: float
    width: float = 1.0

    @property
    def position(self) -> Vec2:
        return (self.coord, self.center) if self.axis == "x" else (self.center, self.coord)


class Scene(BaseModel):
    """A whole apartment."""

    scene_id: str
    generator: str
    seed: int
    width: float
    depth: float
    wall_height: float = WALL_HEIGHT
    rooms: list[Room]
    doors: list[Doorway]
    objects: list[SceneObject]
    floor_colours: dict[int, tuple[Vec3, Vec3]] = Field(default_factory=dict, description="room -> checker colours")

    def room_at(self, x: float, y: float) -> Room | None:
        for room in self.rooms:
            if room.contains(x, y):
                return room
        return None

    @property
    def furniture(self) -> list[SceneObject]:
        return [o for o in self.objects if not o.is_structure]

    def instance_categories(self) -> dict[int, str]:
        return {o.instance: o.category for o in self.objects}

    def object(self, instance: int) -> SceneObject:
        for o in self.objects:
            if o.instance == instance:
                return o
        raise KeyError(f"no object with instance id {instance} in {self.scene_id}")


def rotate_part(part: Part, yaw_quarter: int, origin: Vec2) -> Part:
    """Rotate a part laid out around (0, 0) by a multiple of 90 degrees and move it to ``origin``."""
    x, y, z = part.center
    for _ in range(yaw_quarter % 4):
        x, y = -y, x
    size = part.size
    if part.kind == "box" and yaw_quarter % 2 == 1:
        size = (size[1], size[0], size[2])
    return Part(kind=part.kind, center=(origin[0] + x, origin[1] + y, z), size=size, rgb=part.rgb)


def yaw_of_quarter(yaw_quarter: int) -> float:
    return (yaw_quarter % 4) * math.pi / 2

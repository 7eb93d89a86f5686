"""The perception service's contract: `perceive`, `pixel_to_world`, `detect`, `measure` and `map`.

Perception skills have tau = 0: they return augmented observations (candidate waypoints as visual
prompts, 3D points, objects, answers, maps) and never move the body.
"""

from __future__ import annotations

from enum import Enum
from typing import Literal

from pydantic import BaseModel, Field

from agentvln.shared.contracts.fields import FiniteFloat
from agentvln.shared.arrays import Blob, NDArray
from agentvln.shared.messages import CandidateWaypoint, RGBDFrame


class PerceptionError(str, Enum):
    """Codes of the errors perception's skills reply with (``SkillReplyError.code``)."""

    PIXEL_OUT_OF_IMAGE = "pixel_out_of_image"
    NO_DETECTOR = "no_detector"  # none configured, or it cannot run on this body / frame
    DETECTOR_FAILED = "detector_failed"  # the detector plug-in raised
    NO_FRAME = "no_frame"  # no frame has arrived and the body did not give one
    STALE_FRAME = "stale_frame"  # a frame_seq perception no longer holds (or never perceived)
    NO_INSTANCES = "no_instances"  # instance ids asked of a body without them (a real robot)
    NO_TRUTH = "no_truth"  # the privileged map needs a simulator body
    BAD_FRAME = "bad_frame"  # a frame given in the request is not physically possible


class PerceiveRequest(BaseModel):
    frame_seq: int | None = Field(default=None, ge=0, description="the body's frame of this number (the one the "
                                                                   "brain observed): from sensor/rgbd, else fetched from "
                                                                   "the body; stale_frame once it holds it no longer")
    frame: RGBDFrame | None = Field(default=None, description="a frame to use; neither: the body's latest")
    source: Literal["depth", "truth"] = Field(
        default="depth", description="depth: the map built from depth and pose; truth: the simulator's privileged map")
    overlay: bool = Field(default=False, description="also return the frame with numbered markers drawn")
    overlay_format: Literal["jpeg", "png"] = "jpeg"
    marker_radius: int = Field(default=11, ge=2, le=60)
    marker_colour: tuple[int, int, int] = Field(default=(40, 200, 60), description="RGB")
    numbers: bool = True
    reset_map: bool = Field(default=False, description="start a new map first")


class PerceiveResult(BaseModel):
    candidates: list[CandidateWaypoint]
    source: Literal["depth", "truth"]
    frame_seq: int
    pose: tuple[float, float, float] = Field(description="camera x, y and heading (radians) of this decision")
    image_size: tuple[int, int] = Field(description="(width, height) the pixels refer to")
    coordinates: str = Field(description="the candidates as the official prompt writes them: [(u, v), ...]")
    overlay: Blob | None = Field(default=None, description="JPEG/PNG of the frame with the visual prompts")
    explored_m2: float


class PixelRequest(BaseModel):
    u: FiniteFloat
    v: FiniteFloat
    patch_radius: int = Field(default=3, ge=0, le=20, description="median depth over a (2r+1)^2 patch")
    frame_seq: int | None = Field(default=None, ge=0, description="a frame perceive was given (the image a decision "
                                                                   "saw); refused with stale_frame once no longer held")
    frame: RGBDFrame | None = Field(default=None, description="a frame to use; neither: the body's latest frame")


class PixelResult(BaseModel):
    world: tuple[float, float, float]
    camera: tuple[float, float, float] = Field(description="in the frame's camera frame (x right, y down, z forward)")
    depth: float
    method: Literal["depth", "floor_ray"] = Field(description="floor_ray: no depth there, the ray met the floor")
    distance: float
    bearing: float
    frame_seq: int


class DetectRequest(BaseModel):
    labels: list[str] | None = Field(default=None, description="only these (synonyms understood); default all")
    min_pixels: int = Field(default=60, ge=1)


class DetectedObject(BaseModel):
    label: str
    instance: int | None
    box: tuple[int, int, int, int] = Field(description="u0, v0, u1, v1 in the full-resolution image")
    pixel: tuple[float, float] = Field(description="mask centroid")
    pixels: int
    depth: float = Field(description="median depth of the mask, metres")
    world: tuple[float, float, float]
    distance: float
    bearing: float
    colour: str | None = Field(default=None, description="the most frequent colour name of the mask's RGB pixels")
    colours: dict[str, float] = Field(default_factory=dict, description="colour name -> fraction of the mask (>= 0.05), "
                                                                         "largest first; names: vocabulary.COLOUR_NAMES")
    score: float | None = Field(default=None, description="a learned detector's confidence, 0..1 (owlv2: its sigmoid "
                                                          "score); None for the simulator's exact masks")


class DetectResult(BaseModel):
    objects: list[DetectedObject]
    detector: str = Field(description="the detector's name; sim-instances: the simulator stand-in (exact masks "
                                      "from the renderer)")
    frame_seq: int


class MeasureRequest(BaseModel):
    """A question in words, or one structured form: pixel, label, or direction."""

    question: str | None = Field(default=None, max_length=500,
                                 description='e.g. "How far is the sofa <355, 380> in front of me?"')
    pixel: tuple[float, float] | None = None
    frame_seq: int | None = Field(default=None, ge=0, description="the perceived frame a pixel is in; default: the "
                                                                   "body's latest frame")
    label: str | None = Field(default=None, max_length=64, description="an object category or synonym")
    direction: Literal["ahead", "left", "right"] | None = Field(default=None, description="free space that way")


class MapRequest(BaseModel):
    png: bool = Field(default=True, description="include a PNG picture (north up)")
    raw: bool = Field(default=False, description="include the raw grid and costmap arrays")
    trajectory: bool = Field(default=True, description="draw the camera trajectory on the PNG")
    pixels_per_cell: int = Field(default=2, ge=1, le=10)


class MapResult(BaseModel):
    resolution: float = Field(description="metres per cell")
    origin: tuple[float, float] = Field(description="world (x, y) of cell (0, 0)'s corner; row = y, col = x")
    shape: tuple[int, int]
    grid: NDArray | None = Field(default=None, description="uint8: 0 unknown, 1 free, 2 occupied")
    costmap: NDArray | None = Field(default=None, description="uint8: 0 free .. 253 inflated, 254 lethal, 255 unknown")
    png: Blob | None = None
    explored_m2: float
    frames: int
    updated_at: float = Field(description="wall-clock time of the last frame mapped (0: none)")


class Answer(BaseModel):
    """A measured answer: the `measure` skill's reply."""

    answered: bool = Field(description="false: the question could not be answered (the text says why)")
    answer: str
    kind: str | None = None
    distance: float | None = None
    bearing: float | None = None
    pixel: tuple[float, float] | None = None
    world: tuple[float, float, float] | None = None
    label: str | None = None
    bounded_by: Literal["obstacle", "unknown", "range"] | None = Field(
        default=None, description="free space: what ends it - an obstacle, unmapped space (the distance is a "
                                  "lower bound), or the 8 m range")

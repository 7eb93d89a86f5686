"""Perception skills (tau = 0): `perceive`, `measure`, `detect`, `pixel_to_world`, `map`."""

from __future__ import annotations

import asyncio
import math

import cv2
import numpy as np

from agentvln.services.perception.candidates import candidates_from_map
from agentvln.services.perception.detect import Detection, QueryRejected, label_matches
from agentvln.services.perception.measure import HELP, answer_free_space, answer_object, answer_pixel, parse_question
from agentvln.services.perception.occupancy import FREE, OCCUPIED, UNKNOWN
from agentvln.shared.visual_prompt import MarkerStyle, draw_candidates, encode_image
from agentvln.services.perception.pixel import PixelOutOfImage, pixel_to_world as _pixel_to_world
from agentvln.services.perception.state import PerceptionState
from agentvln.shared.contracts.perception import (Answer, DetectedObject, DetectRequest, DetectResult, MapRequest,
                                                  MapResult, MeasureRequest, PerceiveRequest, PerceiveResult,
                                                  PerceptionError, PixelRequest, PixelResult)
from agentvln.shared.contracts.vocabulary import Cost
from agentvln.shared.messages import RGBDFrame
from agentvln.shared.skills import ErrorCode, SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("perception")


def _state(ctx: SkillContext) -> PerceptionState:
    return ctx.state  # type: ignore[no-any-return]


def _heading(frame: RGBDFrame) -> float:
    forward = frame.pose.rotation[:, 2]
    return math.atan2(forward[1], forward[0])


# -- perceive ------------------------------------------------------------------------------------

@skills.skill(tau=Tau.PERCEPTION)
async def perceive(request: PerceiveRequest, ctx: SkillContext) -> PerceiveResult:
    """Integrate an RGB-D frame (given, by number, or the latest) into the map; return the candidate waypoints in
    view as visual prompts."""
    state = _state(ctx)
    if request.frame is not None:
        frame = request.frame
    elif request.frame_seq is not None:
        frame = await state.numbered_frame(request.frame_seq)
    else:
        frame = (await state.fresh_frame())[0]
    async with state.lock:
        if request.reset_map:
            state.reset()
        state.integrate_pending()
        state.integrate(frame)
        state.remember(frame)  # what pixels picked in this image refer to (pixel_to_world, measure)
        if request.source == "truth":
            truth = await state.truth_map()
            half_fov = math.atan((frame.intrinsics.width / 2) / frame.intrinsics.fx)
            truth.reveal(frame.pose.position[0], frame.pose.position[1], _heading(frame), half_fov)
            floor = frame.pose.position[2] - state.camera_height
            candidates = candidates_from_map(truth.map, frame, state.candidate_config, classes=truth.classes(),
                                             source="truth", floor_z=floor)
        else:
            candidates = candidates_from_map(state.map, frame, state.candidate_config)
        explored = float(state.map.explored().sum()) * state.map.config.resolution ** 2
    overlay = None
    if request.overlay:
        style = MarkerStyle(radius=request.marker_radius, fill=request.marker_colour, numbers=request.numbers)
        overlay = encode_image(draw_candidates(frame.rgb, candidates, style), request.overlay_format)
    coords = "[" + ", ".join(f"({int(c.pixel[0])}, {int(c.pixel[1])})" for c in candidates) + "]"
    cam = frame.pose.position
    result = PerceiveResult(candidates=candidates, source=request.source, frame_seq=frame.seq,
                            pose=(cam[0], cam[1], _heading(frame)),
                            image_size=(frame.intrinsics.width, frame.intrinsics.height),
                            coordinates=coords, overlay=overlay, explored_m2=explored)
    state.publish_candidates(result.model_dump_json(include={"candidates", "frame_seq", "source"}))
    return result


# -- pixel_to_world ----------------------------------------------------------------------------

async def _frame_for(state: PerceptionState, seq: int | None, given: RGBDFrame | None = None) -> RGBDFrame:
    """The frame a pixel refers to: the given one, else the perceived frame ``seq``, else the body's latest."""
    if given is not None:
        return given
    if seq is not None:
        return state.perceived_frame(seq)
    return (await state.fresh_frame())[0]


@skills.skill(tau=Tau.PERCEPTION)
async def pixel_to_world(request: PixelRequest, ctx: SkillContext) -> PixelResult:
    """Back-project an image pixel to a 3D world point with robust depth (equations 6-7)."""
    state = _state(ctx)
    frame = await _frame_for(state, request.frame_seq, request.frame)
    try:
        p = _pixel_to_world(frame, request.u, request.v, radius=request.patch_radius,
                            camera_height=state.camera_height)
    except PixelOutOfImage as exc:
        raise SkillError(PerceptionError.PIXEL_OUT_OF_IMAGE, str(exc)) from None
    return PixelResult(world=p.world, camera=p.camera, depth=p.depth, method=p.method, distance=p.distance,
                       bearing=p.bearing, frame_seq=frame.seq)


# -- detect --------------------------------------------------------------------------------------

async def _detections(state: PerceptionState, min_pixels: int,
                      labels: list[str] | None = None) -> tuple[list[Detection], RGBDFrame]:
    """The configured detector on the body's latest frame, filtered by size and label.

    No detector (setting ``none``), a simulator detector on a body without instance ids, or a
    detector that fails: a ``no_detector`` / ``detector_failed`` SkillError, never a bare exception;
    labels an open-vocabulary detector cannot take as queries: ``invalid_input``.
    """
    detector = state.detector
    if detector is None:
        raise SkillError(PerceptionError.NO_DETECTOR, "no object detector is configured (perception setting detector = none); "
                                        "set it to sim-instances in the simulator or to module:Class for a real one")
    try:
        if detector.needs_instances:
            frame, categories = await state.fresh_frame(instances=True)
        else:
            frame, categories = (await state.fresh_frame())[0], None
    except SkillError as exc:
        if exc.code != PerceptionError.NO_INSTANCES:
            raise
        raise SkillError(PerceptionError.NO_DETECTOR, f"the {detector.name} detector needs a simulator body ({exc.detail}); "
                                        "configure a real detector (module:Class) or none") from None
    try:
        found = await asyncio.to_thread(detector.detect, frame, categories, labels)
    except QueryRejected as exc:
        raise SkillError(ErrorCode.INVALID_INPUT, f"the {detector.name} detector cannot take these labels: {exc}") from None
    except ValueError as exc:
        raise SkillError(PerceptionError.NO_DETECTOR, f"the {detector.name} detector cannot run on this frame: {exc}") from None
    except Exception as exc:  # a plug-in's failure is reported, not raised through the skill framework
        raise SkillError(PerceptionError.DETECTOR_FAILED,
                         f"the {detector.name} detector failed: {type(exc).__name__}: {exc}") from None
    found = [d for d in found if d.pixels >= min_pixels]
    if labels:
        found = [d for d in found if any(label_matches(d.label, q) for q in labels)]
    return found, frame


@skills.skill(tau=Tau.PERCEPTION)
async def detect(request: DetectRequest, ctx: SkillContext) -> DetectResult:
    """Objects in view: label, box, mask centroid pixel, median depth, world position and colour names."""
    state = _state(ctx)
    found, frame = await _detections(state, request.min_pixels, request.labels or None)
    objects = [DetectedObject(**{k: getattr(d, k) for k in DetectedObject.model_fields}) for d in found]
    assert state.detector is not None  # _detections refused otherwise
    return DetectResult(objects=objects, detector=state.detector.name, frame_seq=frame.seq)


# -- measure -------------------------------------------------------------------------------------

@skills.skill(tau=Tau.PERCEPTION)
async def measure(request: MeasureRequest, ctx: SkillContext) -> Answer:
    """Answer a geometric question about the current view (distance and bearing to a pixel or object, free space)."""
    state = _state(ctx)
    pixel, label, direction = request.pixel, request.label, request.direction
    if request.question is not None:
        parsed, mentioned = parse_question(request.question)
        if parsed is None:
            return Answer(answered=False, answer=f"I cannot answer that. {HELP}")
        pixel = parsed.pixel or pixel
        label = parsed.label or label
        direction = parsed.direction or direction
    if pixel is None and label is None and direction is None:
        return Answer(answered=False, answer=f"Nothing to measure. {HELP}")
    if direction is not None and pixel is None and label is None:
        frame = (await state.fresh_frame())[0]  # free space around the robot as it stands now
        async with state.lock:
            state.integrate_pending()
            state.integrate(frame)
            cam = frame.pose.position
            return answer_free_space(state.map, cam[0], cam[1], _heading(frame), direction)
    if pixel is not None:
        return answer_pixel(await _frame_for(state, request.frame_seq), pixel, label, state.camera_height)
    assert label is not None
    try:
        found, _ = await _detections(state, 60, [label])
    except SkillError as exc:
        if exc.code not in (PerceptionError.NO_DETECTOR, PerceptionError.DETECTOR_FAILED, ErrorCode.INVALID_INPUT):
            raise
        return Answer(answered=False, answer=f"I cannot answer: {exc.detail.rstrip('.')}.", kind="object", label=label)
    return answer_object(found, label)


# -- map -----------------------------------------------------------------------------------------

def costmap(classes: np.ndarray, clearance: np.ndarray, radius: float, margin: float) -> np.ndarray:
    """Nav2-style costs: lethal on obstacles, inscribed within the radius, decaying through the margin."""
    cost = np.zeros(classes.shape, np.uint8)
    inflated = clearance <= radius + margin
    ramp = np.clip(1.0 - (clearance - radius) / max(margin, 1e-6), 0.0, 1.0)
    cost[inflated] = (ramp[inflated] * (Cost.MAX_INFLATED - 1)).astype(np.uint8) + 1
    cost[clearance <= radius] = Cost.INSCRIBED
    cost[classes == OCCUPIED] = Cost.LETHAL
    cost[classes == UNKNOWN] = Cost.UNKNOWN
    return cost


@skills.skill(tau=Tau.PERCEPTION)
async def map(request: MapRequest, ctx: SkillContext) -> MapResult:  # noqa: A001 - the skill's name
    """The occupancy grid (PNG and raw, with resolution and origin) and the planner's costmap."""
    state = _state(ctx)
    async with state.lock:
        state.integrate_pending()
        m = state.map
        classes = m.classes()
        clearance = m.clearance(classes)
        trajectory = list(state.trajectory)
    png = _map_png(m, classes, trajectory if request.trajectory else [], request.pixels_per_cell) if request.png else None
    raw = request.raw and classes.size > 0
    return MapResult(resolution=m.config.resolution, origin=m.origin, shape=classes.shape,  # type: ignore[arg-type]
                     grid=classes if raw else None,
                     costmap=(costmap(classes, clearance, state.robot_radius, state.settings.costmap_margin)
                              if raw else None),
                     png=png, explored_m2=float((classes != UNKNOWN).sum()) * m.config.resolution ** 2, frames=m.frames,
                     updated_at=m.updated_at)


def _map_png(m, classes: np.ndarray, trajectory: list[tuple[float, float]], scale: int) -> bytes:  # noqa: ANN001
    if classes.size == 0:
        return encode_image(np.full((8, 8, 3), 128, np.uint8), "png")
    img = np.full(classes.shape + (3,), 128, np.uint8)
    img[classes == FREE] = (235, 235, 235)
    img[classes == OCCUPIED] = (30, 30, 30)
    img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    if len(trajectory) >= 2:
        rows, cols = m.cell(np.array([p[0] for p in trajectory]), np.array([p[1] for p in trajectory]))
        pts = np.stack([cols * scale + scale // 2, rows * scale + scale // 2], axis=1).astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, (30, 90, 220), 1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in pts[-1]), max(2, scale * 2), (240, 120, 20), -1)
    return encode_image(img[::-1].copy(), "png")  # north up

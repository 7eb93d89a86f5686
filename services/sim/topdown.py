"""A top-down picture of a scene: rooms, walls, furniture, a path and the agent, as an image.

Used by the dashboard and the evaluation plots; ``render_topdown`` returns an RGB uint8 array and
``topdown_png`` its PNG bytes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from agentvln.services.sim.scene import Scene


def render_topdown(scene: Scene, *, pixels_per_metre: float = 50.0, path: Sequence[tuple[float, float]] = (),
                   reference: Sequence[tuple[float, float]] = (), agent: tuple[float, float, float] | None = None,
                   goal: tuple[float, float] | None = None, goal_radius: float = 0.0,
                   labels: bool = True) -> np.ndarray:
    """RGB image, north (+y) up. ``agent`` is (x, y, yaw)."""
    s = pixels_per_metre
    margin = 20
    w, h = int(scene.width * s) + 2 * margin, int(scene.depth * s) + 2 * margin

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round(margin + x * s)), int(round(h - margin - y * s))

    img = np.full((h, w, 3), 255, np.uint8)
    for room in scene.rooms:
        c1, c2 = scene.floor_colours.get(room.index, ((0.8, 0.8, 0.8), (0.8, 0.8, 0.8)))
        colour = tuple(int(255 * (0.55 + 0.45 * (a + b) / 2)) for a, b in zip(c1, c2, strict=True))
        cv2.rectangle(img, px(room.x0, room.y1), px(room.x1, room.y0), colour, -1)
    for obj in sorted(scene.objects, key=lambda o: o.category != "rug"):
        if obj.category in ("floor", "ceiling"):
            continue
        for part in obj.parts:
            if part.center[2] - (part.size[2] if part.kind == "box" else part.size[-1]) > 2.0:
                continue  # lintels
            colour = (70, 70, 70) if obj.category == "wall" else tuple(int(255 * c) for c in part.rgb)
            x, y = part.center[0], part.center[1]
            if part.kind == "box":
                cv2.rectangle(img, px(x - part.size[0], y + part.size[1]), px(x + part.size[0], y - part.size[1]),
                              colour, -1)
            else:
                cv2.circle(img, px(x, y), max(1, int(part.size[0] * s)), colour, -1)
    if labels:
        for room in scene.rooms:
            cx, cy = room.center
            cv2.putText(img, room.name, px(room.x0 + 0.15, room.y1 - 0.35), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (40, 40, 40), 1, cv2.LINE_AA)
    _polyline(img, reference, px, (60, 160, 60), 3)
    _polyline(img, path, px, (30, 80, 220), 2)
    if goal is not None:
        cv2.drawMarker(img, px(*goal), (220, 40, 40), cv2.MARKER_STAR, 18, 2)
        if goal_radius > 0:
            cv2.circle(img, px(*goal), int(goal_radius * s), (220, 40, 40), 1, cv2.LINE_AA)
    if agent is not None:
        x, y, yaw = agent
        cv2.circle(img, px(x, y), max(3, int(0.18 * s)), (240, 120, 20), -1, cv2.LINE_AA)
        tip = (x + 0.35 * math.cos(yaw), y + 0.35 * math.sin(yaw))
        cv2.arrowedLine(img, px(x, y), px(*tip), (20, 20, 20), 2, cv2.LINE_AA, tipLength=0.4)
    return img


def _polyline(img: np.ndarray, points: Sequence[tuple[float, float]], px, colour, thickness: int) -> None:  # noqa: ANN001
    if len(points) >= 2:
        pts = np.array([px(x, y) for x, y in points], np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, colour, thickness, cv2.LINE_AA)


def png_bytes(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def topdown_png(scene: Scene, **kwargs: object) -> bytes:
    return png_bytes(render_topdown(scene, **kwargs))  # type: ignore[arg-type]

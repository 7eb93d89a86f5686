"""The simulator as a Python object: a scene, its renderer, its nav grid and the body in it.

The service wraps this for Zenoh; evaluation and dataset building may use it directly (the
privileged parts - ``truth`` - are for them, never for the brain). Not thread-safe: the service
runs every call on one dedicated thread, which also owns the GL context.
"""

from __future__ import annotations

import ctypes.util
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from agentvln.shared.contracts.sim import Truth
from agentvln.services.sim.body import Body, MoveResult, noise_scale
from agentvln.services.sim.episodes import SUCCESS_RADIUS, Episode
from agentvln.services.sim.generator import generate, seed_of
from agentvln.services.sim.mjcf import CameraSpec, to_mjcf
from agentvln.services.sim.navigation import NavGrid
from agentvln.services.sim.render import Renderer
from agentvln.services.sim.scene import Scene
from agentvln.shared.geometry import camera_pose
from agentvln.shared.messages import BodyGeometry, BodyState, CameraIntrinsics, Pose, RGBDFrame

log = logging.getLogger(__name__)


def pick_backend(requested: str) -> str:
    """``auto``: EGL when libEGL is present, else OSMesa."""
    if requested != "auto":
        return requested
    return "egl" if ctypes.util.find_library("EGL") else "osmesa"


@lru_cache(maxsize=8)
def load_scene(scene_id: str, radius: float) -> tuple[Scene, NavGrid]:
    scene = generate(seed_of(scene_id))
    return scene, NavGrid(scene, radius=radius)


@dataclass
class SimWorld:
    camera: CameraSpec = field(default_factory=CameraSpec)
    backend: str = "auto"
    radius: float = 0.18
    forward_step: float = 0.25
    turn_step: float = math.radians(15)
    noise_factor: float = 0.0
    sliding: bool = False
    noise_seed: int = 0

    def __post_init__(self) -> None:
        self.backend = pick_backend(self.backend)
        self.intrinsics = CameraIntrinsics.from_hfov(self.camera.width, self.camera.height, self.camera.hfov_deg)
        self.scene: Scene | None = None
        self.grid: NavGrid | None = None
        self.renderer: Renderer | None = None
        self.body: Body | None = None
        self.episode: Episode | None = None
        self.steps = 0
        self.seq = 0
        self.last_collided = False
        self._goal_field: np.ndarray | None = None
        self._oracle = math.inf
        self._frame_cache: tuple[tuple[float, float, float, bool], RGBDFrame] | None = None
        self.recent: deque[RGBDFrame] = deque(maxlen=8)  # the last frames rendered, for observe {"seq": n}
        self.geometry = BodyGeometry(camera_height=self.camera.height_m, radius=self.radius,
                                     forward_step=self.forward_step, turn_step_deg=round(math.degrees(self.turn_step), 9))

    # -- loading ------------------------------------------------------------------------------

    def load(self, scene_id: str, x: float | None = None, y: float | None = None, yaw: float = 0.0,
             episode: Episode | None = None) -> None:
        """Load a scene (regenerated from its id) and place the body; no pose: a free spot near the centre."""
        scene, grid = load_scene(scene_id, self.radius)
        self.use(scene, grid, x, y, yaw, episode)

    def use(self, scene: Scene, grid: NavGrid, x: float | None = None, y: float | None = None, yaw: float = 0.0,
            episode: Episode | None = None) -> None:
        """Place the body in a scene given as an object (tests and tools build their own)."""
        if x is None or y is None:
            cell = grid.nearest_navigable(scene.width / 2, scene.depth / 2, max_distance=max(scene.width, scene.depth))
            assert cell is not None
            x, y = grid.center_of(*cell)
        body = Body(grid, x, y, yaw, sliding=self.sliding)  # raises before anything changes when the pose is not free
        if self.scene is not scene:
            if self.renderer is not None:
                self.renderer.close()
            self.renderer = Renderer(to_mjcf(scene, self.camera), self.camera, self.backend)
        self.scene, self.grid, self.body = scene, grid, body
        self.episode = episode
        self.steps = 0
        self.last_collided = False
        self._frame_cache = None
        self._goal_field = grid.distance_field(*episode.goal)[0] if episode else None
        self._oracle = math.inf
        self._track_oracle()

    def load_episode(self, episode: Episode) -> None:
        x, y, yaw = episode.start
        self.load(episode.scene_key, x, y, yaw, episode)

    # -- sensing ------------------------------------------------------------------------------

    def camera_pose(self) -> Pose:
        body = self.require_body()
        return camera_pose(Pose.from_planar(body.x, body.y, body.yaw), self.camera.height_m,
                           math.radians(self.camera.tilt_deg))

    def observe(self, instances: bool = False) -> RGBDFrame:
        body = self.require_body()
        key = (body.x, body.y, body.yaw, instances)
        if self._frame_cache is not None and self._frame_cache[0][:3] == key[:3] and (self._frame_cache[0][3] or not instances):
            return self._frame_cache[1]
        assert self.renderer is not None
        rgb, depth, ids = self.renderer.render(body.x, body.y, body.yaw, instances=instances)
        self.seq += 1
        frame = RGBDFrame(seq=self.seq, stamp=time.time(), intrinsics=self.intrinsics, pose=self.camera_pose(),
                          rgb=rgb, depth=depth, instance=ids)
        self._frame_cache = (key, frame)
        self.recent.append(frame)
        return frame

    def held_frame(self, seq: int) -> RGBDFrame | None:
        """A recently rendered frame by number (perception fetches a decision's frame it did not get)."""
        return next((f for f in reversed(self.recent) if f.seq == seq), None)

    def state(self, v: float = 0.0, omega: float = 0.0, estop: bool = False) -> BodyState:
        body = self.require_body()
        assert self.scene is not None
        return BodyState(seq=self.steps, x=body.x, y=body.y, yaw=body.yaw, v=v, omega=omega, estop=estop,
                         collided=self.last_collided, scene_id=self.scene.scene_id,
                         episode_id=str(self.episode.episode_id) if self.episode else None, geometry=self.geometry)

    # -- acting -------------------------------------------------------------------------------

    def act(self, action: str, amount: float | None = None) -> MoveResult:
        """One primitive: ``forward`` (metres), ``turn`` (radians, left positive); noise applies if set."""
        body = self.require_body()
        if action not in ("forward", "turn"):
            raise ValueError(f"unknown action {action!r}")
        nominal = amount if amount is not None else (self.forward_step if action == "forward" else self.turn_step)
        if not math.isfinite(nominal):
            raise ValueError("action amount must be finite")
        assert self.scene is not None
        task = str(self.episode.episode_id) if self.episode else ""
        scale = noise_scale(self.noise_factor, self.noise_seed, self.scene.scene_id, task, self.steps, action)
        result = body.forward(nominal * scale) if action == "forward" else body.turn(nominal * scale)
        self._after_motion(result)
        return result

    def drive(self, v: float, omega: float, dt: float) -> MoveResult:
        result = self.require_body().drive(v, omega, dt)
        self._after_motion(result, count_step=False)
        return result

    def _after_motion(self, result: MoveResult, count_step: bool = True) -> None:
        self.steps += int(count_step)
        self.last_collided = result.collided
        self._track_oracle()

    def _track_oracle(self) -> None:
        if self._goal_field is not None and self.grid is not None and self.body is not None:
            self._oracle = min(self._oracle, self.grid.geodesic_in(self._goal_field, (self.body.x, self.body.y)))

    # -- ground truth (privileged) ------------------------------------------------------------

    def truth(self, points: list[tuple[float, float]] | None = None, path: bool = False,
              navigable: bool = False) -> Truth:
        body = self.require_body()
        assert self.scene is not None and self.grid is not None
        ep = self.episode
        goal = ep.goal if ep else None
        geo = euc = None
        if ep is not None and self._goal_field is not None and goal is not None:
            geo = self.grid.geodesic_in(self._goal_field, (body.x, body.y))
            euc = math.dist((body.x, body.y), goal)
        radius = ep.goals[0].radius if ep else SUCCESS_RADIUS
        return Truth(
            scene_id=self.scene.scene_id, episode_id=str(ep.episode_id) if ep else None,
            position=(body.x, body.y), yaw=body.yaw, goal=goal, geodesic_to_goal=geo, euclidean_to_goal=euc,
            success_radius=radius, within_success=None if geo is None else geo <= radius,
            oracle_geodesic=None if ep is None else self._oracle, path_length=body.path_length(),
            steps=self.steps, collisions=body.collisions,
            start=ep.start if ep else (body.trajectory[0][0], body.trajectory[0][1], 0.0),
            reference_path=ep.reference if ep else [], trajectory=list(body.trajectory),
            point_geodesics=self._point_geodesics(points) if points is not None else None,
            shortest_path=self.grid.shortest_path((body.x, body.y), goal) if (path and goal) else None,
            navigable=self.grid.navigable if navigable else None, grid_resolution=self.grid.resolution,
        )

    def _point_geodesics(self, points: list[tuple[float, float]]) -> list[float | None]:
        if self._goal_field is None or self.grid is None:
            return [None] * len(points)
        out: list[float | None] = []
        for p in points:
            d = self.grid.geodesic_in(self._goal_field, p)
            out.append(d if math.isfinite(d) else None)
        return out

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def require_body(self) -> Body:
        if self.body is None:
            raise RuntimeError("no scene loaded: call reset first")
        return self.body

"""What the perception service holds: the map, the latest frame, the body it watches."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator
from typing import Any

import zenoh
from pydantic import ValidationError

from agentvln.services.perception.candidates import CandidateConfig
from agentvln.services.perception.occupancy import MapConfig, OccupancyMap
from agentvln.services.perception.settings import PerceptionSettings
from agentvln.services.perception.truthmap import TruthMap
from agentvln.shared.codec import CodecError, Encoding, decode
from agentvln.shared.messages import BodyState, RGBDFrame
from agentvln.shared.skills import SkillCallError, SkillClient, SkillError

log = logging.getLogger(__name__)


class PerceptionState:
    def __init__(self, settings: PerceptionSettings, session: zenoh.Session | None) -> None:
        self.settings = settings
        self.session = session
        self.client = SkillClient(session, settings.keys) if session is not None else None
        self.map_config = MapConfig(resolution=settings.resolution, camera_height=settings.camera_height,
                                    max_range=settings.max_range, stride=settings.stride,
                                    max_extent=settings.max_extent)
        self.candidate_config = CandidateConfig(
            max_candidates=settings.max_candidates, safety_distance=settings.safety_distance,
            min_spacing=settings.min_spacing, occlusion_tolerance=settings.occlusion_tolerance)
        self.map = OccupancyMap(self.map_config)
        self.truth: TruthMap | None = None
        self.lock = asyncio.Lock()  # one map update at a time
        self.latest: RGBDFrame | None = None
        self.latest_at = 0.0
        self.current: RGBDFrame | None = None  # the frame of the last decision
        self.integrated: set[tuple[int, float]] = set()
        self.trajectory: list[tuple[float, float]] = []
        self.context: tuple[str | None, str | None] = (None, None)  # scene, episode of the body

    # -- inputs from the body -----------------------------------------------------------------

    def on_frame(self, sample: zenoh.Sample) -> None:
        try:
            frame = RGBDFrame.model_validate(decode(sample.payload.to_bytes(), Encoding.MSGPACK))
        except (CodecError, ValidationError) as exc:
            log.warning("ignoring a malformed frame on %s: %s", sample.key_expr, str(exc)[:200])
            return
        self.latest, self.latest_at = frame, time.monotonic()

    def on_body_state(self, sample: zenoh.Sample) -> None:
        try:
            state = BodyState.model_validate_json(sample.payload.to_bytes())
        except ValidationError:
            return
        context = (state.scene_id, state.episode_id)
        if context != self.context:
            if self.context != (None, None):
                log.info("body moved to scene %s episode %s: new map", *context)
                self.reset()
            self.context = context

    def reset(self) -> None:
        self.map = OccupancyMap(self.map_config)
        self.truth = None
        self.integrated.clear()
        self.trajectory.clear()
        self.current = None

    async def fresh_frame(self, instances: bool = False) -> tuple[RGBDFrame, dict[int, str] | None]:
        """The latest frame from the topic if recent, else one from the body's `observe`."""
        young = self.latest is not None and time.monotonic() - self.latest_at <= self.settings.frame_max_age_s
        if young and not instances:
            assert self.latest is not None
            return self.latest, None
        if self.client is None:
            raise SkillError("no_frame", "no frame has arrived and there is no body to ask")
        try:
            reply = await self.client.call(f"{self.settings.body}/observe", {"instances": instances}, timeout=10)
        except SkillCallError as exc:
            raise SkillError("no_frame", f"could not get a frame from {self.settings.body}: {exc}") from None
        frame = RGBDFrame.model_validate(reply["frame"])
        state = BodyState.model_validate(reply["state"])
        if (state.scene_id, state.episode_id) != self.context:
            if self.context != (None, None):
                self.reset()
            self.context = (state.scene_id, state.episode_id)
        categories = {int(k): v for k, v in reply["categories"].items()} if reply.get("categories") else None
        return frame, categories

    # -- the map ------------------------------------------------------------------------------

    def integrate(self, frame: RGBDFrame) -> None:
        key = (frame.seq, frame.stamp)
        if key in self.integrated:
            return
        check_frame(frame)
        self.map.integrate(frame)
        self.integrated.add(key)
        self.trajectory.append((frame.pose.position[0], frame.pose.position[1]))
        self.current = frame

    def truth_map(self) -> TruthMap:
        scene = self.context[0]
        if scene is None:
            raise SkillError("no_truth", "the truth source needs a simulator body (no scene id known)")
        if self.truth is None or self.truth.scene_id != scene:
            try:
                self.truth = TruthMap(scene, radius=self.settings.robot_radius)
            except ValueError as exc:
                raise SkillError("no_truth", str(exc)) from None
        return self.truth


def check_frame(frame: RGBDFrame) -> None:
    """Refuse frames that would corrupt the map (shapes and dtypes are the model's own checks)."""
    depth = frame.depth
    finite = depth[depth == depth]  # drop NaN
    if finite.size and float(finite.min()) < 0:
        raise SkillError("bad_frame", "depth has negative values")
    if not all(math.isfinite(v) for v in frame.pose.position):
        raise SkillError("bad_frame", "camera pose is not finite")


@contextlib.asynccontextmanager
async def perception_lifespan(settings: PerceptionSettings, session: zenoh.Session) -> AsyncIterator[PerceptionState]:
    state = PerceptionState(settings, session)
    subs: list[Any] = [
        session.declare_subscriber(settings.keys.rgbd, zenoh.handlers.Callback(state.on_frame, indirect=False)),
        session.declare_subscriber(settings.keys.body_state, zenoh.handlers.Callback(state.on_body_state, indirect=False)),
    ]
    try:
        yield state
    finally:
        for sub in subs:
            sub.undeclare()

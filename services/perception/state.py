"""What the perception service holds: the map, the latest frame, the body it watches."""

from __future__ import annotations

import asyncio
import dataclasses
import contextlib
import logging
import math
import time
from collections import OrderedDict, deque
from collections.abc import AsyncIterator
from typing import Any

import zenoh
from pydantic import ValidationError

from agentvln.services.perception.candidates import CandidateConfig
from agentvln.services.perception.detect import Detector, SettingsFactory, detectors
from agentvln.services.perception.occupancy import MapConfig, OccupancyMap
from agentvln.services.perception.settings import PerceptionSettings
from agentvln.services.perception.truthmap import TruthMap
from agentvln.shared.codec import CodecError, Encoding, decode
from agentvln.shared.contracts.body import BodyError, Observation, ObserveRequest
from agentvln.shared.contracts.perception import PerceptionError
from agentvln.shared.contracts.sim import Truth, TruthRequest
from agentvln.shared.messages import DEFAULT_GEOMETRY, BodyGeometry, BodyState, RGBDFrame
from agentvln.shared.registry import RegistryError
from agentvln.shared.skills import SkillCallError, SkillClient, SkillError, SkillReplyError

log = logging.getLogger(__name__)


class PerceptionState:
    def __init__(self, settings: PerceptionSettings, session: zenoh.Session | None) -> None:
        self.settings = settings
        self.session = session
        self.client = SkillClient(session, settings.keys) if session is not None else None
        self.geometry = DEFAULT_GEOMETRY  # the body's, once its state has said (``follow_body``)
        self.map_config = MapConfig(resolution=settings.resolution, camera_height=self.camera_height,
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
        self.current: RGBDFrame | None = None  # the last frame mapped (the background mapping's too)
        self.perceived: OrderedDict[int, RGBDFrame] = OrderedDict()  # frame_seq -> frame, the last perceives'
        self.detector = load_detector(settings.detector, settings)
        self.integrated: set[tuple[int, float]] = set()
        self.trajectory: list[tuple[float, float]] = []
        self.context: tuple[str | None, str | None] = (None, None)  # scene, episode of the body
        self.loop: asyncio.AbstractEventLoop | None = None
        self.new_frame = asyncio.Event()
        self.pending: deque[RGBDFrame] = deque(maxlen=32)  # frames from the topic, not yet mapped

    # -- inputs from the body -----------------------------------------------------------------

    def on_frame(self, sample: zenoh.Sample) -> None:
        """On a zenoh thread: keep the newest frame and wake the mapping task."""
        try:
            frame = RGBDFrame.model_validate(decode(sample.payload.to_bytes(), Encoding.MSGPACK))
        except (CodecError, ValidationError) as exc:
            log.warning("ignoring a malformed frame on %s: %s", sample.key_expr, str(exc)[:200])
            return
        self.latest, self.latest_at = frame, time.monotonic()
        self.pending.append(frame)  # every frame, in order: the map must not depend on how busy we were
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.new_frame.set)

    async def mapping_loop(self) -> None:
        """Fold every frame the body publishes into the map, so the map follows motion between decisions."""
        while True:
            await self.new_frame.wait()
            self.new_frame.clear()
            async with self.lock:
                self.integrate_pending()

    def integrate_pending(self) -> None:
        """Fold in the frames received but not yet mapped, oldest first (call under ``lock``).

        Skill handlers call it before using the map, so what a decision sees is every frame the
        body published before it, whatever the timing: a recorded run replays to the same map.
        """
        while self.pending:
            frame = self.pending.popleft()
            try:
                self.integrate(frame)
            except SkillError as exc:
                log.warning("frame %s not mapped: %s", frame.seq, exc.detail)

    def on_body_state(self, sample: zenoh.Sample) -> None:
        """On a zenoh thread: hand the body's scene / episode to the loop, where the map lives."""
        try:
            state = BodyState.model_validate_json(sample.payload.to_bytes())
        except ValidationError:
            return
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.follow_body, (state.scene_id, state.episode_id), state.geometry)

    @property
    def camera_height(self) -> float:
        """Where the floor is below the camera: the setting if given, else the body's."""
        return self.settings.camera_height or self.geometry.camera_height

    @property
    def robot_radius(self) -> float:
        return self.settings.robot_radius or self.geometry.radius

    def follow_body(self, context: tuple[str | None, str | None], geometry: BodyGeometry | None = None) -> None:
        """A new scene or episode starts a new map; so does a camera height other than the map assumed."""
        if geometry is not None and geometry != self.geometry:
            self.geometry = geometry
            if self.camera_height != self.map_config.camera_height:
                log.info("the body's camera is %.2f m above the floor: new map", self.camera_height)
                self.map_config = dataclasses.replace(self.map_config, camera_height=self.camera_height)
                self.reset()
        if context != self.context:
            if self.context != (None, None):
                log.info("body moved to scene %s episode %s: new map", *context)
                self.reset()
            self.context = context

    def reset(self) -> None:
        self.map = OccupancyMap(self.map_config)
        self.truth = None
        self.integrated.clear()
        self.pending.clear()
        self.trajectory.clear()
        self.current = None
        self.perceived.clear()

    async def fresh_frame(self, instances: bool = False) -> tuple[RGBDFrame, dict[int, str] | None]:
        """The latest frame from the topic if recent, else one from the body's `observe`."""
        young = self.latest is not None and time.monotonic() - self.latest_at <= self.settings.frame_max_age_s
        if young and not instances:
            assert self.latest is not None
            return self.latest, None
        if self.client is None:
            raise SkillError(PerceptionError.NO_FRAME, "no frame has arrived and there is no body to ask")
        try:
            reply = await self.client.call(f"{self.settings.body}/observe", ObserveRequest(instances=instances),
                                           output=Observation, timeout=10)
        except SkillReplyError as exc:
            if exc.code == BodyError.NO_INSTANCES:  # a real body: instance ids are a simulator stand-in
                raise SkillError(PerceptionError.NO_INSTANCES,
                                 f"{self.settings.body} has no instance ids: {exc.detail}") from None
            raise SkillError(PerceptionError.NO_FRAME, f"could not get a frame from {self.settings.body}: {exc}") from None
        except SkillCallError as exc:
            raise SkillError(PerceptionError.NO_FRAME, f"could not get a frame from {self.settings.body}: {exc}") from None
        if not isinstance(reply.frame, RGBDFrame):
            raise SkillError(PerceptionError.NO_FRAME, f"{self.settings.body} answered observe without depth")
        self.follow_body((reply.state.scene_id, reply.state.episode_id), reply.state.geometry)
        return reply.frame, reply.categories

    async def numbered_frame(self, seq: int) -> RGBDFrame:
        """The body's frame ``seq``: the topic's copy when it came (the usual case), else the body's.

        The brain observes a frame's colour and asks for it by number, so the depth crosses the network
        once, on ``sensor/rgbd``. A body that publishes fewer frames than it takes (a robot's camera
        at 30 Hz, the topic at 5) or a reply that overtook the topic costs one ``observe {"seq": n}``.
        """
        held = [self.latest, self.current, *self.pending.copy(), *self.perceived.values()]  # copy: zenoh threads append
        frame = next((f for f in held if f is not None and f.seq == seq), None)
        if frame is not None:
            return frame
        if self.client is None:
            raise SkillError(PerceptionError.STALE_FRAME, f"frame {seq} never arrived and there is no body to ask")
        try:
            reply = await self.client.call(f"{self.settings.body}/observe", ObserveRequest(seq=seq),
                                           output=Observation, timeout=10)
        except SkillReplyError as exc:
            code = PerceptionError.STALE_FRAME if exc.code == BodyError.STALE_FRAME else PerceptionError.NO_FRAME
            raise SkillError(code, f"frame {seq} from {self.settings.body}: {exc.detail}") from None
        except SkillCallError as exc:
            raise SkillError(PerceptionError.NO_FRAME, f"could not get frame {seq} from {self.settings.body}: {exc}") from None
        if not isinstance(reply.frame, RGBDFrame):
            raise SkillError(PerceptionError.NO_FRAME, f"{self.settings.body} answered frame {seq} without depth")
        self.follow_body((reply.state.scene_id, reply.state.episode_id), reply.state.geometry)
        return reply.frame

    # -- the map ------------------------------------------------------------------------------

    def integrate(self, frame: RGBDFrame) -> None:
        check_frame(frame)  # first: a bad frame is refused even when it claims a mapped frame's number and stamp
        key = (frame.seq, frame.stamp)
        if key in self.integrated:
            return
        self.map.integrate(frame)
        self.integrated.add(key)
        if len(self.integrated) > 4096:  # only recent frames can come again
            self.integrated = set(sorted(self.integrated)[-1024:])
        self.trajectory.append((frame.pose.position[0], frame.pose.position[1]))
        self.current = frame

    def remember(self, frame: RGBDFrame) -> None:
        """Keep a perceived frame, so pixels picked in it resolve in it (``frame_seq``), whatever came after."""
        self.perceived[frame.seq] = frame
        self.perceived.move_to_end(frame.seq)
        while len(self.perceived) > self.settings.perceived_frames:
            self.perceived.popitem(last=False)

    def perceived_frame(self, seq: int) -> RGBDFrame:
        frame = self.perceived.get(seq)
        if frame is None:
            held = f"{min(self.perceived)}..{max(self.perceived)}" if self.perceived else "none"
            raise SkillError(PerceptionError.STALE_FRAME, f"frame {seq} is not among the last "
                             f"{self.settings.perceived_frames} perceived frames (held: {held}); perceive again")
        return frame

    def publish_candidates(self, payload: str) -> None:
        if self.session is not None:
            self.session.put(self.settings.keys.candidates, payload, encoding="application/json")

    async def truth_map(self) -> TruthMap:
        """The simulator's navigability grid for the body's scene, asked for once per scene."""
        scene = self.context[0]
        if scene is None or self.client is None:
            raise SkillError(PerceptionError.NO_TRUTH, "the truth source needs a simulator body (no scene id known)")
        if self.truth is None or self.truth.scene_id != scene:
            try:
                truth = await self.client.call(f"{self.settings.body}/truth", TruthRequest(navigable=True),
                                               output=Truth, timeout=20)
                self.truth = TruthMap(truth)
            except (SkillCallError, ValueError) as exc:
                raise SkillError(PerceptionError.NO_TRUTH, f"no privileged map from {self.settings.body}: {exc}") from None
        return self.truth


def check_frame(frame: RGBDFrame) -> None:
    """Refuse frames that would corrupt the map (shapes and dtypes are the model's own checks)."""
    depth = frame.depth
    finite = depth[depth == depth]  # drop NaN
    if finite.size and float(finite.min()) < 0:
        raise SkillError(PerceptionError.BAD_FRAME, "depth has negative values")
    if not all(math.isfinite(v) for v in frame.pose.position):
        raise SkillError(PerceptionError.BAD_FRAME, "camera pose is not finite")
    k = frame.intrinsics  # the model refuses these too; a frame built without validation must not get through
    if not all(math.isfinite(v) for v in (k.fx, k.fy, k.cx, k.cy)) or k.fx <= 0 or k.fy <= 0:
        raise SkillError(PerceptionError.BAD_FRAME, f"camera intrinsics must be finite with fx, fy > 0, got fx={k.fx} fy={k.fy} "
                                      f"cx={k.cx} cy={k.cy}")


def load_detector(spec: str, settings: PerceptionSettings | None = None) -> Detector | None:
    """The detector the ``detector`` setting names (a registered name or module:Class), created now.

    A ``module:Class`` is imported and created once with no arguments; a built-in made from the
    settings (``owlv2``: its model folder, thresholds) gets them. What it is missing - an import, a
    model that does not load - is said at start-up, not at the first detect call.
    """
    try:
        factory = detectors.resolve(spec)
    except RegistryError as exc:
        raise ValueError(str(exc)) from None
    if isinstance(factory, SettingsFactory):
        if settings is None:
            raise ValueError(f"detector {spec!r} is made from the perception settings; none were given")
        try:
            detector = factory(settings)
        except ValueError:
            raise
        except Exception as exc:  # transformers' own errors (OSError, KeyError, ...) for a folder that will not load
            raise ValueError(f"detector {spec!r} cannot be loaded: {type(exc).__name__}: {exc}") from None
    else:
        detector = factory()
    if detector is None:
        return None
    if not callable(getattr(detector, "detect", None)) or not isinstance(getattr(detector, "name", None), str):
        raise ValueError(f"detector {spec!r} does not implement detect.Detector (a name and a detect method)")
    return detector


@contextlib.asynccontextmanager
async def perception_lifespan(settings: PerceptionSettings, session: zenoh.Session) -> AsyncIterator[PerceptionState]:
    state = PerceptionState(settings, session)
    state.loop = asyncio.get_running_loop()
    mapping = asyncio.create_task(state.mapping_loop())
    subs: list[Any] = [
        session.declare_subscriber(settings.keys.rgbd, zenoh.handlers.Callback(state.on_frame, indirect=False)),
        session.declare_subscriber(settings.keys.body_state, zenoh.handlers.Callback(state.on_body_state, indirect=False)),
    ]
    try:
        yield state
    finally:
        mapping.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await mapping
        for sub in subs:
            sub.undeclare()

"""The `replay` body: an MCAP recording played through the body contract (``agentvln replay FILE``).

Frames and poses come back exactly as recorded; motion commands are logged and compared with the
recorded ones, never executed. Two clocks:

- ``step`` (default): the body advances only when asked to move. Each `act` consumes the next
  recorded command and moves to the first frame captured after it, answering with what the
  recorded body reported. Perception, the planner and the brain then see the same frames in the
  same order as during the recording, so a deterministic brain makes the same decisions, and any
  request that differs from the recorded one is counted as a divergence (`status`).
- ``realtime``: frames and body states are published on their recorded schedule (times ``rate``),
  whatever the consumers do: for watching a robot run on the dashboard or tuning perception.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging
import time
from collections import OrderedDict
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, Field
from pydantic_settings import SettingsConfigDict

from agentvln.shared.zenoh_session import subscribe_velocity
from agentvln.services.robot import ros2
from agentvln.services.robot.mcap_log import McapFileError, read_mcap
from agentvln.services.robot.recording import Topics, pose_from_meta
from agentvln.shared.contracts.body import (ActMotion, ActRequest, ActResult, BodyCommand, BodyError, DriveRequest,
                                            DriveResult, Observation,
                                            ObserveRequest, observation)
from agentvln.shared.codec import Encoding, encode
from agentvln.shared.config import ServiceSettings
from agentvln.shared.messages import BodyState, RGBDFrame
from agentvln.shared.service import Service, StartupError
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

log = logging.getLogger(__name__)


class ReplaySettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_REPLAY_", extra="ignore", populate_by_name=True)

    file: Path | None = Field(default=None, description="the MCAP recording (agentvln record)")
    mode: Literal["step", "realtime"] = Field(default="step", description="advance on motion, or on the clock")
    rate: float = Field(default=1.0, gt=0, le=100, description="realtime: playback speed")
    deadman_s: float = Field(default=0.5, gt=0, le=5.0, description="reported to drive callers, as a body would")


@dataclass(frozen=True)
class FrameMeta:
    log_ns: int
    seq: int
    stamp: float
    stamp_ns: int
    meta: dict[str, Any]


class Recording:
    """The timeline of a recording (frame metadata, states, commands) in memory; images read on demand."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.frames: list[FrameMeta] = []
        self.states: list[BodyState] = []
        self.commands: list[BodyCommand] = []
        self.categories: list[tuple[int, dict[int, str]]] = []
        for msg in read_mcap(path, [Topics.FRAME, Topics.BODY_STATE, Topics.BODY_COMMAND, Topics.CATEGORIES]):
            value = msg.json()
            if msg.topic == Topics.FRAME:
                self.frames.append(FrameMeta(msg.log_time_ns, int(value["seq"]), float(value["stamp"]),
                                             int(value["stamp_ns"]), value))
            elif msg.topic == Topics.BODY_STATE:
                self.states.append(BodyState.model_validate(value))
            elif msg.topic == Topics.BODY_COMMAND:
                self.commands.append(BodyCommand.model_validate(value))
            else:
                self.categories.append((msg.log_time_ns, {int(k): str(v) for k, v in value.items()}))
        if not self.frames:
            raise ValueError(f"{path} holds no agentvln frames ({Topics.FRAME}); record it with `agentvln record`")
        # body clocks order frames, states and commands (receipt order across topics is not guaranteed)
        self.frames.sort(key=lambda f: f.stamp)
        self.states.sort(key=lambda s: s.stamp)
        self.commands.sort(key=lambda c: (c.stamp, c.seq))
        self._state_stamps = [s.stamp for s in self.states]
        self._frame_stamps = [f.stamp for f in self.frames]
        self._cache: OrderedDict[int, RGBDFrame] = OrderedDict()

    def frame(self, index: int) -> RGBDFrame:
        """Frame ``index`` rebuilt from its images, camera_info and exact pose (two kept in memory)."""
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        meta = self.frames[index]
        topics = [Topics.COLOR, Topics.DEPTH, Topics.CAMERA_INFO, Topics.INSTANCES]
        # a frame's messages share one log time: the chunk index finds them without reading the rest
        parts = {m.topic: m.data for m in read_mcap(self.path, topics, start_ns=meta.log_ns, end_ns=meta.log_ns + 1)}
        if Topics.COLOR not in parts or Topics.DEPTH not in parts or Topics.CAMERA_INFO not in parts:
            raise ValueError(f"frame {index} of {self.path} is incomplete (images or camera_info missing)")
        _, rgb, _ = ros2.image_from_msg(parts[Topics.COLOR])
        _, depth, _ = ros2.image_from_msg(parts[Topics.DEPTH])
        instance = ros2.image_from_msg(parts[Topics.INSTANCES])[1] if Topics.INSTANCES in parts else None
        frame = RGBDFrame(seq=meta.seq, stamp=meta.stamp, intrinsics=ros2.intrinsics_from_camera_info(
            parts[Topics.CAMERA_INFO]), pose=pose_from_meta(meta.meta), rgb=rgb, depth=depth, instance=instance)
        self._cache[index] = frame
        while len(self._cache) > 2:
            self._cache.popitem(last=False)
        return frame

    def state_at(self, stamp: float) -> BodyState | None:
        """The last recorded body state at or before ``stamp`` (or the first one)."""
        if not self.states:
            return None
        i = bisect.bisect_right(self._state_stamps, stamp)
        return self.states[max(0, i - 1)]

    def first_frame_after(self, stamp: float) -> int | None:
        i = bisect.bisect_right(self._frame_stamps, stamp)
        return i if i < len(self.frames) else None

    def categories_at(self, log_ns: int) -> dict[int, str] | None:
        if not self.categories:
            return None
        before = [c for t, c in self.categories if t <= log_ns]
        return before[-1] if before else self.categories[0][1]


class LoggedCommand(BaseModel):
    """A motion request the replayed body received, and the frame it was showing then."""

    kind: Literal["act", "drive"]
    request: ActRequest | DriveRequest
    at_frame: int


class ReplayState:
    def __init__(self, settings: ReplaySettings, recording: Recording, session: zenoh.Session | None) -> None:
        self.settings = settings
        self.recording = recording
        self.session = session
        self.keys = settings.keys
        self.index = 0  # current frame
        self.next_command = 0
        self.divergences = 0
        self.logged: list[LoggedCommand] = []
        self._lock = asyncio.Lock()

    def state(self) -> BodyState:
        frame = self.recording.frames[self.index]
        recorded = self.recording.state_at(frame.stamp)
        if recorded is not None:
            return recorded
        pose = pose_from_meta(frame.meta)
        return BodyState(seq=frame.seq, stamp=frame.stamp, x=pose.position[0], y=pose.position[1], yaw=0.0)

    def log_command(self, request: ActRequest | DriveRequest) -> None:
        self.logged.append(LoggedCommand(kind="act" if isinstance(request, ActRequest) else "drive", request=request,
                                         at_frame=self.index))
        del self.logged[:-100]

    def publish(self) -> None:
        if self.session is None:
            return
        self.session.put(self.keys.body_state, self.state().model_dump_json(), encoding="application/json")
        self.session.put(self.keys.rgbd, encode(self.recording.frame(self.index), Encoding.MSGPACK),
                         encoding="application/msgpack")

    def step(self, request: ActRequest) -> BodyCommand:
        """Consume the next recorded command and move to the first frame captured after it."""
        commands = self.recording.commands
        current = self.recording.frames[self.index].stamp
        while self.next_command < len(commands) and commands[self.next_command].stamp <= current:
            self.next_command += 1  # executed before the frame we show: already part of it
        if self.next_command >= len(commands):
            raise SkillError(BodyError.END_OF_RECORDING, f"all {len(commands)} recorded commands have been replayed")
        recorded = commands[self.next_command]
        self.next_command += 1
        if recorded.request != request:
            self.divergences += 1
            log.warning("divergence at command %d: asked act %s, recorded %s %s", self.next_command,
                        request.model_dump(exclude_none=True), recorded.kind,
                        recorded.request.model_dump(exclude_none=True))
        after = self.recording.first_frame_after(recorded.stamp)
        if after is not None:
            self.index = after
        return recorded

    async def clock(self) -> None:
        """Realtime mode: publish frames as their recorded time comes (scaled by ``rate``)."""
        frames = self.recording.frames
        t0, s0 = time.monotonic(), frames[0].stamp
        self.publish()
        while self.index < len(frames) - 1:
            due = s0 + (time.monotonic() - t0) * self.settings.rate
            moved = False
            while self.index < len(frames) - 1 and frames[self.index + 1].stamp <= due:
                self.index += 1
                moved = True
            if moved:
                await asyncio.to_thread(self.publish)
            wait = (frames[self.index + 1].stamp - due) / self.settings.rate if self.index < len(frames) - 1 else 0
            await asyncio.sleep(min(max(wait, 0.005), 0.5))
        log.info("replay reached the end of %s", self.recording.path)


skills = SkillSet("replay")


def _state(ctx: SkillContext) -> ReplayState:
    return ctx.state  # type: ignore[no-any-return]


@skills.skill(tau=Tau.PERCEPTION)
async def observe(request: ObserveRequest, ctx: SkillContext) -> Observation:
    """The current recorded frame (exactly as recorded) and the recorded body state."""
    state = _state(ctx)
    index = state.index
    if request.seq is not None:  # the current frame or one before it, as the recording numbered them
        held = [i for i in range(max(0, index - 8), index + 1) if state.recording.frames[i].seq == request.seq]
        if not held:
            raise SkillError(BodyError.STALE_FRAME, f"frame {request.seq} is not among the replay's recent frames "
                             f"(the current one is {state.recording.frames[index].seq})")
        index = held[-1]
    frame = await asyncio.to_thread(state.recording.frame, index)
    categories = None
    if request.instances:
        if frame.instance is None:
            raise SkillError(BodyError.NO_INSTANCES, "this recording has no instance ids (only simulator recordings do)")
        categories = state.recording.categories_at(state.recording.frames[index].log_ns)
    return observation(frame, state.state(), request, categories)


@skills.skill(tau=Tau.PLANNING)
async def act(request: ActRequest, ctx: SkillContext) -> ActResult:
    """Logged, not executed. Step mode: advance to the frame after the next recorded command."""
    state = _state(ctx)
    state.log_command(request)
    if state.settings.mode == "realtime":
        return ActResult(moved=0.0, turned=0.0, collided=False, state=state.state())
    async with state._lock:
        recorded = state.step(request)
        await asyncio.to_thread(state.publish)
    if not isinstance(r := recorded.result, ActMotion):  # a drive was recorded where the brain now acts
        return ActResult(moved=0.0, turned=0.0, collided=False, state=state.state())
    return ActResult(moved=r.moved, turned=r.turned, collided=r.collided, state=state.state())


@skills.skill(tau=Tau.PLANNING)
async def drive(request: DriveRequest, ctx: SkillContext) -> DriveResult:
    """Logged, not executed: the recorded motion plays on regardless."""
    state = _state(ctx)
    state.log_command(request)
    return DriveResult(v=request.v, omega=request.omega, clamped=False, deadman_s=state.settings.deadman_s)


class SeekRequest(BaseModel):
    frame: int = Field(default=0, ge=0, description="frame index to continue from (0: the start)")


class ReplayStatus(BaseModel):
    file: str
    mode: str
    frame: int
    frames: int
    commands_replayed: int
    commands_recorded: int
    divergences: int = Field(description="motion requests that differed from the recorded ones")
    logged: list[LoggedCommand] = Field(description="the latest motion requests received (not executed)")


class StatusRequest(BaseModel):
    pass


def _status(state: ReplayState) -> ReplayStatus:
    return ReplayStatus(file=str(state.recording.path), mode=state.settings.mode, frame=state.index,
                        frames=len(state.recording.frames), commands_replayed=state.next_command,
                        commands_recorded=len(state.recording.commands), divergences=state.divergences,
                        logged=state.logged[-20:])


@skills.skill(tau=Tau.PERCEPTION)
async def status(request: StatusRequest, ctx: SkillContext) -> ReplayStatus:
    """Where the replay stands: frame, commands replayed, divergences from the recording."""
    return _status(_state(ctx))


@skills.skill(tau=Tau.PLANNING)
async def seek(request: SeekRequest, ctx: SkillContext) -> ReplayStatus:
    """Continue from frame N (0 restarts the recording); step mode resumes with the commands after it."""
    state = _state(ctx)
    if request.frame >= len(state.recording.frames):
        raise SkillError(BodyError.BAD_FRAME, f"the recording has {len(state.recording.frames)} frames")
    async with state._lock:
        state.index = request.frame
        stamp = state.recording.frames[request.frame].stamp
        state.next_command = sum(1 for c in state.recording.commands if c.stamp < stamp)
        state.divergences = 0
        await asyncio.to_thread(state.publish)
    return _status(state)


def load_recording(settings: ReplaySettings) -> Recording:
    if settings.file is None:
        raise StartupError("no recording given: set AGENTVLN_REPLAY_FILE or run `agentvln replay FILE`")
    try:
        return Recording(settings.file)
    except FileNotFoundError:
        raise StartupError(f"no such recording: {settings.file}") from None
    except (McapFileError, ValueError, KeyError) as exc:
        raise StartupError(f"cannot replay {settings.file}: {exc}") from None


@contextlib.asynccontextmanager
async def replay_lifespan(settings: ReplaySettings, session: zenoh.Session) -> AsyncIterator[ReplayState]:
    recording = await asyncio.to_thread(load_recording, settings)
    state = ReplayState(settings, recording, session)
    log.info("replaying %s: %d frames, %d commands, %s mode", settings.file, len(recording.frames),
             len(recording.commands), settings.mode)
    loop = asyncio.get_running_loop()
    velocity = subscribe_velocity(  # logged, not executed, like `drive`
        session, settings.keys.body_velocity,
        lambda command: loop.call_soon_threadsafe(state.log_command, "drive", command.model_dump()))
    clock = asyncio.create_task(state.clock()) if settings.mode == "realtime" else None
    if clock is None:
        await asyncio.to_thread(state.publish)
    try:
        yield state
    finally:
        velocity.undeclare()
        if clock is not None:
            clock.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await clock


SERVICE = Service(name="replay", skills=skills, settings=ReplaySettings, lifespan=replay_lifespan,
                  description="a recorded body (MCAP) played through the body contract; commands logged, not executed")

"""What the simulator service holds while it runs: the world, its thread, velocity mode, e-stop, publishing."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import zenoh
from agentvln.shared.contracts.body import (ActMotion, ActRequest, BodyCommand, BodyError, DriveOutcome, DrivenVelocity,
                                            VelocityCommand)
from agentvln.services.sim.episodes import EpisodeFiles
from agentvln.services.sim.mjcf import CameraSpec
from agentvln.services.sim.settings import SimSettings
from agentvln.services.sim.world import SimWorld
from agentvln.shared.codec import Encoding, encode
from agentvln.shared.files import AllowedFiles
from agentvln.shared.messages import BodyState
from agentvln.shared.skills import SkillError
from agentvln.shared.safety import EstopLatch, refusal_detail
from agentvln.shared.skills.commanders import CommanderFollower, Commanders
from agentvln.shared.zenoh_session import subscribe_velocity

log = logging.getLogger(__name__)
T = TypeVar("T")


class SimState:
    def __init__(self, settings: SimSettings, session: zenoh.Session | None) -> None:
        self.settings = settings
        self.session = session
        self.keys = settings.keys
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim")  # owns GL and the body
        camera = CameraSpec(width=settings.width, height=settings.height, hfov_deg=settings.hfov_deg,
                            height_m=settings.camera_height, tilt_deg=settings.tilt_deg)
        self.world = SimWorld(camera=camera, backend=settings.render_backend, radius=settings.agent_radius,
                              forward_step=settings.forward_step, turn_step=math.radians(settings.turn_step_deg),
                              noise_factor=settings.noise_factor, noise_seed=settings.noise_seed,
                              sliding=settings.sliding)
        self.episodes = EpisodeFiles(AllowedFiles.of(settings.episodes_dirs, [settings.episodes_file],
                                                     max_bytes=settings.episodes_max_bytes, what="episodes_file"),
                                     settings.episodes_cache_files)
        self.latch: EstopLatch | None = None
        # latched until the authority's state is heard (a state without a session, in tests, has no authority)
        self.estop = session is not None and settings.estop_authority != "none"
        self.follower = CommanderFollower(None, self.commander_lost)  # who holds the velocity (lifespan)
        self.v = self.omega = 0.0
        self._last_command = 0.0
        self._command_seq = 0
        self._frame_task: asyncio.Task[None] | None = None  # the one drive-mode frame render in flight
        self._frame_at = 0.0  # monotonic time the last drive-mode frame was started
        self._rest_frame_due = False  # the body moved since the last frame: one more when it stops
        self._published_moving = False  # the last body/state said v or omega: publish the stop too
        self._loop: asyncio.AbstractEventLoop | None = None

    async def run(self, fn: Callable[[], T]) -> T:
        return await asyncio.get_running_loop().run_in_executor(self._thread, fn)

    # -- safety ---------------------------------------------------------------------------------

    def on_estop(self, engaged: bool) -> None:
        """The latch changed (``EstopLatch``: an engage from anyone, a release its authority confirmed)."""
        self.estop = engaged
        if engaged:
            self.stop_velocity()
        if self.session is not None:  # at once: whoever engaged it watches body/state for the stop
            self.session.put(self.keys.body_state, self.body_state().model_dump_json(), encoding="application/json")

    def refuse_if_estopped(self) -> None:
        if self.estop:
            raise SkillError(BodyError.ESTOP, refusal_detail(self.latch) if self.latch is not None
                             else "the e-stop is engaged; release it before moving")

    async def ensure_estop_known(self) -> None:
        """Before a motion: ask the e-stop authority now if its state has not been heard yet."""
        if self.latch is not None:
            await self.latch.ensure_known()

    def commander_lost(self, why: str) -> None:
        """The caller whose velocity the body holds went away (zenoh's or a timer thread): stop now."""
        def stop() -> None:
            if self.v or self.omega:
                log.warning("stopping: %s", why)
                self.stop_velocity()
                asyncio.ensure_future(self.publish_state())  # the stop, for whoever watches body/state

        if self._loop is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(stop)

    # -- velocity mode -------------------------------------------------------------------------

    def command_velocity(self, v: float, omega: float) -> tuple[float, float, bool]:
        cv = max(-self.settings.max_v, min(self.settings.max_v, v))
        co = max(-self.settings.max_omega, min(self.settings.max_omega, omega))
        self.v, self.omega = cv, co
        self._last_command = time.monotonic()
        return cv, co, (cv, co) != (v, omega)

    def stop_velocity(self) -> None:
        self.v = self.omega = 0.0

    def on_velocity(self, command: VelocityCommand) -> None:
        """A command from the velocity stream (on the loop): what `drive` does, without a reply to send."""
        if self.estop:
            return  # the sender sees the e-stop in the body state and on the e-stop topic
        v, omega, clamped = self.command_velocity(command.v, command.omega)
        self.follower.follow(command.commander)
        self.publish_command(DrivenVelocity(v=command.v, omega=command.omega, seq=command.seq),
                             DriveOutcome(v=v, omega=omega, clamped=clamped))

    async def control_loop(self) -> None:
        """Integrate velocity commands at ``control_hz``; the deadman zeroes them when they stop coming.

        Each tick integrates the wall-clock time since the previous one (at most three ticks' worth),
        so the body keeps its commanded speed when a tick waits behind a frame render. While the
        body moves, frames go out at ``drive_frame_hz`` from a task of their own (never awaited
        here), and one more once it has come to rest.
        """
        dt = 1.0 / self.settings.control_hz
        last = time.monotonic()
        while True:
            await asyncio.sleep(dt)
            now = time.monotonic()
            elapsed, last = min(now - last, 3 * dt), now
            if self.v == 0.0 and self.omega == 0.0:
                if self._published_moving:  # a command stopped it: the last state said it moves
                    await self.publish_state()
                if self._rest_frame_due:
                    self._rest_frame_due = not self._frame_soon(force=True)
                continue
            if self.estop or now - self._last_command > self.settings.deadman_s:
                self.stop_velocity()
                await self.publish_state()
                continue
            v, omega = self.v, self.omega

            def tick(v: float = v, omega: float = omega, elapsed: float = elapsed) -> None:
                if not self.estop:  # an e-stop that landed while this tick waited for the thread
                    self.world.drive(v, omega, elapsed)

            try:
                await self.run(tick)
            except RuntimeError:  # no scene loaded yet
                self.stop_velocity()
                continue
            await self.publish_state()
            self._rest_frame_due = True
            self._frame_soon()

    def _frame_soon(self, force: bool = False) -> bool:
        """Start rendering a drive-mode frame unless one is in flight or (unless forced) one went out
        less than 1 / ``drive_frame_hz`` ago; True when none is needed or one was started."""
        hz = self.settings.drive_frame_hz
        if self.session is None or not self.settings.publish_frames or hz <= 0:
            return True
        if self._frame_task is not None and not self._frame_task.done():
            return False
        now = time.monotonic()
        if not force and now - self._frame_at < 1.0 / hz:
            return False
        self._frame_at = now
        self._frame_task = asyncio.create_task(self._publish_frame())
        return True

    async def _publish_frame(self) -> None:
        try:
            frame = await self.run(lambda: self.world.observe(instances=self.settings.publish_instances))
        except RuntimeError as exc:  # no scene loaded
            log.warning("no frame rendered while driving: %s", exc)
            return
        if self.session is not None:
            self.session.put(self.keys.rgbd, encode(frame, Encoding.MSGPACK), encoding="application/msgpack")

    # -- publishing ----------------------------------------------------------------------------

    def body_state(self) -> BodyState:
        return self.world.state(self.v, self.omega, self.estop)

    async def publish_state(self) -> None:
        self._published_moving = bool(self.v or self.omega)
        if self.session is not None:
            self.session.put(self.keys.body_state, self.body_state().model_dump_json(), encoding="application/json")

    def publish_command(self, request: ActRequest | DrivenVelocity, result: ActMotion | DriveOutcome) -> None:
        """What the body just executed, on ``body/command`` (recordings log it; nothing acts on it)."""
        self._command_seq += 1
        if self.session is not None:
            kind = "act" if isinstance(request, ActRequest) else "drive"
            command = BodyCommand(seq=self._command_seq, kind=kind, request=request, result=result)
            self.session.put(self.keys.body_command, command.model_dump_json(), encoding="application/json")

    async def publish_after_motion(self) -> None:
        await self.publish_state()
        if self.session is not None and self.settings.publish_frames:
            frame = await self.run(lambda: self.world.observe(instances=self.settings.publish_instances))
            self.session.put(self.keys.rgbd, encode(frame, Encoding.MSGPACK), encoding="application/msgpack")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._thread.submit(self.world.close).result(timeout=5)
        self._thread.shutdown(wait=False)


@contextlib.asynccontextmanager
async def sim_lifespan(settings: SimSettings, session: zenoh.Session) -> AsyncIterator[SimState]:
    state = SimState(settings, session)
    await state.run(lambda: state.world.load(settings.scene))
    loop = asyncio.get_running_loop()
    state._loop = loop
    commanders = Commanders(session, settings.keys)
    commanders.start()
    state.follower = CommanderFollower(commanders, state.commander_lost)
    state.latch = EstopLatch(session, settings.keys, state.on_estop, authority=settings.estop_authority)
    await state.latch.start()
    subscribers = [subscribe_velocity(session, settings.keys.body_velocity,
                                      lambda command: loop.call_soon_threadsafe(state.on_velocity, command))]
    control = asyncio.create_task(state.control_loop())
    await state.publish_after_motion()
    try:
        yield state
    finally:
        control.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await control
        if state._frame_task is not None:
            with contextlib.suppress(asyncio.CancelledError, RuntimeError):
                await state._frame_task
        for subscriber in subscribers:
            subscriber.undeclare()
        await state.latch.close()
        commanders.close()
        state.close()



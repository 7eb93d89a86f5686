"""The simulator service as a process: the body contract over Zenoh, bad input, e-stop, velocity mode."""

from __future__ import annotations

import asyncio
import base64
import gzip
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agentvln.services.sim.episodes import generate_split, save_episodes
from agentvln.shared.codec import Encoding, decode
from agentvln.shared.contracts.body import EncodedFrame, Observation
from agentvln.shared.messages import BodyState, RGBDFrame
from agentvln.shared.skills import SkillClient, SkillInputRejected, SkillReplyError
from tests.conftest import Network, start_service
from tests.support import Proc


@pytest.fixture(scope="module")
def episodes_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("episodes") / "val_unseen.json.gz"
    episodes = [e for _, eps in generate_split("val_unseen", 2, 3) for e in eps]
    save_episodes(path, episodes)
    return path, episodes


@pytest.fixture(scope="module")
def episodes_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder whose files `reset` may name (AGENTVLN_SIM_EPISODES_DIRS)."""
    return tmp_path_factory.mktemp("episodes-dir")


@pytest.fixture(scope="module")
def sim(network: Network, session: zenoh.Session, episodes_file, episodes_dir: Path, tmp_path_factory) -> Proc:
    env = {"AGENTVLN_SIM_EPISODES_FILE": str(episodes_file[0]), "AGENTVLN_SIM_DEADMAN_S": "0.3",
           "AGENTVLN_SIM_SCENE": "apt1-000003", "AGENTVLN_SIM_EPISODES_DIRS": str(episodes_dir),
           "AGENTVLN_SIM_EPISODES_MAX_BYTES": str(1 << 20)}
    return start_service(network, session, "sim", "sim", 6, tmp_path_factory.mktemp("sim") / "sim.log", env=env)


pytestmark = pytest.mark.usefixtures("sim")


async def test_observe_gives_a_frame_with_intrinsics_and_pose(client: SkillClient) -> None:
    reply = await client.call("sim/observe", {}, encoding=Encoding.MSGPACK, timeout=20)
    frame = RGBDFrame.model_validate(reply["frame"])
    assert frame.rgb.shape == (480, 640, 3) and frame.depth.shape == (480, 640) and frame.instance is None
    assert frame.intrinsics.fx == pytest.approx(320 / math.tan(math.radians(55)))
    assert frame.pose.position[2] == pytest.approx(1.25)
    assert (frame.depth > 0).mean() > 0.95
    with_ids = await client.call("sim/observe", {"instances": True}, timeout=20)
    ids = RGBDFrame.model_validate(with_ids["frame"]).instance
    categories = {int(k): v for k, v in with_ids["categories"].items()}
    assert {categories[i] for i in np.unique(ids) if i} >= {"floor", "wall"}


async def test_observe_sends_the_encodings_asked_for(client: SkillClient) -> None:
    """JPEG colour and millimetre depth decode back to the frame; the default reply is unchanged (raw, float32)."""
    raw = await client.call("sim/observe", {}, encoding=Encoding.MSGPACK, timeout=20)
    exact = RGBDFrame.model_validate(raw["frame"])
    seq = exact.seq
    for depth in ("uint16_mm_png", "uint16_mm_zstd"):
        reply = Observation.model_validate(await client.call(
            "sim/observe", {"seq": seq, "rgb": "jpeg", "jpeg_quality": 85, "depth_encoding": depth},
            encoding=Encoding.MSGPACK, timeout=20))
        assert isinstance(reply.frame, EncodedFrame) and reply.frame.depth is not None
        assert reply.frame.rgb.encoding == "jpeg" and reply.frame.depth.encoding == depth
        frame = reply.decoded()
        assert isinstance(frame, RGBDFrame) and frame.seq == seq
        assert np.abs(frame.rgb.astype(int) - exact.rgb).mean() < 4
        good = (exact.depth > 0) & (exact.depth < 65.0)
        assert np.abs(frame.depth[good] - exact.depth[good]).max() <= 0.0005 + 1e-6
    view = Observation.model_validate(await client.call(
        "sim/observe", {"seq": seq, "depth": False, "rgb": "png"}, encoding=Encoding.MSGPACK, timeout=20))
    assert isinstance(view.frame, EncodedFrame) and view.frame.depth is None
    assert np.array_equal(view.decoded().rgb, exact.rgb)


async def test_primitives_move_and_turn(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)
    before = BodyState.model_validate((await client.call("sim/observe", {}, timeout=20))["state"])
    left = await client.call("sim/act", {"action": "left"}, timeout=20)
    assert left["turned"] == pytest.approx(15.0) and not left["collided"]
    turned = await client.call("sim/act", {"turn": -30}, timeout=20)
    assert BodyState.model_validate(turned["state"]).yaw == pytest.approx(before.yaw - math.radians(15), abs=1e-9)
    for _ in range(200):
        step = await client.call("sim/act", {"action": "forward"}, timeout=20)
        if step["collided"]:
            break
        assert step["moved"] == pytest.approx(0.25)
    else:
        pytest.fail("200 steps without meeting anything")
    assert step["moved"] < 0.25


async def test_episode_reset_and_truth(client: SkillClient, episodes_file) -> None:
    _, episodes = episodes_file
    episode = episodes[1]
    reset = await client.call("sim/reset", {"episode_id": episode.episode_id}, timeout=20)
    assert reset["instruction"] == episode.instruction.instruction_text
    assert reset["scene_id"] == episode.scene_id and reset["episode_id"] == str(episode.episode_id)
    truth = await client.call("sim/truth", {"trajectory": True}, timeout=20)
    assert truth["geodesic_to_goal"] == pytest.approx(episode.info["geodesic_distance"], abs=1e-3)
    assert truth["steps"] == 0 and truth["path_length"] == 0.0 and len(truth["trajectory"]) == 1
    await client.call("sim/act", {"action": "forward"}, timeout=20)
    truth = await client.call("sim/truth", {}, timeout=20)
    assert truth["steps"] == 1 and truth["trajectory"] is None
    assert truth["oracle_geodesic"] <= episode.info["geodesic_distance"] + 1e-6


async def test_an_episode_sent_by_content_needs_no_file(client: SkillClient, episodes_file) -> None:
    """What ``agentvln eval`` sends, for a sim on a host without the evaluator's file: an episode of another
    split than the configured file's, so it can only have come from the request."""
    _, configured = episodes_file
    episode = next(e for _, es in generate_split("val_seen", 1, 1) for e in es)
    episode = episode.model_copy(update={"episode_id": "by-content-1"})
    assert str(episode.episode_id) not in {str(e.episode_id) for e in configured}
    reset = await client.call("sim/reset", {"episode": episode.model_dump(mode="json")}, timeout=60)
    assert reset["episode_id"] == "by-content-1" and reset["instruction"] == episode.instruction.instruction_text
    truth = await client.call("sim/truth", {}, timeout=20)
    assert truth["geodesic_to_goal"] == pytest.approx(episode.info["geodesic_distance"], abs=1e-3)
    big = episode.model_dump(mode="json") | {"padding": "x" * (1 << 20)}
    with pytest.raises(SkillInputRejected) as refused:  # over EPISODE_MAX_BYTES: refused before the sim runs it
        await client.call("sim/reset", {"episode": big}, timeout=20)
    assert "the limit is" in str(refused.value)
    with pytest.raises(SkillInputRejected):  # a path beside the episode is refused, not half-used
        await client.call("sim/reset", {"episode": episode.model_dump(mode="json"), "episodes_file": "/etc/passwd"},
                          timeout=20)


@pytest.mark.parametrize(("skill", "request_", "code"), [
    ("sim/act", {}, "invalid_input"),
    ("sim/act", {"forward": 0.25, "turn": 15}, "invalid_input"),
    ("sim/act", {"forward": 1e9}, "invalid_input"),
    ("sim/act", {"turn": "left"}, "invalid_input"),
    ("sim/act", {"action": "jump"}, "invalid_input"),
    ("sim/drive", {"v": None, "omega": 0}, "invalid_input"),
    ("sim/reset", {}, "invalid_input"),
    ("sim/observe", {"rgb": "webp"}, "invalid_input"),
    ("sim/observe", {"rgb": "jpeg", "jpeg_quality": 0}, "invalid_input"),
    ("sim/observe", {"rgb": "jpeg", "jpeg_quality": 101}, "invalid_input"),
    ("sim/observe", {"depth_encoding": "uint8_cm"}, "invalid_input"),
    ("sim/observe", {"depth": False, "depth_encoding": "uint16_mm_png"}, "invalid_input"),
    ("sim/observe", {"depth_encoding": "none", "instances": True}, "invalid_input"),
    ("sim/reset", {"scene_id": "castle-1"}, "bad_reset"),
    ("sim/reset", {"scene_id": "apt1-000003", "pose": {"x": -5, "y": 0}}, "bad_reset"),
    ("sim/reset", {"episode_id": "no-such-episode"}, "unknown_episode"),
    ("sim/reset", {"episode_id": 0, "episodes_file": "/nonexistent/file.json.gz"}, "episodes_file_refused"),
])
async def test_bad_input_is_a_clear_error(client: SkillClient, sim: Proc, skill: str, request_: dict,
                                          code: str) -> None:
    with pytest.raises(SkillReplyError) as exc:
        await client.call(skill, request_, encoding=Encoding.JSON, timeout=20)
    assert exc.value.code == code and exc.value.detail
    assert sim.alive() and (await client.call("sim/truth", {}, timeout=20))["scene_id"]


def test_nan_typed_in_json_is_refused(session: zenoh.Session, network: Network, sim: Proc) -> None:
    replies = list(session.get(network.keys.skill("sim", "act"), payload=b'{"forward": NaN}', timeout=20))
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == "invalid_input" and sim.alive()


async def test_a_malformed_episode_file_is_a_clear_error(client: SkillClient, episodes_dir: Path) -> None:
    bad = episodes_dir / "bad.json"
    bad.write_text('{"episodes": [{"episode_id": 0}]}')
    with pytest.raises(SkillReplyError) as exc:
        await client.call("sim/reset", {"episode_id": 0, "episodes_file": str(bad)}, timeout=20)
    assert exc.value.code == "bad_reset" and "malformed" in exc.value.detail


async def _estop_seen(client: SkillClient, engaged: bool) -> None:
    """Until the body's state shows the e-stop as put (the topic is asynchronous)."""
    deadline = time.monotonic() + 20
    while (await client.call("sim/observe", {"depth": False}, timeout=20))["state"]["estop"] is not engaged:
        assert time.monotonic() < deadline, f"the body never showed estop={engaged}"
        await asyncio.sleep(0.02)


async def test_episode_files_come_only_from_the_configured_folders(client: SkillClient, sim: Proc, episodes_file,
                                                                   episodes_dir: Path, tmp_path: Path) -> None:
    """A peer names a file: outside the folders, a device, a symlink out, a ``../`` way out, a gzip bomb -
    each refused with a code whose detail names no outside path; the file inside is read, and
    ``../`` spellings of it are one cache entry (the service's memory does not grow with them)."""
    path, episodes = episodes_file
    inside = episodes_dir / "val.json.gz"
    inside.write_bytes(path.read_bytes())
    (tmp_path / "secret.json").write_text('{"episodes": []}')
    os.symlink(tmp_path / "secret.json", episodes_dir / "link-out.json")
    (episodes_dir / "bomb.json.gz").write_bytes(gzip.compress(b" " * (16 << 20)))  # 16 MiB from 16 KB; limit 1 MiB
    refused = [str(tmp_path / "secret.json"), "/etc/shadow", "/etc/passwd", "/dev/zero", "/proc/self/environ",
               str(episodes_dir / ".." / tmp_path.name / "secret.json"), "../secret.json", "link-out.json",
               str(episodes_dir), "no-such.json"]
    for name in refused:
        with pytest.raises(SkillReplyError) as exc:
            await client.call("sim/reset", {"episode_id": 0, "episodes_file": name}, encoding=Encoding.JSON, timeout=20)
        assert exc.value.code == "episodes_file_refused", (name, exc.value)
        assert "/" not in exc.value.detail and "secret" not in exc.value.detail, exc.value.detail
    with pytest.raises(SkillReplyError) as bomb:
        await client.call("sim/reset", {"episode_id": 0, "episodes_file": "bomb.json.gz"}, timeout=20)
    assert bomb.value.code == "episodes_file_too_large" and str(episodes_dir) not in bomb.value.detail
    spellings = [str(inside), "val.json.gz", "./val.json.gz", str(episodes_dir / ".." / episodes_dir.name / "val.json.gz")]
    before = _rss_kib(sim.pid)
    for k in range(50):
        name = spellings[k % 4] if k < 4 else str(episodes_dir / ("./" * k) / "val.json.gz")
        reset = await client.call("sim/reset", {"episode_id": episodes[0].episode_id, "episodes_file": name},
                                  timeout=20)
        assert reset["episode_id"] == str(episodes[0].episode_id)
    assert _rss_kib(sim.pid) - before < 32 * 1024  # one parsed file, not fifty
    assert sim.alive()


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


async def test_estop_is_latched(client: SkillClient, session: zenoh.Session, network: Network) -> None:
    session.put(network.keys.estop, json.dumps({"engaged": True}), encoding="application/json")
    await _estop_seen(client, True)
    try:
        for request_ in ({"action": "forward"}, {"turn": 10}):
            with pytest.raises(SkillReplyError) as exc:
                await client.call("sim/act", request_, timeout=20)
            assert exc.value.code == "estop"
        with pytest.raises(SkillReplyError):
            await client.call("sim/drive", {"v": 0.2, "omega": 0}, timeout=20)
        state = await client.call("sim/observe", {}, timeout=20)
        assert state["state"]["estop"] is True
    finally:
        session.put(network.keys.estop, json.dumps({"engaged": False}), encoding="application/json")
        await _estop_seen(client, False)
    assert not (await client.call("sim/act", {"turn": 10}, timeout=20))["collided"]


async def test_velocity_mode_clamps_and_the_deadman_stops_it(client: SkillClient) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)
    start = (await client.call("sim/truth", {}, timeout=20))["position"]
    reply = await client.call("sim/drive", {"v": 5.0, "omega": 0.0}, timeout=20)
    assert reply["clamped"] and reply["v"] == pytest.approx(0.5)
    await asyncio.sleep(1.2)  # no further commands: the 0.3 s deadman stops the body
    state = (await client.call("sim/observe", {}, timeout=20))["state"]
    assert state["v"] == 0.0
    moved = math.dist(start, (await client.call("sim/truth", {}, timeout=20))["position"])
    assert 0.02 < moved < 0.5 * 0.3 + 0.15
    await asyncio.sleep(0.5)
    assert math.dist(start, (await client.call("sim/truth", {}, timeout=20))["position"]) == pytest.approx(moved)


async def test_a_drive_to_zero_publishes_the_stopped_state(client: SkillClient, session: zenoh.Session,
                                                           network: Network) -> None:
    """Whoever watches body/state (the dashboard, a remote operator) must not be left with "moving"."""
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)
    states: list[BodyState] = []
    sub = session.declare_subscriber(network.keys.body_state,
                                     lambda s: states.append(BodyState.model_validate_json(s.payload.to_bytes())))
    try:
        deadline = time.monotonic() + 10
        while not any(s.v > 0 for s in states) and time.monotonic() < deadline:  # until the subscription is live
            await client.call("sim/drive", {"v": 0.2, "omega": 0.0}, timeout=20)
            await asyncio.sleep(0.05)
        assert any(s.v > 0 for s in states), "no moving state seen"
        await client.call("sim/drive", {"v": 0.0, "omega": 0.0}, timeout=20)
        stopped = time.monotonic()
        while time.monotonic() < stopped + 3 and not (states[-1].v == 0.0 and states[-1].omega == 0.0):
            await asyncio.sleep(0.01)  # the body is at rest: only this fix publishes anything more
    finally:
        sub.undeclare()
    assert states[-1].v == 0.0 and states[-1].omega == 0.0, states[-1]


async def test_frames_and_state_are_published(client: SkillClient, session: zenoh.Session, network: Network) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)  # whichever scene a test left
    frames, states = [], []
    subs = [session.declare_subscriber(network.keys.rgbd, lambda s: frames.append(s.payload.to_bytes())),
            session.declare_subscriber(network.keys.body_state, lambda s: states.append(s.payload.to_bytes()))]
    try:
        deadline = time.monotonic() + 10
        while (not frames or not states) and time.monotonic() < deadline:  # until the subscriptions are live
            await client.call("sim/act", {"action": "right"}, timeout=20)  # each motion publishes both
            await asyncio.sleep(0.05)
    finally:
        for sub in subs:
            sub.undeclare()
    frame = RGBDFrame.model_validate(decode(frames[-1], Encoding.MSGPACK))
    assert frame.rgb.shape == (480, 640, 3)
    assert BodyState.model_validate_json(states[-1]).scene_id == "apt1-000003"


async def test_describe_offers_the_body_contract(client: SkillClient) -> None:
    act = await client.describe("sim/act")
    assert act.tau.value == "planning" and {"action", "forward", "turn"} <= set(act.input_schema["properties"])
    with pytest.raises(SkillInputRejected):
        await client.call("sim/observe", {"instances": "maybe"}, timeout=20)


async def test_topdown_png_over_json_and_msgpack(client: SkillClient) -> None:
    for encoding in (Encoding.JSON, Encoding.MSGPACK):
        reply = await client.call("sim/topdown", {"pixels_per_metre": 20}, encoding=encoding, timeout=20)
        png = base64.b64decode(reply["png"]) if encoding is Encoding.JSON else reply["png"]
        assert png[:4] == b"\x89PNG" and reply["width"] > 100


async def _drive_for(client: SkillClient, seconds: float, v: float, omega: float) -> None:
    """Keep a velocity command alive (faster than the 0.3 s deadman) for ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        await client.call("sim/drive", {"v": v, "omega": omega}, timeout=20)
        await asyncio.sleep(0.1)


async def test_frames_keep_arriving_while_driving(client: SkillClient, session: zenoh.Session,
                                                  network: Network) -> None:
    """Velocity mode publishes frames at ``drive_frame_hz`` (5 by default) while the body moves, so
    perception's map follows a robot that only drives; and one more once it is at rest."""
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)
    await asyncio.sleep(0.5)  # the reset's own frame has gone out
    frames: list[bytes] = []
    sub = session.declare_subscriber(network.keys.rgbd, lambda s: frames.append(s.payload.to_bytes()))
    try:
        await asyncio.sleep(0.3)
        assert not frames  # at rest, nothing is published
        await _drive_for(client, 2.0, 0.0, 0.6)  # turning in place: moving, never colliding
        driving = len(frames)
        await asyncio.sleep(1.0)  # the deadman stops the body; the rest frame follows
        rest = len(frames) - driving
        await asyncio.sleep(0.5)
        quiet = len(frames) - driving - rest
    finally:
        sub.undeclare()
    assert 4 <= driving <= 2.0 * 5 + 3, driving  # frames keep coming, at a bounded rate
    assert rest >= 1 and quiet == 0
    views = {tuple(round(q, 4) for q in RGBDFrame.model_validate(decode(b, Encoding.MSGPACK)).pose.orientation)
             for b in frames}
    assert len(views) >= 4  # each frame shows the body where it has turned to


async def test_estop_stops_a_driving_body_within_one_tick(client: SkillClient, session: zenoh.Session,
                                                          network: Network) -> None:
    """E-stop engaged while the body moves in velocity mode: it stops within one control tick
    (20 Hz here), stays stopped, and drive refuses until the e-stop is released."""
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)
    states: list[tuple[float, BodyState]] = []
    sub = session.declare_subscriber(
        network.keys.body_state,
        lambda s: states.append((time.monotonic(), BodyState.model_validate_json(s.payload.to_bytes()))))
    v, omega, dt = 0.15, 0.5, 1 / 20
    try:
        await asyncio.sleep(0.3)
        await _drive_for(client, 0.8, v, omega)
        assert states and states[-1][1].v == pytest.approx(v) and not states[-1][1].estop  # moving
        await client.call("sim/drive", {"v": v, "omega": omega}, timeout=20)
        engaged_at = time.monotonic()
        session.put(network.keys.estop, json.dumps({"engaged": True}), encoding="application/json")
        for _ in range(6):  # whoever keeps commanding is refused
            await asyncio.sleep(0.1)
            with pytest.raises(SkillReplyError) as exc:
                await client.call("sim/drive", {"v": v, "omega": omega}, timeout=20)
            assert exc.value.code == "estop"
        first = next((t, s) for t, s in states if s.estop)
        stopped = BodyState.model_validate((await client.call("sim/observe", {}, timeout=20))["state"])
        await asyncio.sleep(0.4)
        later = BodyState.model_validate((await client.call("sim/observe", {}, timeout=20))["state"])
    finally:
        sub.undeclare()
        session.put(network.keys.estop, json.dumps({"engaged": False}), encoding="application/json")
        await asyncio.sleep(0.3)
    assert first[0] - engaged_at < 1.0 and first[1].v == 0.0 and first[1].omega == 0.0 and stopped.estop
    # at most the one tick already in flight when the e-stop landed (up to 3 dt of wall time)
    assert math.dist((first[1].x, first[1].y), (stopped.x, stopped.y)) <= v * 3 * dt + 1e-9
    assert abs(math.remainder(stopped.yaw - first[1].yaw, math.tau)) <= omega * 3 * dt + 1e-9
    assert (later.x, later.y, later.yaw) == (stopped.x, stopped.y, stopped.yaw) and later.v == 0.0
    released = await client.call("sim/drive", {"v": 0.0, "omega": 0.3}, timeout=20)
    assert released["omega"] == pytest.approx(0.3)  # accepted again once released


async def test_a_payload_bomb_does_not_delay_the_deadman(client: SkillClient, session: zenoh.Session,
                                                         network: Network, sim: Proc) -> None:
    """A 32 MiB msgpack array of empty maps sent to `reset` (it took 10 s and 2.3 GB to decode, and
    held the control loop as long) is refused at once, and the 0.3 s deadman stops a driving body on time."""
    await client.call("sim/reset", {"scene_id": "apt1-000003"}, timeout=20)
    states: list[tuple[float, BodyState]] = []
    sub = session.declare_subscriber(
        network.keys.body_state,
        lambda s: states.append((time.monotonic(), BodyState.model_validate_json(s.payload.to_bytes()))))
    n = 32 * 1024 * 1024 - 1024
    bomb = b"\x81\xaaepisode_id\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    try:
        await _drive_for(client, 0.5, 0.0, 0.5)  # turning in place
        assert states and states[-1][1].omega == pytest.approx(0.5)
        await client.call("sim/drive", {"v": 0.0, "omega": 0.5}, timeout=20)
        last_command = time.monotonic()
        replies = await asyncio.to_thread(lambda: list(session.get(network.keys.skill("sim", "reset"), payload=bomb,
                                                                   encoding="application/msgpack", timeout=30)))
        deadline = time.monotonic() + 10
        while not any(s.omega == 0.0 for t, s in states if t > last_command) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
    finally:
        sub.undeclare()
    body = json.loads(replies[0].err.payload.to_bytes())
    assert body["error"] == "payload_too_large"
    stopped = next(t for t, s in states if t > last_command and s.omega == 0.0)
    assert stopped - last_command < 0.3 + 0.4, f"the deadman fired {stopped - last_command:.2f} s after the last command"
    assert sim.alive() and (await client.call("sim/truth", {}, timeout=20))["scene_id"] == "apt1-000003"

"""The brain fetching compressed frames (``observe_rgb=jpeg``, ``observe_depth=uint16_mm_zstd``) over the
whole stack: the task runs as with raw frames, and the frame the brain decided on is the JPEG it asked for."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from agentvln.services.sim.episodes import generate_split, save_episodes
from agentvln.shared.codec import Encoding
from agentvln.shared.messages import RGBDFrame
from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service
from tests.support import TaskEvents, wait_task

QUALITY = 5  # far below anything a deployment would choose: the blocks show in the brain's thumbnail


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("episodes") / "val_unseen.json.gz"
    eps = [e for _, es in generate_split("val_unseen", 1, 3) for e in es]
    save_episodes(path, eps)
    return path, eps


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, episodes, tmp_path_factory) -> None:
    logs = tmp_path_factory.mktemp("brain-links")
    start_service(network, session, "sim", "sim", 6, logs / "sim.log",
                  env={"AGENTVLN_SIM_EPISODES_FILE": str(episodes[0])})
    start_service(network, session, "perception", "perception", 5, logs / "perception.log")
    start_service(network, session, "planner", "planner", 3, logs / "planner.log")
    start_service(network, session, "brain", "brain", 4, logs / "brain.log",
                  env={"AGENTVLN_BRAIN_BACKEND": "oracle", "AGENTVLN_BRAIN_OBSERVE_RGB": "jpeg",
                       "AGENTVLN_BRAIN_OBSERVE_JPEG_QUALITY": str(QUALITY),
                       "AGENTVLN_BRAIN_OBSERVE_DEPTH": "uint16_mm_zstd"})


pytestmark = pytest.mark.usefixtures("stack")


def _thumbnail(frame_jpeg: str) -> np.ndarray:
    data = np.frombuffer(base64.b64decode(frame_jpeg), np.uint8)
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(int)


async def test_the_oracle_brain_finishes_on_compressed_frames(client: SkillClient, episodes, session: zenoh.Session,
                                                              network: Network) -> None:
    _, eps = episodes
    episode = eps[0]
    with TaskEvents(session, network.keys, network.settings()) as events:
        await client.call("sim/reset", {"episode_id": episode.episode_id}, timeout=20)
        task = await client.call("brain/submit", {"instruction": episode.instruction.instruction_text,
                                                  "episode_id": str(episode.episode_id)}, timeout=10)
        done = await wait_task(client, task["task_id"], timeout=300)
    assert done["state"] == "succeeded" and done["reason"] == "stop", done
    decisions = [e for e in events if e.task_id == task["task_id"] and e.kind == "decision"]
    assert decisions and all(d.data.latency.observe_s > 0 for d in decisions)
    # the last decision's frame (nothing moved after the stop: the body still holds it), raw, against
    # the thumbnail of what the brain decided on: the JPEG at QUALITY, not the raw frame
    last = decisions[-1].data
    raw = RGBDFrame.model_validate((await client.call("sim/observe", {"seq": last.frame_seq},
                                                       encoding=Encoding.MSGPACK, timeout=20))["frame"])
    shown = _thumbnail(last.frame_jpeg)
    exact = cv2.resize(raw.rgb, (shown.shape[1], shown.shape[0]), interpolation=cv2.INTER_AREA).astype(int)
    jpeg = cv2.imdecode(cv2.imencode(".jpg", cv2.cvtColor(raw.rgb, cv2.COLOR_RGB2BGR),
                                     [cv2.IMWRITE_JPEG_QUALITY, QUALITY])[1], cv2.IMREAD_COLOR)
    lossy = cv2.resize(cv2.cvtColor(jpeg, cv2.COLOR_BGR2RGB), (shown.shape[1], shown.shape[0]),
                       interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(shown - lossy).mean() < np.abs(shown - exact).mean()

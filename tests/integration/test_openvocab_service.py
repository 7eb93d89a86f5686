"""The perception service as a process with the owlv2 detector (a tiny random OWLv2 built offline) beside
the simulator: detect and measure over Zenoh, bad labels and odd frames answered, the service alive; a
folder that does not load stops the start. Random weights: the structure is checked, not what is found."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import zenoh

pytest.importorskip("torch")
pytest.importorskip("transformers")

from agentvln.shared.codec import Encoding, encode  # noqa: E402
from agentvln.shared.messages import CameraIntrinsics, Pose, RGBDFrame  # noqa: E402
from agentvln.shared.skills import SkillClient, SkillReplyError  # noqa: E402
from tests.conftest import Network, live_skill_count  # noqa: E402
from tests.support import Proc, wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(900)  # torch's import and the model's start take a while on a busy machine


def start(network: Network, session: zenoh.Session, target: str, expect: int, log: Path,
          env: dict[str, str] | None = None) -> Proc:
    """``agentvln serve`` with a longer wait for its skills than the suite's (torch is imported first)."""
    from tests.support import AGENTVLN

    proc = network.start([AGENTVLN, "serve", target], log, env)

    def ready() -> bool:
        if not proc.alive():
            raise RuntimeError(f"{target} exited early:\n{proc.output()}")
        return live_skill_count(session, network.keys, target) >= expect

    wait_for(ready, 300, f"{target} skills", interval=0.2)
    return proc


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from agentvln.services.perception.tiny_owlv2 import build_tiny_owlv2

    return build_tiny_owlv2(tmp_path_factory.mktemp("owlv2") / "tiny-owlv2", hub_layout=True)


def owl_env(folder: Path) -> dict[str, str]:
    return {"AGENTVLN_PERCEPTION_DETECTOR": "owlv2", "AGENTVLN_PERCEPTION_DETECTOR_MODEL_PATH": str(folder),
            "AGENTVLN_PERCEPTION_DETECTOR_DEVICE": "cpu", "AGENTVLN_PERCEPTION_DETECTOR_THRESHOLD": "0.0",
            "AGENTVLN_PERCEPTION_FRAME_MAX_AGE_S": "120"}  # the topic's latest frame is the one detect looks at


@pytest.fixture(scope="module")
def services(network: Network, session: zenoh.Session, tiny: Path, tmp_path_factory) -> tuple[Proc, Proc]:
    logs = tmp_path_factory.mktemp("owl-service")
    sim = start(network, session, "sim", 6, logs / "sim.log", env={"AGENTVLN_SIM_SCENE": "apt1-000002"})
    perception = start(network, session, "perception", 5, logs / "perception.log", env=owl_env(tiny))
    return sim, perception


def odd_frame(seq: int, width: int, height: int, depth: float) -> RGBDFrame:
    return RGBDFrame(seq=seq, stamp=float(seq), intrinsics=CameraIntrinsics(width=width, height=height, fx=width,
                                                                            fy=width, cx=(width - 1) / 2,
                                                                            cy=(height - 1) / 2),
                     pose=Pose(position=(0.0, 0.0, 1.25), orientation=(0.5, -0.5, 0.5, -0.5)),
                     rgb=np.zeros((height, width, 3), np.uint8), depth=np.full((height, width), depth, np.float32))


async def publish_and_wait(client: SkillClient, session: zenoh.Session, network: Network, frame: RGBDFrame) -> None:
    """Put ``frame`` on sensor/rgbd as a body would, and wait until perception's latest frame is it."""
    session.put(network.keys.rgbd, encode(frame, Encoding.MSGPACK), encoding="application/msgpack")
    for _ in range(200):
        try:  # answered from the frames perception holds once it came; the simulator never had this number
            await client.call("perception/perceive", {"frame_seq": frame.seq}, timeout=30)
            return
        except SkillReplyError as exc:
            assert exc.code == "stale_frame", exc
    pytest.fail(f"perception never took frame {frame.seq} from the topic")


async def test_detect_and_measure_over_zenoh(client: SkillClient, services: tuple[Proc, Proc]) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=30)
    await client.call("sim/act", {"turn": 15}, timeout=30)  # publishes the view on the topic
    found = await client.call("perception/detect", {}, timeout=120)
    assert found["detector"] == "owlv2" and found["objects"]
    for o in found["objects"]:
        assert o["instance"] is None and 0.0 <= o["score"] <= 1.0 and o["pixels"] >= 60
        u0, v0, u1, v1 = o["box"]
        assert 0 <= u0 <= u1 < 640 and 0 <= v0 <= v1 < 480 and o["depth"] > 0 and len(o["world"]) == 3
    sofas = await client.call("perception/detect", {"labels": ["couch"]}, timeout=120)
    assert sofas["objects"] and {o["label"] for o in sofas["objects"]} == {"sofa"}  # the query's category
    free = await client.call("perception/detect", {"labels": ["red mug"]}, timeout=120)
    assert {o["label"] for o in free["objects"]} <= {"red mug"}  # free text is a query too
    answer = await client.call("perception/measure", {"label": "couch"}, timeout=120)
    assert answer["answered"] and answer["label"] == "sofa" and answer["distance"] > 0
    assert all(p.alive() for p in services)


async def test_bad_labels_are_refused_and_the_service_stays(client: SkillClient, services: tuple[Proc, Proc]) -> None:
    for labels, why in [([""], "empty label"), (["a very long and detailed description of one particular chair"],
                                                "too long")]:
        with pytest.raises(SkillReplyError) as refused:
            await client.call("perception/detect", {"labels": labels}, timeout=120)
        assert refused.value.code == "invalid_input" and why in refused.value.detail
    answer = await client.call("perception/measure", {"label": " "}, timeout=120)
    assert not answer["answered"] and "empty label" in answer["answer"]
    assert all(p.alive() for p in services)
    again = await client.call("perception/detect", {"labels": ["sofa"]}, timeout=120)
    assert again["detector"] == "owlv2"


async def test_odd_frames_are_answered(client: SkillClient, session: zenoh.Session, network: Network,
                                       services: tuple[Proc, Proc]) -> None:
    """A one-pixel image and an image with no depth reading: answered (nothing placed), the service alive."""
    for seq, frame in enumerate([odd_frame(0, 1, 1, 2.0), odd_frame(0, 64, 48, float("nan"))], start=10**6):
        frame = frame.model_copy(update={"seq": seq})
        await publish_and_wait(client, session, network, frame)
        found = await client.call("perception/detect", {"min_pixels": 1}, timeout=120)
        assert found["frame_seq"] == seq and isinstance(found["objects"], list)
        if frame.intrinsics.width == 64:
            assert found["objects"] == []  # boxes without depth are not placed
    assert all(p.alive() for p in services)


def test_a_folder_that_does_not_load_stops_the_service(network: Network, tiny: Path, tmp_path: Path) -> None:
    from tests.support import AGENTVLN

    broken = tmp_path / "corrupt"
    shutil.copytree(tiny, broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    env = owl_env(broken) | {"AGENTVLN_ROBOT": f"{network.robot}-broken"}  # never beside the good one
    proc = network.start([AGENTVLN, "serve", "perception"], tmp_path / "broken.log", env)
    wait_for(lambda: not proc.alive(), 300, "the service with a corrupt model to exit", interval=0.2)
    assert proc.popen.returncode != 0 and "cannot be loaded" in proc.output()

"""The perception service as a process with the learned detector (a checkpoint ``agentvln perception
train`` wrote on a tiny configuration) beside the simulator: detect and measure over Zenoh, and a bad
folder stopping the start with the reason. Tiny training: the structure is checked, not what is found."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

pytest.importorskip("torch")

from agentvln.shared.skills import SkillClient  # noqa: E402
from tests.conftest import Network  # noqa: E402
from tests.integration.test_openvocab_service import start  # noqa: E402
from tests.support import AGENTVLN, Proc, wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(900)  # torch's import and the training take a while on a busy machine


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``agentvln perception train`` itself, on a tiny configuration (seconds)."""
    out = tmp_path_factory.mktemp("learned") / "ck"
    done = subprocess.run([AGENTVLN, "perception", "train", "--out", str(out), "--train-scenes", "2",
                           "--frames-per-scene", "3", "--val-scenes", "1", "--val-frames-per-scene", "2",
                           "--epochs", "1", "--width", "4", "--input-width", "32", "--input-height", "24"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "IoU on 2 val_unseen frames" in done.stdout and "mean IoU" in done.stdout
    assert "training" in done.stderr  # the progress bar
    return out


def learned_env(folder: Path) -> dict[str, str]:
    return {"AGENTVLN_PERCEPTION_DETECTOR": "learned", "AGENTVLN_PERCEPTION_DETECTOR_MODEL_PATH": str(folder),
            "AGENTVLN_PERCEPTION_DETECTOR_THRESHOLD": "0.0", "AGENTVLN_PERCEPTION_FRAME_MAX_AGE_S": "120"}


@pytest.fixture(scope="module")
def services(network: Network, session: zenoh.Session, checkpoint: Path, tmp_path_factory) -> tuple[Proc, Proc]:
    logs = tmp_path_factory.mktemp("learned-service")
    sim = start(network, session, "sim", 6, logs / "sim.log", env={"AGENTVLN_SIM_SCENE": "apt1-500000"})
    perception = start(network, session, "perception", 5, logs / "perception.log", env=learned_env(checkpoint))
    return sim, perception


async def test_detect_and_measure_over_zenoh(client: SkillClient, services: tuple[Proc, Proc]) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-500000"}, timeout=30)
    await client.call("sim/act", {"turn": 15}, timeout=30)
    found = await client.call("perception/detect", {"min_pixels": 1}, timeout=120)
    assert found["detector"] == "learned" and isinstance(found["objects"], list)
    for o in found["objects"]:
        assert o["instance"] is None and 0.0 <= o["score"] <= 1.0
        u0, v0, u1, v1 = o["box"]
        assert 0 <= u0 <= u1 < 640 and 0 <= v0 <= v1 < 480 and o["depth"] > 0 and len(o["world"]) == 3
    answer = await client.call("perception/measure", {"label": "sofa"}, timeout=120)
    assert isinstance(answer["answered"], bool) and answer["answer"]
    if answer["answered"]:
        assert answer["distance"] > 0
    assert all(p.alive() for p in services)


@pytest.mark.parametrize("breakage, reason", [("version", "this AgentVLN reads version"),
                                              ("weights", "does not load into the network")])
def test_a_bad_folder_stops_the_service(network: Network, checkpoint: Path, tmp_path: Path, breakage: str,
                                        reason: str) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    if breakage == "version":
        raw = json.loads((broken / "config.json").read_text())
        (broken / "config.json").write_text(json.dumps(raw | {"version": 0}))
    else:
        (broken / "model.pt").write_bytes(b"not a torch file")
    env = learned_env(broken) | {"AGENTVLN_ROBOT": f"{network.robot}-broken"}  # never beside the good one
    proc = network.start([AGENTVLN, "serve", "perception"], tmp_path / "broken.log", env)
    wait_for(lambda: not proc.alive(), 300, "the service with a bad checkpoint to exit", interval=0.2)
    assert proc.popen.returncode != 0 and reason in proc.output()

"""The ``openai`` backend against a real OpenAI-compatible server: ``transformers serve`` with the tiny model.

Opt-in (services/brain/README.md, "A real OpenAI-compatible server"): it needs the ``openai``
package (``pip install -e '.[serve]'``), which CI does not install, and
``AGENTVLN_TEST_REAL_OPENAI_SERVER=1``. What it checks is what the scripted server of
``test_brain_openai.py`` cannot: that a real server renders the backend's request with the model's
chat template and sees its image parts, and that a task runs through it to its end.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

pytest.importorskip("torch")
pytest.importorskip("openai", reason="the server needs the [serve] extra (openai's types)")
if os.environ.get("AGENTVLN_TEST_REAL_OPENAI_SERVER") != "1":
    pytest.skip("opt-in: AGENTVLN_TEST_REAL_OPENAI_SERVER=1", allow_module_level=True)

from agentvln.shared.skills import SkillClient  # noqa: E402
from tests.conftest import Network, start_service  # noqa: E402
from tests.support import Proc, free_port, wait_for, wait_task  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201 - a generator fixture
    from agentvln.services.brain.vlm.tiny import build_tiny_qwen

    folder = build_tiny_qwen(tmp_path_factory.mktemp("served") / "tiny")
    port = free_port()
    log = tmp_path_factory.mktemp("served-logs") / "serve.log"
    proc = Proc([sys.executable, "-m", "agentvln.services.brain.vlm.serve", str(folder), "--host", "127.0.0.1",
                 "--port", str(port), "--device", "cpu"], env={"OMP_NUM_THREADS": "1"}, log=log)

    def healthy() -> bool:
        assert proc.alive(), proc.output()[-3000:]
        try:
            return httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_for(healthy, 300, "transformers serve", interval=1.0)
        yield {"url": f"http://127.0.0.1:{port}/v1", "model": str(folder), "folder": folder}
    finally:
        proc.stop()


def test_the_server_sees_the_image_parts(server: dict) -> None:
    """Prompt tokens with images: the template's text plus each frame's visual tokens, as in-process."""
    from agentvln.services.brain.backends.base import DecisionInput
    from agentvln.services.brain.backends.openai import OpenAIPolicy
    from agentvln.services.brain.vlm.loader import load_processor

    rgb = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    inp = DecisionInput(instruction="", prompt="History: <image>. Now observe: <image>.", images=[rgb, rgb],
                        frame=None, candidates=[], decision=0, client=None)  # type: ignore[arg-type]
    policy = OpenAIPolicy(server["url"], server["model"], timeout=120, retries=0, max_tokens=4)
    reply = httpx.post(policy.url, json=policy.request(inp), timeout=300).json()
    processor = load_processor(server["folder"])
    from PIL import Image

    image = Image.fromarray(rgb)
    local = processor.apply_chat_template(
        [{"role": "user", "content": [{"type": "text", "text": "History: "}, {"type": "image", "image": image},
                                      {"type": "text", "text": ". Now observe: "}, {"type": "image", "image": image},
                                      {"type": "text", "text": "."}]}],
        add_generation_prompt=True, tokenize=True, return_dict=True, return_tensors="pt")
    assert reply["usage"]["prompt_tokens"] == local["input_ids"].shape[1], json.dumps(reply)[:500]
    assert local["image_grid_thw"].shape[0] == 2


async def test_a_task_runs_through_the_real_server(server: dict, network: Network, session: zenoh.Session,
                                                   client: SkillClient, tmp_path: Path) -> None:
    env = {"AGENTVLN_BRAIN_BACKEND": "openai", "AGENTVLN_BRAIN_OPENAI_BASE_URL": server["url"],
           "AGENTVLN_BRAIN_OPENAI_MODEL": server["model"], "AGENTVLN_BRAIN_OPENAI_TIMEOUT_S": "300"}
    start_service(network, session, "sim", "sim", 6, tmp_path / "sim.log")
    start_service(network, session, "perception", "perception", 5, tmp_path / "perception.log")
    start_service(network, session, "planner", "planner", 3, tmp_path / "planner.log")
    start_service(network, session, "brain", "brain", 5, tmp_path / "brain.log", env=env)
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=60)
    task = await client.call("brain/submit", {"instruction": "walk to the sofa and stop",
                                              "options": {"max_steps": 3}}, timeout=30)
    done = await wait_task(client, task["task_id"], timeout=400)
    assert not (done["reason"] or "").startswith("error"), done
    assert done["decisions"] >= 1
    events = await client.call("brain/events", {"task_id": task["task_id"]}, timeout=30)
    decisions = [e["data"] for e in events["events"] if e["kind"] == "decision"]
    assert decisions and all(isinstance(d["raw"], str) for d in decisions)

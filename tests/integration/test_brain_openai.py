"""The brain with an OpenAI-compatible model server (a scripted one on 127.0.0.1), in both dialects."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import zenoh

from agentvln.shared.skills import SkillClient
from tests.conftest import Network, start_service
from tests.support import TaskEvents, free_port, wait_task


class ScriptedModelServer:
    """Answers /v1/chat/completions from a script and keeps every request it got."""

    def __init__(self) -> None:
        self.port = free_port()
        self.requests: list[dict] = []
        self.script: list[dict] = []
        self.failures_first = 0
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append(body)
                if outer.failures_first > 0:
                    outer.failures_first -= 1
                    self.send_response(503)
                    self.end_headers()
                    return
                message = outer.script.pop(0) if outer.script else {"role": "assistant", "content": "STOP"}
                data = json.dumps({"choices": [{"index": 0, "message": message}]}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def model_server():
    server = ScriptedModelServer()
    yield server
    server.close()


@pytest.fixture(scope="module")
def stack(network: Network, session: zenoh.Session, model_server: ScriptedModelServer, tmp_path_factory) -> dict:
    logs = tmp_path_factory.mktemp("brain-openai")
    env = {"AGENTVLN_BRAIN_BACKEND": "openai", "AGENTVLN_BRAIN_OPENAI_BASE_URL": f"http://127.0.0.1:{model_server.port}/v1",
           "AGENTVLN_BRAIN_OPENAI_MODEL": "tiny", "AGENTVLN_BRAIN_OPENAI_API_KEY": "secret-token"}
    return {"sim": start_service(network, session, "sim", "sim", 6, logs / "sim.log"),
            "perception": start_service(network, session, "perception", "perception", 5, logs / "perception.log"),
            "planner": start_service(network, session, "planner", "planner", 3, logs / "planner.log"),
            "brain": start_service(network, session, "brain", "brain", 4, logs / "brain.log", env=env)}


pytestmark = pytest.mark.usefixtures("stack")




async def test_agentvln_dialect_over_openai(client: SkillClient, model_server: ScriptedModelServer) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    model_server.requests.clear()
    model_server.failures_first = 1  # one 503 first: retried with backoff
    model_server.script = [{"role": "assistant", "content": "<action> TURN_LEFT TURN_LEFT"},
                           {"role": "assistant", "content": "<action> FORWARD"},
                           {"role": "assistant", "content": "STOP"}]
    task = await client.call("brain/submit", {"instruction": "Turn left and stop."}, timeout=10)
    done = await wait_task(client, task["task_id"])
    assert done["state"] == "succeeded" and done["decisions"] == 3 and done["steps"] == 3
    assert len(model_server.requests) == 4
    last = model_server.requests[-1]
    assert last["model"] == "tiny" and "tools" not in last
    content = last["messages"][0]["content"]
    images = [p for p in content if p["type"] == "image_url"]
    assert len(images) == 3  # two history frames, then the current one
    assert all(p["image_url"]["url"].startswith("data:image/jpeg;base64,") for p in images)
    text = "".join(p["text"] for p in content if p["type"] == "text")
    assert text.startswith("You are an autonomous navigation assistant. Your task is to Turn left and stop.")
    assert content[-1] == {"type": "text", "text": "."}


async def test_tools_dialect_with_a_qd_pcot_round(client: SkillClient, model_server: ScriptedModelServer,
                                                  session: zenoh.Session, network: Network) -> None:
    await client.call("sim/reset", {"scene_id": "apt1-000002"}, timeout=20)
    model_server.requests.clear()
    call = lambda name, args: {"role": "assistant", "content": None, "tool_calls": [  # noqa: E731
        {"id": "1", "type": "function", "function": {"name": name, "arguments": json.dumps(args)}}]}
    model_server.script = [call("perception__measure", {"question": "How much free space is ahead?"}),
                           call("planner__move", {"action": "right", "count": 2}),
                           call("done", {})]
    with TaskEvents(session, network.keys, network.settings()) as events:
        task = await client.call("brain/submit", {"instruction": "Turn right and stop.",
                                                  "options": {"dialect": "tools"}}, timeout=10)
        done = await wait_task(client, task["task_id"])
    assert done["state"] == "succeeded" and done["decisions"] == 2 and done["steps"] == 2
    first = model_server.requests[0]
    names = [t["function"]["name"] for t in first["tools"]]
    assert {"perception__measure", "planner__navigate", "planner__move", "done"} <= set(names)
    assert first["messages"][0]["role"] == "system"
    second_text = "".join(p.get("text", "") for p in model_server.requests[1]["messages"][1]["content"])
    assert "Perception answered: There" in second_text and "free space ahead of you" in second_text
    decision = next(e for e in events if e.task_id == task["task_id"] and e.kind == "decision")
    assert decision.data.queries[0].call.skill == "perception/measure"
    assert decision.data.call.skill == "planner/move" and decision.data.call.arguments.action == "right"


async def test_a_model_server_that_is_down_fails_the_task_clearly(client: SkillClient,
                                                                  model_server: ScriptedModelServer) -> None:
    model_server.failures_first = 10  # more than the retries
    try:
        task = await client.call("brain/submit", {"instruction": "Anything."}, timeout=10)
        done = await wait_task(client, task["task_id"])
    finally:
        model_server.failures_first = 0
    assert done["state"] == "failed" and "model server failed" in done["reason"]
    assert model_server.requests[-1]["model"] == "tiny"

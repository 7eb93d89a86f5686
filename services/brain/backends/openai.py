"""Any OpenAI-compatible chat server as the policy: vLLM, SGLang, llama.cpp server, Ollama.

Images go as JPEG data URLs, in the order the prompt's ``<image>`` markers give (history, then the
current frame). In the `tools` dialect the skills go as OpenAI tools and a returned tool call is
written back as Qwen's ``<tool_call>`` text, so one parser reads every backend. Timeouts and
retries with exponential backoff on connection errors, 429 and 5xx.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
from typing import TYPE_CHECKING, Any

import cv2
import httpx
import numpy as np

from agentvln.services.brain.backends.base import DecisionInput, PolicyReply, backends

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.messages import Task

log = logging.getLogger(__name__)


def data_url(rgb: np.ndarray, quality: int = 85) -> str:
    ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(jpg.tobytes()).decode("ascii")


def user_content(prompt: str, images: list[np.ndarray]) -> list[dict[str, Any]]:
    """The prompt split on ``<image>``, text and image parts in order (the official chat structure)."""
    pieces = prompt.split("<image>")
    if len(pieces) - 1 != len(images):
        raise ValueError(f"the prompt has {len(pieces) - 1} <image> markers for {len(images)} images")
    content: list[dict[str, Any]] = []
    for i, text in enumerate(pieces):
        if text:
            content.append({"type": "text", "text": text})
        if i < len(images):
            content.append({"type": "image_url", "image_url": {"url": data_url(images[i])}})
    return content


class OpenAIPolicy:
    name = "openai"
    needs_depth = False  # a VLM is shown colour only

    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout: float = 60.0,
                 retries: int = 3, max_tokens: int = 128) -> None:
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model = model
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.timeout = timeout
        self.retries = retries
        self.max_tokens = max_tokens

    def request(self, inp: DecisionInput) -> dict[str, Any]:
        messages: list[dict[str, Any]] = []
        if inp.system:
            messages.append({"role": "system", "content": inp.system})
        messages.append({"role": "user", "content": user_content(inp.prompt, inp.images)})
        body: dict[str, Any] = {"model": self.model, "messages": messages, "max_tokens": self.max_tokens,
                                "temperature": 0.0}
        if inp.tools:
            body["tools"] = inp.tools
            body["tool_choice"] = "auto"
        return body

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        body = self.request(inp)
        delay = 0.5
        async with httpx.AsyncClient(timeout=self.timeout, headers=self.headers) as http:
            for attempt in range(self.retries + 1):
                try:
                    response = await http.post(self.url, json=body)
                except httpx.TransportError as exc:
                    error: str = f"{type(exc).__name__}: {exc}"
                else:
                    if response.status_code == 200:
                        return PolicyReply(self._text(response.json()))
                    error = f"HTTP {response.status_code}: {response.text[:200]}"
                    if response.status_code != 429 and response.status_code < 500:
                        raise RuntimeError(f"model server refused the request: {error}")
                if attempt < self.retries:
                    log.warning("model server: %s; retrying in %.1f s", error, delay)
                    await asyncio.sleep(delay)
                    delay *= 2
        raise RuntimeError(f"model server failed after {self.retries + 1} tries: {error}")

    @staticmethod
    def _text(reply: dict[str, Any]) -> str:
        try:
            message = reply["choices"][0]["message"]
        except (KeyError, IndexError, TypeError):
            raise RuntimeError(f"unexpected model server reply: {str(reply)[:200]}") from None
        calls = message.get("tool_calls") or []
        if calls:
            fn = calls[0].get("function", {})
            args = fn.get("arguments", "{}")
            args = json.loads(args) if isinstance(args, str) and args.strip() else (args or {})
            return "<tool_call>" + json.dumps({"name": fn.get("name"), "arguments": args}) + "</tool_call>"
        return str(message.get("content") or "")


@backends.register("openai")
def _openai(settings: BrainSettings, task: Task) -> OpenAIPolicy:
    key = settings.openai_api_key.get_secret_value() if settings.openai_api_key else None
    return OpenAIPolicy(settings.openai_base_url, settings.openai_model, key, settings.openai_timeout_s,
                        settings.openai_retries)

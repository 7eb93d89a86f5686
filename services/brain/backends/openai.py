"""Any OpenAI-compatible chat server as the policy: vLLM, SGLang, llama.cpp server, Ollama.

Images go as JPEG data URLs, in the order the prompt's ``<image>`` markers give (history, then the
current frame), the history frames downscaled to the brain's ``history_max_pixels`` as the transformers
backend does (a server applies only its processor's bounds); PNG instead of JPEG with
``openai_image_format=png`` (lossless). In the `tools` dialect the skills go as OpenAI tools and a returned tool call is
written back as Qwen's ``<tool_call>`` text, so one parser reads every backend. Timeouts and
retries with exponential backoff on connection errors, 429 and 5xx.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
from typing import TYPE_CHECKING, Any, Literal

import cv2
import httpx
import numpy as np

from agentvln.services.brain.backends.base import DecisionInput, PolicyReply, backends
from agentvln.shared.model_input import content, fit_pixels

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.messages import Task

log = logging.getLogger(__name__)


ImageFormat = Literal["jpeg", "png"]


def data_url(rgb: np.ndarray, quality: int = 85, image_format: ImageFormat = "jpeg") -> str:
    """The frame as a data URL: JPEG (small; what the scripted tests and remote servers get) or PNG (lossless:
    the server decodes exactly the frame the transformers backend would use)."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if image_format == "png":
        ok, data = cv2.imencode(".png", bgr)
    else:
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"{image_format} encoding failed")
    return f"data:image/{image_format};base64," + base64.b64encode(data.tobytes()).decode("ascii")


def fit(rgb: np.ndarray, max_pixels: int | None) -> np.ndarray:
    """The frame downscaled to ``max_pixels`` (None or 0: as it is), exactly as the transformers backend does."""
    if not max_pixels or rgb.shape[0] * rgb.shape[1] <= max_pixels:
        return rgb
    return np.asarray(fit_pixels(rgb, max_pixels))


def user_content(prompt: str, images: list[np.ndarray], image_format: ImageFormat = "jpeg",
                 current_max_pixels: int | None = None, history_max_pixels: int | None = None) -> list[dict[str, Any]]:
    """The prompt split on ``<image>``, text and image parts in order (the official chat structure).

    History frames (all but the last image) are downscaled to ``history_max_pixels`` here, as the
    transformers backend and the trainer do: a server applies only its own processor's bounds, so
    without this a served checkpoint would see full-size history frames it was not trained on.
    """
    last = len(images) - 1
    urls = [data_url(fit(rgb, current_max_pixels if i == last else history_max_pixels), image_format=image_format)
            for i, rgb in enumerate(images)]
    # the official structure from the one code that builds it; OpenAI's image part carries a URL
    return [{"type": "image_url", "image_url": {"url": part["image"]}} if part["type"] == "image" else part
            for part in content(prompt, urls)]


class OpenAIPolicy:
    name = "openai"
    needs_depth = False  # a VLM is shown colour only

    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout: float = 60.0,
                 retries: int = 3, max_tokens: int = 128, image_format: ImageFormat = "jpeg",
                 current_max_pixels: int | None = None, history_max_pixels: int | None = None) -> None:
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model = model
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.timeout = timeout
        self.retries = retries
        self.max_tokens = max_tokens
        self.image_format: ImageFormat = image_format
        self.current_max_pixels = current_max_pixels
        self.history_max_pixels = history_max_pixels

    def request(self, inp: DecisionInput) -> dict[str, Any]:
        messages: list[dict[str, Any]] = []
        if inp.system:
            messages.append({"role": "system", "content": inp.system})
        messages.append({"role": "user", "content": user_content(inp.prompt, inp.images, self.image_format,
                                                                 self.current_max_pixels, self.history_max_pixels)})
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
                        settings.openai_retries, image_format=settings.openai_image_format,
                        history_max_pixels=settings.history_max_pixels)

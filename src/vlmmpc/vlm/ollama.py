"""Native Ollama chat API: ``POST {base_url}/api/chat`` (SPEC §4).

Images go in the user message's ``images`` list as plain base64 (no data-URL prefix); the
JSON schema goes in ``format`` (Ollama ≥ 0.5 enforces it; older servers take ``"json"``, used
when the request has no schema and ``structured`` is not ``none``); sampling in ``options``
(``temperature``, ``seed``, ``num_predict``); ``stream: false``. Token counts come from
``prompt_eval_count``/``eval_count``. Errors map as in :mod:`vlmmpc.vlm.openai_compat`; an
Ollama ``{"error": ...}`` body (model not pulled…) is a :class:`VLMProtocolError`.
"""

from __future__ import annotations

import json

from vlmmpc.vlm.base import VLMConfigError, VLMProtocolError, VLMRequest, VLMResponse, image_b64, image_refusal
from vlmmpc.vlm.openai_compat import Structured, _snippet, post_json


class OllamaClient:
    """``base_url``: the server root, e.g. ``http://localhost:11434`` (no ``/api``).
    ``keep_alive``: how long Ollama keeps the model loaded after a call (its own syntax)."""

    def __init__(self, base_url: str = "http://localhost:11434", model: str = "llava:7b", timeout_s: float = 60.0,
                 structured: Structured = "json_schema", *, supports_images: bool = True,
                 name: str = "ollama", keep_alive: str | None = None, use_env_proxy: bool = True):
        if structured not in ("json_schema", "json_object", "none"):
            raise VLMConfigError(f"structured must be json_schema, json_object or none, got {structured!r}")
        if timeout_s <= 0:
            raise VLMConfigError(f"timeout_s must be > 0, got {timeout_s}")
        self.base_url = base_url.rstrip("/")
        if self.base_url.endswith("/v1"):
            raise VLMConfigError(f"{base_url} is Ollama's OpenAI-compatible path; use the server root "
                                 "with the ollama backend, or the openai_compat backend with /v1")
        self.model, self.name = model, name
        self.timeout_s, self.structured = float(timeout_s), structured
        self.supports_images, self.keep_alive = supports_images, keep_alive
        self.use_env_proxy = use_env_proxy

    @property
    def url(self) -> str:
        return f"{self.base_url}/api/chat"

    def body(self, request: VLMRequest) -> dict:
        user: dict = {"role": "user", "content": request.user}
        if self.supports_images and request.image:
            user["images"] = [image_b64(request.image)]
        body: dict = {"model": self.model,
                      "messages": [{"role": "system", "content": request.system}, user],
                      "stream": False,
                      "options": {"temperature": float(request.temperature), "seed": int(request.seed),
                                  "num_predict": int(request.max_tokens)}}
        if self.structured == "json_schema" and request.json_schema is not None:
            body["format"] = request.json_schema
        elif self.structured != "none":
            body["format"] = "json"
        if self.keep_alive is not None:
            body["keep_alive"] = self.keep_alive
        return body

    def complete(self, request: VLMRequest) -> VLMResponse:
        try:
            data, latency = post_json(self.url, self.body(request), timeout_s=float(request.timeout_s or self.timeout_s),
                                      use_env_proxy=self.use_env_proxy)
        except VLMProtocolError as exc:  # Ollama: HTTP 400 "this model does not support image input"
            refused = image_refusal(exc, request, self.url, self.model) if self.supports_images else None
            if refused is not None:
                raise refused from exc
            raise
        if not isinstance(data, dict):
            raise VLMProtocolError(f"answer from {self.url} is not a JSON object: {_snippet(json.dumps(data))}", 200)
        if "error" in data:
            err = VLMProtocolError(f"Ollama error from {self.url}: {_snippet(str(data['error']))}", 200)
            raise (image_refusal(err, request, self.url, self.model) if self.supports_images else None) or err
        msg = data.get("message")
        if not isinstance(msg, dict) or "content" not in msg:
            raise VLMProtocolError(f"answer from {self.url} has no message.content: {_snippet(json.dumps(data))}", 200)
        return VLMResponse(text=msg.get("content") or "", latency_s=latency,
                           prompt_tokens=data.get("prompt_eval_count"), completion_tokens=data.get("eval_count"),
                           model=str(data.get("model") or self.model),
                           image_sent=bool(self.supports_images and request.image),
                           finish_reason=data.get("done_reason"))

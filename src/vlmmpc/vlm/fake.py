"""A scripted client for tests: no model, no network, deterministic answers and latencies."""

from __future__ import annotations

from typing import Callable, Sequence, Union

from vlmmpc.vlm.base import VLMError, VLMRequest, VLMResponse

Scripted = Union[str, BaseException, Callable[[VLMRequest], str]]


class ScriptExhausted(AssertionError):
    """More calls than scripted answers (a test bug, so not a :class:`VLMError`)."""


class ScriptedClient:
    """Returns ``answers`` in order, one per ``complete`` call. An entry is a text, an
    exception to raise (a :class:`VLMError` gets ``latency_s`` set to the scripted latency
    when it has none, so a scripted timeout can keep the upper layer busy), or a callable
    ``request -> text``. ``latency_s``: the reported latency, one value or one per call.
    ``cycle``: start again at the first answer when exhausted, else :class:`ScriptExhausted`.
    ``requests`` records every request received."""

    def __init__(self, answers: Sequence[Scripted], latency_s: float | Sequence[float] = 0.5, *,
                 name: str = "scripted", model: str = "scripted-model", supports_images: bool = True,
                 prompt_tokens: int | None = 100, completion_tokens: int | None = 20, cycle: bool = False):
        self.answers = list(answers)
        self.latency_s = latency_s
        self.name, self.model, self.supports_images = name, model, supports_images
        self.prompt_tokens, self.completion_tokens = prompt_tokens, completion_tokens
        self.cycle = cycle
        self.requests: list[VLMRequest] = []

    def _latency(self, i: int) -> float:
        if isinstance(self.latency_s, (int, float)):
            return float(self.latency_s)
        lat = list(self.latency_s)
        return float(lat[min(i, len(lat) - 1)])

    def complete(self, request: VLMRequest) -> VLMResponse:
        i = len(self.requests)
        self.requests.append(request)
        if i >= len(self.answers):
            if not self.cycle or not self.answers:
                raise ScriptExhausted(f"ScriptedClient: call {i + 1} but only {len(self.answers)} answers scripted")
            entry = self.answers[i % len(self.answers)]
        else:
            entry = self.answers[i]
        lat = self._latency(i)
        if isinstance(entry, BaseException):
            if isinstance(entry, VLMError) and entry.latency_s is None:
                entry.latency_s = lat
            raise entry
        text = entry(request) if callable(entry) else str(entry)
        return VLMResponse(text=text, latency_s=lat, prompt_tokens=self.prompt_tokens,
                           completion_tokens=self.completion_tokens, model=self.model,
                           image_sent=bool(self.supports_images and request.image))

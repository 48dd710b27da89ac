"""HTTP backends against a real local server (stdlib http.server on 127.0.0.1, OS-chosen port).

The server (tests/_http_fake.py) implements ``/v1/chat/completions`` (OpenAI format) and
``/api/chat`` (Ollama); ``server.httpd.mode`` switches it between a good answer, a slow one, HTTP
500/503, invalid JSON and an Ollama error body. Every wait is bounded.
"""

from __future__ import annotations

import base64
import socket
import time

import pytest
from _http_fake import GOOD, FakeServer

from vlmmpc.vlm import (THETA_SCHEMA, OllamaClient, OpenAICompatClient, VLMConfigError, VLMProtocolError,
                        VLMRequest, VLMTimeout, VLMUnavailable, ask_theta)

IMG = b"\xff\xd8\xff\xe0 not really a jpeg \x00\x01\x02"
_Server = FakeServer


@pytest.fixture()
def server():
    s = _Server()
    yield s
    s.stop()


@pytest.fixture()
def image(tmp_path):
    p = tmp_path / "frame.jpg"
    p.write_bytes(IMG)
    return str(p)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _req(image=None, **kw):
    return VLMRequest(system="You are a planner.", user="Choose theta.", image=image, json_schema=THETA_SCHEMA,
                      temperature=0.0, seed=42, max_tokens=256, **kw)


# ---------------------------------------------------------------------------------------------
# OpenAI-compatible
# ---------------------------------------------------------------------------------------------


def test_openai_success_sends_image_sampling_and_schema(server, image, monkeypatch):
    monkeypatch.setenv("http_proxy", "http://127.0.0.1:9")  # loopback must bypass any proxy
    monkeypatch.setenv("VLMMPC_TEST_KEY", "sk-test-123")
    c = OpenAICompatClient(server.url + "/v1", "qwen2-vl", api_key_env="VLMMPC_TEST_KEY", timeout_s=5)
    r = c.complete(_req(image))
    assert r.text == GOOD and r.prompt_tokens == 321 and r.completion_tokens == 45
    assert r.model == "qwen2-vl-served" and r.image_sent and r.finish_reason == "stop" and 0 < r.latency_s < 5
    got = server.httpd.requests[0]
    assert got["path"] == "/v1/chat/completions"
    assert got["headers"]["Authorization"] == "Bearer sk-test-123"
    body = got["body"]
    assert body["model"] == "qwen2-vl" and body["temperature"] == 0 and body["seed"] == 42
    assert body["max_tokens"] == 256 and body["stream"] is False
    assert body["messages"][0] == {"role": "system", "content": "You are a planner."}
    content = body["messages"][1]["content"]
    assert content[0] == {"type": "text", "text": "Choose theta."}
    assert content[1]["image_url"]["url"] == "data:image/jpeg;base64," + base64.b64encode(IMG).decode()
    rf = body["response_format"]
    assert rf["type"] == "json_schema" and rf["json_schema"]["schema"] == THETA_SCHEMA
    # through ask_theta the answer parses
    assert ask_theta(c, _req(image)).theta.N == 12


def test_openai_text_only_and_json_object_modes(server, image):
    c = OpenAICompatClient(server.url + "/v1/", "m", structured="json_object", supports_images=False)
    r = c.complete(_req(image))
    body = server.httpd.requests[-1]["body"]
    assert not r.image_sent and body["messages"][1]["content"] == "Choose theta."
    assert body["response_format"] == {"type": "json_object"}
    OpenAICompatClient(server.url + "/v1", "m", structured="none").complete(_req())
    assert "response_format" not in server.httpd.requests[-1]["body"]
    assert "Authorization" not in server.httpd.requests[-1]["headers"]


def test_json_schema_refused_like_llama_cpp_python_is_resent_as_json_object(server):
    """llama-cpp-python's server knows only ``text``/``json_object`` (+ ``schema``): HTTP 500 on
    ``json_schema``. The client resends once in that form and keeps it; other errors are not
    retried, and OpenAI/vLLM keep getting ``json_schema``."""
    server.httpd.mode = "reject_json_schema"
    c = OpenAICompatClient(server.url + "/v1", "m", timeout_s=5)
    r = c.complete(_req())
    assert r.text == GOOD and 0 < r.latency_s < 5 and c.schema_format == "json_object_schema"
    rfs = [q["body"]["response_format"] for q in server.httpd.requests]
    assert rfs[0]["type"] == "json_schema" and rfs[1] == {"type": "json_object", "schema": THETA_SCHEMA}
    c.complete(_req())  # learnt: one request
    assert len(server.httpd.requests) == 3 and server.httpd.requests[2]["body"]["response_format"] == rfs[1]
    # a server that accepts json_schema never sees the other form
    server.httpd.mode = "ok"
    c2 = OpenAICompatClient(server.url + "/v1", "m", timeout_s=5)
    c2.complete(_req())
    assert server.httpd.requests[-1]["body"]["response_format"]["type"] == "json_schema"
    assert c2.schema_format == "json_schema"
    # an unrelated HTTP 500 is not resent
    server.httpd.mode = "500"
    n = len(server.httpd.requests)
    with pytest.raises(VLMProtocolError, match="kaboom"):
        OpenAICompatClient(server.url + "/v1", "m", timeout_s=5).complete(_req())
    assert len(server.httpd.requests) == n + 1


def test_missing_api_key_variable_is_named(monkeypatch):
    monkeypatch.delenv("VLMMPC_NO_SUCH_KEY", raising=False)
    with pytest.raises(VLMConfigError, match="VLMMPC_NO_SUCH_KEY"):
        OpenAICompatClient("http://127.0.0.1:1/v1", "gpt-4o", api_key_env="VLMMPC_NO_SUCH_KEY")


def test_server_down_is_unavailable_quickly():
    c = OpenAICompatClient(f"http://127.0.0.1:{_free_port()}/v1", "m", timeout_s=5)
    t0 = time.perf_counter()
    with pytest.raises(VLMUnavailable):
        c.complete(_req())
    assert time.perf_counter() - t0 < 2.0
    ans = ask_theta(c, _req())  # no crash, recorded
    assert ans.theta is None and "VLMUnavailable" in ans.error and ans.attempts == 1


def test_slow_server_times_out_within_timeout_plus_one(server):
    server.httpd.mode, server.httpd.sleep_s = "sleep", 5.0
    c = OpenAICompatClient(server.url + "/v1", "m", timeout_s=0.5)
    t0 = time.perf_counter()
    with pytest.raises(VLMTimeout) as ei:
        c.complete(_req())
    dt = time.perf_counter() - t0
    assert 0.4 < dt < 1.5 and ei.value.latency_s == pytest.approx(dt, abs=0.2)
    # the request's own timeout wins over the client default
    t0 = time.perf_counter()
    with pytest.raises(VLMTimeout):
        OpenAICompatClient(server.url + "/v1", "m", timeout_s=30).complete(_req(timeout_s=0.3))
    assert time.perf_counter() - t0 < 1.3


@pytest.mark.parametrize("mode, exc, match", [
    ("500", VLMProtocolError, "HTTP 500.*internal kaboom"),
    ("503", VLMUnavailable, "HTTP 503.*Loading model"),
    ("badjson", VLMProtocolError, "not JSON.*not json"),
    ("nochoices", VLMProtocolError, "no choices"),
])
def test_bad_answers_map_to_errors(server, mode, exc, match):
    server.httpd.mode = mode
    with pytest.raises(exc, match=match) as ei:
        OpenAICompatClient(server.url + "/v1", "m", timeout_s=5).complete(_req())
    if mode == "500":
        assert ei.value.status == 500


def test_a_rate_limit_is_waited_out_inside_the_timeout(server, monkeypatch):
    """An HTTP 429 (GPT-4o's rate limit) was a transport error at once: the slot's answer was
    lost and θ kept. It is asked again after Retry-After (or 1, 2, 4 … s) while that fits in the
    timeout, the waits counted in the latency; past it, an error saying how long it waited."""
    from vlmmpc.vlm import openai_compat

    monkeypatch.setattr(openai_compat, "RATE_LIMIT_BACKOFF_S", 0.05)
    server.httpd.mode, server.httpd.n429, server.httpd.retry_after = "429", 2, "0.2"
    c = OpenAICompatClient(server.url + "/v1", "m", timeout_s=5)
    resp = c.complete(_req())
    assert resp.text == GOOD and len(server.httpd.requests) == 3 and resp.latency_s >= 0.4
    # no Retry-After: the backoff doubles (0.05, 0.1 s)
    server.httpd.n429, server.httpd.retry_after = 2, None
    t0 = time.perf_counter()
    assert c.complete(_req()).text == GOOD and 0.15 <= time.perf_counter() - t0 < 2.0
    # a Retry-After past the timeout: no wait, a 429 error that says so
    server.httpd.n429, server.httpd.retry_after = 1, "30"
    t0 = time.perf_counter()
    with pytest.raises(VLMProtocolError, match=r"rate limited: 1 answer\(s\) HTTP 429.*30\.0 s, Retry-After.*5 s timeout") as ei:
        c.complete(_req())
    assert ei.value.status == 429 and time.perf_counter() - t0 < 1.0 and ei.value.latency_s is not None
    # the resend as json_object after a server's refusal of json_schema waits out a rate limit too
    # (it was a transport error at once: only the first request was rate-limit aware)
    server.httpd.mode, server.httpd.n429, server.httpd.retry_after = "reject_json_schema_then_429", 1, "0.2"
    c2 = OpenAICompatClient(server.url + "/v1", "m", timeout_s=5)
    server.httpd.requests.clear()
    resp = c2.complete(_req())
    kinds = [(r["body"].get("response_format") or {}).get("type") for r in server.httpd.requests]
    assert resp.text == GOOD and kinds == ["json_schema", "json_object", "json_object"] and resp.latency_s >= 0.2
    assert c2.schema_format == "json_object_schema"
    # an HTTP date works as Retry-After too
    from email.utils import formatdate

    assert openai_compat.retry_after_s(formatdate(time.time() + 10, usegmt=True)) == pytest.approx(10, abs=1.5)
    assert openai_compat.retry_after_s("soon") is None and openai_compat.retry_after_s(None) is None


def test_wrong_path_is_a_protocol_error_with_status(server):
    with pytest.raises(VLMProtocolError, match="HTTP 404") as ei:
        OpenAICompatClient(server.url, "m", timeout_s=5).complete(_req())  # forgot /v1
    assert ei.value.status == 404


def test_server_killed_between_calls(server):
    c = OpenAICompatClient(server.url + "/v1", "m", timeout_s=2)
    assert c.complete(_req()).text == GOOD
    server.stop()
    t0 = time.perf_counter()
    with pytest.raises(VLMUnavailable):
        c.complete(_req())
    assert time.perf_counter() - t0 < 3.0


def test_missing_image_file_is_a_config_error(server, tmp_path):
    with pytest.raises(VLMConfigError, match="nope.jpg"):
        OpenAICompatClient(server.url + "/v1", "m").complete(_req(str(tmp_path / "nope.jpg")))


# ---------------------------------------------------------------------------------------------
# Ollama native
# ---------------------------------------------------------------------------------------------


def test_ollama_success_sends_plain_base64_schema_and_options(server, image):
    c = OllamaClient(server.url, "llava:7b", timeout_s=5)
    r = c.complete(_req(image))
    assert r.text == GOOD and r.prompt_tokens == 77 and r.completion_tokens == 11 and r.image_sent
    got = server.httpd.requests[0]
    assert got["path"] == "/api/chat"
    body = got["body"]
    assert body["stream"] is False and body["format"] == THETA_SCHEMA
    assert body["options"]["temperature"] == 0 and body["options"]["seed"] == 42
    assert body["options"]["num_predict"] == 256
    user = body["messages"][1]
    assert user["content"] == "Choose theta." and user["images"] == [base64.b64encode(IMG).decode()]
    assert not user["images"][0].startswith("data:")


def test_ollama_errors(server):
    server.httpd.mode = "ollama_error"
    with pytest.raises(VLMProtocolError, match="not found"):
        OllamaClient(server.url, "llava", timeout_s=5).complete(_req())
    server.httpd.mode = "500"
    with pytest.raises(VLMProtocolError, match="HTTP 500"):
        OllamaClient(server.url, "llava", timeout_s=5).complete(_req())
    with pytest.raises(VLMConfigError, match="/v1"):
        OllamaClient(server.url + "/v1", "llava")
    server.httpd.mode, server.httpd.sleep_s = "sleep", 5.0
    t0 = time.perf_counter()
    with pytest.raises(VLMTimeout):
        OllamaClient(server.url, "llava", timeout_s=0.4).complete(_req())
    assert time.perf_counter() - t0 < 1.4
    server.stop()
    with pytest.raises(VLMUnavailable):
        OllamaClient(server.url, "llava", timeout_s=2).complete(_req())

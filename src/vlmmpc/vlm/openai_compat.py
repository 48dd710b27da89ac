"""OpenAI-compatible chat completions over plain ``urllib`` (SPEC §4).

One client covers GPT-4o/4o-mini, vLLM, SGLang, the llama.cpp server and Ollama's ``/v1``:
``POST {base_url}/chat/completions`` with the system and user messages, the image as a base64
data URL in the user content array, ``temperature``, ``seed``, ``max_tokens`` and — when
``structured`` asks for it — ``response_format`` (``json_schema`` with ``strict: false``, so
servers that cannot enforce every keyword still accept it, or ``json_object``). The answer is
validated by :mod:`vlmmpc.vlm.base` whatever the server promised.

llama-cpp-python's server (``python -m llama_cpp.server``) rejects ``type: json_schema`` (it
knows only ``text`` and ``json_object``, with the schema under ``response_format.schema``):
when a server answers a ``json_schema`` request with an error that names ``json_schema``, the
client resends it once as ``{"type": "json_object", "schema": ...}`` within the same timeout
and, if that is accepted, keeps using that form (``schema_format``).

Rate limits: an HTTP 429 (GPT-4o's tokens-per-minute limit, a busy vLLM queue) is asked again
after the server's ``Retry-After`` (seconds or an HTTP date; else 1, 2, 4 … s), as long as the
wait stays inside the request's timeout (the json_object resend above included); the waits
count in the call's latency (what the caller waited). Past the timeout it is a :class:`VLMProtocolError` (status 429) saying how often and how
long it waited.

Errors: connection refused/reset, DNS failure, HTTP 502/503/504 → :class:`VLMUnavailable`;
no answer within the timeout → :class:`VLMTimeout`; any other non-200 status, a body that is
not JSON or lacks ``choices`` → :class:`VLMProtocolError` with the status and a snippet.
Requests to a loopback host bypass any ``http_proxy`` variable.
"""

from __future__ import annotations

import http.client
import ipaddress
import json
import os
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from email.utils import parsedate_to_datetime
from typing import Literal

from vlmmpc.vlm.base import (VLMConfigError, VLMError, VLMProtocolError, VLMRequest, VLMResponse, VLMTimeout,
                             VLMUnavailable, image_b64, image_mime, image_refusal)

Structured = Literal["json_schema", "json_object", "none"]
MAX_RESPONSE_BYTES = 16 * 1024 * 1024
_SNIPPET = 300
#: s, the first wait after an HTTP 429 without a Retry-After (doubled at each further one)
RATE_LIMIT_BACKOFF_S = 1.0


def retry_after_s(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delta-seconds or an HTTP date); None when
    absent or unreadable."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = parsedate_to_datetime(value).timestamp()
    except (TypeError, ValueError, IndexError, OverflowError):
        return None
    return max(0.0, when - (time.time() if now is None else now))


def _is_loopback(url: str) -> bool:
    host = urllib.parse.urlsplit(url).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _snippet(raw: bytes | str) -> str:
    s = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw
    s = " ".join(s.split())
    return s[:_SNIPPET] + ("…" if len(s) > _SNIPPET else "")


def _timeout_error(url: str, timeout: float, t0: float) -> VLMTimeout:
    err = VLMTimeout(f"no answer from {url} within {timeout:g} s")
    err.latency_s = time.perf_counter() - t0
    return err


def post_json(url: str, body: dict, *, timeout_s: float, headers: dict[str, str] | None = None,
              use_env_proxy: bool = True) -> tuple[dict, float]:
    """POST ``body`` as JSON; return ``(decoded JSON answer, wall seconds)``. ``timeout_s``
    bounds connecting and each read, and the whole body read is checked against a deadline
    of ``timeout_s`` (so a server that trickles bytes cannot hold the call much longer)."""
    data = json.dumps(body).encode("utf-8")
    hdrs = {"Content-Type": "application/json", "Accept": "application/json", **(headers or {})}
    req = urllib.request.Request(url, data=data, headers=hdrs, method="POST")
    handlers = [] if (use_env_proxy and not _is_loopback(url)) else [urllib.request.ProxyHandler({})]
    opener = urllib.request.build_opener(*handlers)
    t0 = time.perf_counter()
    deadline = t0 + timeout_s

    def fail(exc_type, msg, status=None):
        err = exc_type(msg, status) if exc_type is VLMProtocolError else exc_type(msg)
        err.latency_s = time.perf_counter() - t0
        return err

    try:
        resp = opener.open(req, timeout=timeout_s)
    except urllib.error.HTTPError as exc:  # before URLError: it is a subclass
        try:
            raw = exc.read(4096)
        except Exception:  # noqa: BLE001 - the body is only for the message
            raw = b""
        finally:
            exc.close()
        msg = f"HTTP {exc.code} from {url}: {_snippet(raw) or exc.reason}"
        if exc.code in (502, 503, 504):
            raise fail(VLMUnavailable, msg) from exc
        if exc.code in (401, 403):
            msg += " (check the API key)"
        err = fail(VLMProtocolError, msg, exc.code)
        if exc.code == 429:
            err.retry_after_s = retry_after_s(exc.headers.get("Retry-After") if exc.headers else None)
        raise err from exc
    except urllib.error.URLError as exc:
        reason = exc.reason
        if isinstance(reason, (socket.timeout, TimeoutError)):
            raise _timeout_error(url, timeout_s, t0) from exc
        raise fail(VLMUnavailable, f"cannot reach {url}: {reason}") from exc
    except (socket.timeout, TimeoutError) as exc:
        raise _timeout_error(url, timeout_s, t0) from exc
    except (ConnectionError, http.client.RemoteDisconnected) as exc:
        raise fail(VLMUnavailable, f"connection to {url} failed: {exc!r}") from exc
    except http.client.HTTPException as exc:
        raise fail(VLMProtocolError, f"bad HTTP answer from {url}: {exc!r}") from exc
    except OSError as exc:
        raise fail(VLMUnavailable, f"cannot reach {url}: {exc}") from exc
    try:
        with resp:
            status = resp.status
            chunks, size = [], 0
            while True:
                if time.perf_counter() > deadline:
                    raise _timeout_error(url, timeout_s, t0)
                chunk = resp.read(65536)
                if not chunk:
                    break
                chunks.append(chunk)
                size += len(chunk)
                if size > MAX_RESPONSE_BYTES:
                    raise fail(VLMProtocolError, f"answer from {url} exceeds {MAX_RESPONSE_BYTES} bytes", status)
    except (socket.timeout, TimeoutError) as exc:
        raise _timeout_error(url, timeout_s, t0) from exc
    except (ConnectionError, http.client.IncompleteRead) as exc:
        raise fail(VLMUnavailable, f"connection to {url} broke while reading: {exc!r}") from exc
    latency = time.perf_counter() - t0
    raw = b"".join(chunks)
    if status != 200:
        raise fail(VLMProtocolError, f"HTTP {status} from {url}: {_snippet(raw)}", status)
    try:
        return json.loads(raw.decode("utf-8")), latency
    except (UnicodeDecodeError, ValueError) as exc:
        raise fail(VLMProtocolError, f"answer from {url} is not JSON: {_snippet(raw)}", status) from exc


def api_key_from_env(var: str | None) -> str | None:
    """The API key in environment variable ``var`` (None: no key). A named but unset or
    empty variable is a :class:`VLMConfigError` naming it."""
    if var is None:
        return None
    key = os.environ.get(var, "")
    if not key:
        raise VLMConfigError(f"the API key variable {var} is not set (the VLM config names "
                             f"api_key_env: {var}); export it or remove api_key_env")
    return key


class OpenAICompatClient:
    """``POST {base_url}/chat/completions``. ``base_url`` includes the version path, e.g.
    ``http://127.0.0.1:8080/v1`` (llama.cpp server, vLLM, SGLang), ``http://localhost:11434/v1``
    (Ollama) or ``https://api.openai.com/v1``. ``api_key_env``: the environment variable holding
    the key (read once, at construction). ``timeout_s``: default per request.
    ``supports_images``: False for a text-only model (the image is then not sent)."""

    def __init__(self, base_url: str, model: str, api_key_env: str | None = None, timeout_s: float = 60.0,
                 structured: Structured = "json_schema", *, supports_images: bool = True,
                 name: str = "openai_compat", use_env_proxy: bool = True, extra_body: dict | None = None):
        if structured not in ("json_schema", "json_object", "none"):
            raise VLMConfigError(f"structured must be json_schema, json_object or none, got {structured!r}")
        if timeout_s <= 0:
            raise VLMConfigError(f"timeout_s must be > 0, got {timeout_s}")
        self.base_url = base_url.rstrip("/")
        self.model, self.name = model, name
        self.timeout_s, self.structured = float(timeout_s), structured
        self.supports_images = supports_images
        self.use_env_proxy = use_env_proxy
        self.extra_body = dict(extra_body or {})
        self._key = api_key_from_env(api_key_env)
        #: how a request's JSON schema is sent: ``json_schema`` (OpenAI, vLLM, llama.cpp's
        #: llama-server) or ``json_object_schema`` (llama-cpp-python's server), learnt on the
        #: first rejection (see the module docstring)
        self.schema_format: Literal["json_schema", "json_object_schema"] = "json_schema"

    @property
    def url(self) -> str:
        return f"{self.base_url}/chat/completions"

    @property
    def cache_identity(self) -> str:
        """What besides the URL, model and request decides an answer (part of the response cache
        key): the response format asked for and any extra request fields (``top_p``...). Without
        them a run with ``vlm.structured: json_object`` replayed the json_schema answers. The
        fallback to the schema inside a json_object (:attr:`schema_format`) is the server's
        capability, not another request, and is not part of it."""
        if self.structured == "json_schema" and not self.extra_body:
            return ""  # the keys of earlier runs stay valid for the default request
        extra = json.dumps(self.extra_body, sort_keys=True, default=str) if self.extra_body else ""
        return f"structured={self.structured}" + (f";extra={extra}" if extra else "")

    def body(self, request: VLMRequest, schema_format: str | None = None) -> dict:
        """The JSON body sent for ``request`` (exposed for tests and debugging).
        ``schema_format``: overrides :attr:`schema_format`."""
        schema_format = schema_format or self.schema_format
        send_image = bool(self.supports_images and request.image)
        if send_image:
            url = f"data:{image_mime(request.image)};base64,{image_b64(request.image)}"
            content: str | list = [{"type": "text", "text": request.user},
                                   {"type": "image_url", "image_url": {"url": url}}]
        else:
            content = request.user
        body = {"model": self.model,
                "messages": [{"role": "system", "content": request.system},
                             {"role": "user", "content": content}],
                "temperature": float(request.temperature), "seed": int(request.seed),
                "max_tokens": int(request.max_tokens), "stream": False}
        if self.structured == "json_schema" and request.json_schema is not None:
            if schema_format == "json_object_schema":
                body["response_format"] = {"type": "json_object", "schema": request.json_schema}
            else:
                body["response_format"] = {"type": "json_schema",
                                           "json_schema": {"name": "answer", "schema": request.json_schema,
                                                           "strict": False}}
        elif self.structured == "json_object" or (self.structured == "json_schema" and request.json_schema is None):
            body["response_format"] = {"type": "json_object"}
        body.update(self.extra_body)
        return body

    def _rejects_json_schema(self, request: VLMRequest, exc: VLMProtocolError) -> bool:
        """The server refused ``response_format.type = json_schema`` (llama-cpp-python: HTTP
        500 with a validation error naming it; others: 400/422)."""
        return (self.structured == "json_schema" and request.json_schema is not None
                and self.schema_format == "json_schema" and exc.status in (400, 422, 500)
                and "json_schema" in str(exc).split(" from ", 1)[-1])

    def _post_waiting_out_rate_limits(self, body: dict, timeout: float, headers: dict, t0: float):
        """:func:`post_json`, asked again after an HTTP 429 while the wait fits in ``timeout``
        (the module docstring); the latency returned is from ``t0``, the waits included."""
        waits: list[float] = []
        while True:
            left = timeout - (time.perf_counter() - t0)
            try:
                data, _ = post_json(self.url, body, timeout_s=max(left, 1e-3), headers=headers,
                                    use_env_proxy=self.use_env_proxy)
                return data, time.perf_counter() - t0
            except VLMError as exc:
                exc.latency_s = time.perf_counter() - t0
                if not (isinstance(exc, VLMProtocolError) and exc.status == 429):
                    raise
                asked = getattr(exc, "retry_after_s", None)
                wait = asked if asked is not None else RATE_LIMIT_BACKOFF_S * 2 ** len(waits)
                if time.perf_counter() - t0 + wait >= timeout:
                    final = VLMProtocolError(
                        f"{exc} — rate limited: {len(waits) + 1} answer(s) HTTP 429 over {exc.latency_s:.1f} s"
                        f"{f' (waited {sum(waits):.1f} s)' if waits else ''}, and the next wait "
                        f"({wait:.1f} s{', Retry-After' if asked is not None else ''}) would pass the {timeout:g} s "
                        f"timeout; raise vlm.timeout_s, lower executor.concurrency or the server's load", 429)
                    final.latency_s = exc.latency_s
                    raise final from exc
                waits.append(wait)
                time.sleep(wait)

    def complete(self, request: VLMRequest) -> VLMResponse:
        body = self.body(request)
        headers = {"Authorization": f"Bearer {self._key}"} if self._key else {}
        timeout = float(request.timeout_s or self.timeout_s)
        t0 = time.perf_counter()
        try:
            data, latency = self._post_waiting_out_rate_limits(body, timeout, headers, t0)
        except VLMProtocolError as exc:
            if not self._rejects_json_schema(request, exc):
                refused = image_refusal(exc, request, self.url, self.model) if self.supports_images else None
                if refused is not None:
                    raise refused from exc
                raise
            # resend as json_object + schema within what is left of the same timeout
            left = timeout - (time.perf_counter() - t0)
            if left <= 0:
                raise _timeout_error(self.url, timeout, t0) from exc
            try:  # a rate limit on the resend is waited out like one on the first request
                data, latency = self._post_waiting_out_rate_limits(self.body(request, "json_object_schema"),
                                                                   timeout, headers, t0)
            except VLMTimeout as exc2:
                raise _timeout_error(self.url, timeout, t0) from exc2
            self.schema_format = "json_object_schema"
        try:
            choice = data["choices"][0]
            msg = choice.get("message") or {}
            text = msg.get("content")
        except (KeyError, IndexError, TypeError, AttributeError) as exc:
            raise VLMProtocolError(f"answer from {self.url} has no choices[0].message: "
                                   f"{_snippet(json.dumps(data))}", 200) from exc
        if isinstance(text, list):  # content parts
            text = "".join(p.get("text", "") for p in text if isinstance(p, dict))
        usage = data.get("usage") or {}
        return VLMResponse(text=text or "", latency_s=latency, prompt_tokens=usage.get("prompt_tokens"),
                           completion_tokens=usage.get("completion_tokens"),
                           model=str(data.get("model") or self.model),
                           image_sent=bool(self.supports_images and request.image),
                           finish_reason=choice.get("finish_reason"))

"""A scripted OpenAI/Ollama-compatible HTTP server on 127.0.0.1 for the HTTP-backend tests
(tests/test_vlm_http.py, tests/test_vlm_server.py). Stdlib only; every wait is bounded.

``server.httpd.mode`` switches it between a good answer (``ok``), a slow one (``sleep``, up to
``sleep_s``), HTTP 500/503, invalid JSON (``badjson``), an envelope without choices
(``nochoices``), an Ollama error body (``ollama_error``) and llama-cpp-python's refusal of
``response_format.type = json_schema`` (``reject_json_schema``: HTTP 500 with its validation
message; ``json_object`` with or without ``schema`` is answered) and a rate limit (``429``: the
first ``httpd.n429`` requests get HTTP 429, with ``Retry-After: httpd.retry_after`` when set;
``reject_json_schema_then_429``: the refusal, then the 429s on the resend; ``text_only``: llama.cpp's
server without a projector, HTTP 500 to a message with an image). The message content is
``httpd.answers.pop(0)`` while that list is not empty, else ``httpd.answer``.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

GOOD = '{"N": 12, "Q": 1, "R": 2.5, "Q_h": 1.5, "v_d": 8.0, "h_d": 2.0}'

#: what llama-cpp-python 0.3.x's server answers to ``response_format: {"type": "json_schema", ...}``
LLAMA_CPP_PY_REJECTION = (
    '{"error":{"message":"1 validation error:\\n  {\'type\': \'literal_error\', \'loc\': (\'body\', '
    '\'response_format\', \'type\'), \'msg\': \\"Input should be \'text\' or \'json_object\'\\", '
    '\'input\': \'json_schema\', \'ctx\': {\'expected\': \\"\'text\' or \'json_object\'\\"}}",'
    '"type":"internal_server_error","param":null,"code":null}}')


class _Handler(BaseHTTPRequestHandler):
    def log_message(self, *args):  # keep pytest output clean
        pass

    def _send(self, code: int, body: bytes, ctype="application/json", headers: dict | None = None):
        self.send_response(code)
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        try:
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client gave up first (a timeout test): expected, not a server error

    def _content(self) -> str:
        srv = self.server
        with srv.lock:
            return srv.answers.pop(0) if srv.answers else srv.answer

    def do_POST(self):  # noqa: N802 - http.server API
        srv = self.server
        n = int(self.headers.get("Content-Length", 0))
        body = json.loads(self.rfile.read(n))
        srv.requests.append({"path": self.path, "body": body, "headers": dict(self.headers)})
        mode = srv.mode
        if mode == "sleep":
            srv.release.wait(srv.sleep_s)  # bounded; released at teardown
        if mode == "reject_json_schema_then_429" and (body.get("response_format") or {}).get("type") == "json_schema":
            return self._send(500, LLAMA_CPP_PY_REJECTION.encode())
        if mode in ("429", "reject_json_schema_then_429"):
            with srv.lock:
                limited = srv.n429 > 0
                srv.n429 -= limited
            if limited:
                return self._send(429, b'{"error": {"message": "Rate limit reached for requests", "type": "requests"}}',
                                  headers={"Retry-After": srv.retry_after} if srv.retry_after is not None else None)
        if mode == "text_only" and any(isinstance(m.get("content"), list) and any(
                isinstance(part, dict) and part.get("type") == "image_url" for part in m["content"])
                for m in body.get("messages", [])):  # llama.cpp's server without a projector
            return self._send(500, b'{"error": {"code": 500, "message": "image input is not supported - hint: if '
                                   b'this is unexpected, you may need to provide the mmproj", "type": "server_error"}}')
        if mode == "500":
            return self._send(500, b'{"error": "internal kaboom"}')
        if mode == "503":
            return self._send(503, b'{"error": "Loading model"}')
        if mode == "badjson":
            return self._send(200, b"<html>not json</html>", "text/html")
        if mode == "reject_json_schema" and (body.get("response_format") or {}).get("type") == "json_schema":
            return self._send(500, LLAMA_CPP_PY_REJECTION.encode())
        if self.path == "/v1/chat/completions":
            out = {"id": "x", "model": body["model"] + "-served",
                   "choices": [{"index": 0, "finish_reason": "stop",
                                "message": {"role": "assistant", "content": self._content()}}],
                   "usage": {"prompt_tokens": 321, "completion_tokens": 45, "total_tokens": 366}}
            if mode == "nochoices":
                out = {"object": "error"}
            return self._send(200, json.dumps(out).encode())
        if self.path == "/api/chat":
            if mode == "ollama_error":
                return self._send(200, b'{"error": "model \\"llava\\" not found, try pulling it first"}')
            out = {"model": body["model"], "message": {"role": "assistant", "content": self._content()},
                   "done": True, "done_reason": "stop", "prompt_eval_count": 77, "eval_count": 11}
            return self._send(200, json.dumps(out).encode())
        return self._send(404, b'{"error": "no such path"}')


class FakeServer:
    """The scripted server on an OS-chosen port, served from a daemon thread; :meth:`stop`
    closes it (later requests are refused)."""

    def __init__(self):
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
        self.httpd.daemon_threads = True
        self.httpd.block_on_close = False
        self.httpd.requests, self.httpd.mode, self.httpd.answer = [], "ok", GOOD
        self.httpd.answers, self.httpd.lock = [], threading.Lock()
        self.httpd.release, self.httpd.sleep_s = threading.Event(), 5.0
        self.httpd.n429, self.httpd.retry_after = 0, None  # mode "429": that many HTTP 429 first
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()
        self.alive = True

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self):
        if self.alive:
            self.httpd.release.set()
            self.httpd.shutdown()
            self.httpd.server_close()
            self.thread.join(timeout=5)
            self.alive = False

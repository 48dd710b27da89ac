"""SQLite response cache (SPEC §4): re-runs of an experiment replay the recorded answers.

The key is the sha256 of everything that determines an answer: backend, model, system and
user text, the sha256 of the image *bytes* (only when the client sends images; ``""``
otherwise), the sampling parameters (temperature, seed, max_tokens) and the JSON schema. The
timeout is not part of the key. A hit returns the stored text with its *recorded* latency and
``cached=True``, so a replayed closed loop is deterministic (answers take effect at the same
simulated times); a hit whose recorded latency is over the request's timeout is replayed as
the timeout the model would have given under it (:class:`VLMTimeout`, the latency the timeout),
not as a valid answer. Transport errors are never cached; invalid answers are (they are what the
model said).

Concurrency: one sqlite3 connection per process (re-opened after a fork), WAL journal, a
busy timeout, and bounded retries on ``database is locked``, so several worker processes can
share one file.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
from dataclasses import replace
from pathlib import Path

from vlmmpc.vlm.base import VLMClient, VLMRequest, VLMResponse, VLMTimeout, file_sha256

SCHEMA_VERSION = 1
#: a hit recorded over the request's timeout by more than this fraction (+ 50 ms) is a timeout
CACHE_TIMEOUT_MARGIN = 0.01

_DDL = """
CREATE TABLE IF NOT EXISTS responses (
    key TEXT PRIMARY KEY,
    backend TEXT NOT NULL,
    model TEXT NOT NULL,
    text TEXT NOT NULL,
    latency_s REAL NOT NULL,
    prompt_tokens INTEGER,
    completion_tokens INTEGER,
    image_sent INTEGER NOT NULL,
    finish_reason TEXT,
    created REAL NOT NULL
)"""


def request_key(backend: str, model: str, request: VLMRequest, *, send_image: bool = True,
                server: str = "") -> str:
    """sha256 over the canonical JSON of the answer-determining fields of ``request``.
    ``server``: where the model is served (a client's ``base_url``): two servers that report the
    same model name do not share answers."""
    material = {
        "v": SCHEMA_VERSION,
        "backend": backend,
        "model": model,
        "system": request.system,
        "user": request.user,
        "image": file_sha256(request.image) if (send_image and request.image) else "",
        "temperature": float(request.temperature),
        "seed": int(request.seed),
        "max_tokens": int(request.max_tokens),
        "schema": request.json_schema,
    }
    if server:
        material["server"] = server.rstrip("/")
    blob = json.dumps(material, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class ResponseCache:
    """A file of recorded responses. ``get(key)`` → :class:`VLMResponse` (``cached=True``) or
    None; ``put(key, backend, model, response)`` stores (an existing key is overwritten)."""

    def __init__(self, path: str | Path, *, lock_retries: int = 20):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.lock_retries = lock_retries
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None
        self._pid = -1
        self._retry(lambda c: c.execute(_DDL))

    # one connection per process; a forked child opens its own
    def _connection(self) -> sqlite3.Connection:
        if self._conn is None or self._pid != os.getpid():
            conn = sqlite3.connect(self.path, timeout=10.0, check_same_thread=False, isolation_level=None)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
            self._conn, self._pid = conn, os.getpid()
        return self._conn

    def _retry(self, fn):
        delay = 0.01
        for i in range(self.lock_retries + 1):
            try:
                with self._lock:
                    return fn(self._connection())
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc).lower() and "busy" not in str(exc).lower():
                    raise
                if i == self.lock_retries:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, 0.5)

    def get(self, key: str) -> VLMResponse | None:
        row = self._retry(lambda c: c.execute(
            "SELECT text, latency_s, prompt_tokens, completion_tokens, model, image_sent, finish_reason "
            "FROM responses WHERE key = ?", (key,)).fetchone())
        if row is None:
            return None
        text, lat, pt, ct, model, img, fin = row
        return VLMResponse(text=text, latency_s=float(lat), prompt_tokens=pt, completion_tokens=ct,
                           model=model, image_sent=bool(img), cached=True, finish_reason=fin)

    def put(self, key: str, backend: str, model: str, response: VLMResponse) -> None:
        args = (key, backend, response.model or model, response.text, float(response.latency_s),
                response.prompt_tokens, response.completion_tokens, int(bool(response.image_sent)),
                response.finish_reason, time.time())
        self._retry(lambda c: c.execute(
            "INSERT OR REPLACE INTO responses (key, backend, model, text, latency_s, prompt_tokens, "
            "completion_tokens, image_sent, finish_reason, created) VALUES (?,?,?,?,?,?,?,?,?,?)", args))

    def __len__(self) -> int:
        return int(self._retry(lambda c: c.execute("SELECT COUNT(*) FROM responses").fetchone()[0]))

    def close(self) -> None:
        with self._lock:
            if self._conn is not None and self._pid == os.getpid():
                self._conn.close()
            self._conn = None

    def __enter__(self) -> "ResponseCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self):  # picklable for process workers: reconnect on the other side
        return {"path": self.path, "lock_retries": self.lock_retries}

    def __setstate__(self, state):
        self.__init__(state["path"], lock_retries=state["lock_retries"])


class CachedClient:
    """Wraps any :class:`VLMClient`: a hit returns the recorded response (recorded latency,
    ``cached=True``) without calling the model; a miss calls it and stores the answer.
    ``hits``/``misses`` count this object's lookups."""

    def __init__(self, client: VLMClient, cache: ResponseCache):
        self.client, self.cache = client, cache
        self.hits = self.misses = 0

    @property
    def name(self) -> str:
        return self.client.name

    @property
    def model(self) -> str:
        return self.client.model

    @property
    def supports_images(self) -> bool:
        return self.client.supports_images

    def reset_state(self) -> None:
        """Reset the wrapped client's per-call state, if it keeps any."""
        reset = getattr(self.client, "reset_state", None)
        if callable(reset):
            reset()

    def key(self, request: VLMRequest) -> str:
        # where the answer comes from: a server's URL, and what else decides the answer (an embedded
        # model's weights and thread count, a server request's response format and extra fields)
        where = ";".join(str(x) for x in (getattr(self.client, "base_url", ""),
                                          getattr(self.client, "cache_identity", "")) if x)
        return request_key(self.name, self.model, request, send_image=self.supports_images, server=str(where))

    def complete(self, request: VLMRequest) -> VLMResponse:
        key = self.key(request)
        hit = self.cache.get(key)
        if hit is not None:
            self.hits += 1
            timeout = request.timeout_s or getattr(self.client, "timeout_s", None)
            # (a live answer can end a few ms past its deadline: those replay as they were recorded)
            if timeout is not None and hit.latency_s > float(timeout) * (1 + CACHE_TIMEOUT_MARGIN) + 0.05:
                # recorded under a longer timeout: under this one the model would not have answered
                # in time, so neither does its replay (a warm cache must not change the results)
                err = VLMTimeout(f"the cached answer took {hit.latency_s:.1f} s, over the {float(timeout):g} s "
                                 f"timeout (vlm.timeout_s): replayed as a timeout, as the model would have given")
                err.latency_s = float(timeout)
                raise err
            return hit
        self.misses += 1
        resp = self.client.complete(request)
        self.cache.put(key, self.name, self.model, resp)
        return replace(resp, cached=False)

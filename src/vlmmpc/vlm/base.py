"""The VLM client protocol, the answer schema, parsing/validation of θ and the re-ask loop.

Every backend (OpenAI-compatible HTTP, native Ollama, the scripted test client, later the
embedded llama.cpp and transformers backends) implements :class:`VLMClient`:
``complete(VLMRequest) -> VLMResponse``, raising a :class:`VLMError` subclass on a transport
failure. Whatever the backend promises about structured output, the answer is *always*
parsed and validated here (SPEC §4): llama.cpp's JSON-schema → grammar converter, for one,
ignores ``minimum``/``maximum``, and a model without structured output writes prose.

:func:`ask_theta` is the one entry point the policies use: it asks, parses, validates, re-asks
with the validation error appended (bounded retries) and records every turn; a transport
error ends the call with ``theta=None`` and the error recorded — never a crash, never a hang
(every request carries a timeout).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Literal, Protocol, TypeVar, runtime_checkable

from vlmmpc.types import DrivingParams

#: Raw answer text stored in logs is cut beyond this many characters (a note says so).
MAX_STORED_CHARS = 20_000
#: Answers longer than this are rejected without parsing (bounded work on a runaway answer).
MAX_PARSE_CHARS = 200_000
#: JSON objects tried per answer (each ``{`` is a candidate start).
_MAX_CANDIDATES = 32

# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


class VLMError(RuntimeError):
    """A transport-level failure of a VLM call. ``latency_s``: time spent before it failed,
    when known (the policies count it as time the upper layer was busy)."""

    latency_s: float | None = None


class VLMUnavailable(VLMError):
    """The server is down or unreachable (connection refused, reset, DNS, HTTP 503)."""


class VLMTimeout(VLMError):
    """No (complete) answer within the request's timeout."""


class VLMProtocolError(VLMError):
    """The server answered, but not with a usable envelope: non-200 status, invalid JSON, a
    body without the expected fields. ``status``: the HTTP status when there was one."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class VLMConfigError(VLMError, ValueError):
    """A client that cannot be configured (missing API-key variable, bad option, a model file
    that does not load, a server that refuses the images it is sent). Not a transport fault:
    :func:`ask` lets it through, so the run stops with its message instead of falling back on
    every call (SPEC §4: a capability mismatch is an error, not a fallback)."""


#: what servers answer when a text-only model is sent an image: llama.cpp's server without a
#: projector, Ollama, vLLM, OpenAI
_IMAGE_REFUSAL = re.compile(r"image input is not supported|(does not|doesn't) support (image|vision)"
                            r"|not a multimodal model|only supported by certain models|image_url is not supported"
                            r"|missing data required for image input|no vision", re.IGNORECASE)


def image_refusal(exc: Exception, request: "VLMRequest", where: str, model: str) -> "VLMConfigError | None":
    """A :class:`VLMConfigError` naming the server, the model and the fix when ``exc`` is a
    server's refusal of the image that ``request`` carried; None otherwise."""
    if request.image is None or not _IMAGE_REFUSAL.search(str(exc)):
        return None
    err = VLMConfigError(f"{where} refuses the camera image: model {model!r} takes no image input ({exc}). "
                         f"Use a vision model (for llama.cpp: its mmproj projector), or set vlm.send_image: false "
                         f"to run this controller without the frame (the report then says so)")
    err.latency_s = getattr(exc, "latency_s", None)
    return err


class AnswerError(ValueError):
    """The model's text is not a valid answer. The message is written to be fed back to the
    model in a re-ask."""


# ---------------------------------------------------------------------------------------------
# Request / response / protocol
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VLMRequest:
    """One chat call: a system and a user message, an optional image file (sent only by
    clients with ``supports_images``), an optional JSON schema for structured output, sampling
    parameters (temperature 0 and a seed by default: SPEC §4) and a timeout in seconds
    (``None``: the client's default). ``fixed_prefix``: the start of ``user`` that is the same
    in every call of its controller (the chain-of-thought steps and answer format), which a
    client with prefix reuse evaluates once (None: not known)."""

    system: str
    user: str
    image: str | None = None
    json_schema: dict | None = None
    temperature: float = 0.0
    seed: int = 0
    max_tokens: int = 1024
    timeout_s: float | None = None
    fixed_prefix: str | None = None

    def with_user(self, user: str) -> "VLMRequest":
        return replace(self, user=user)


@dataclass(frozen=True)
class VLMResponse:
    """A completed call. ``latency_s``: measured wall time of the call (a cached response
    carries the latency recorded when it was first made). Token counts are ``None`` when the
    backend does not report them. ``cached``: served from the response cache."""

    text: str
    latency_s: float
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    model: str = ""
    image_sent: bool = False
    cached: bool = False
    finish_reason: str | None = None


@runtime_checkable
class VLMClient(Protocol):
    """A chat backend. ``name``: the backend (``openai_compat``, ``ollama``…), ``model``: the
    model identifier, ``supports_images``: whether ``request.image`` is sent."""

    name: str
    model: str
    supports_images: bool

    def complete(self, request: VLMRequest) -> VLMResponse: ...


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------

_MIME = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp",
         ".gif": "image/gif", ".bmp": "image/bmp"}


def image_mime(path: str | Path) -> str:
    return _MIME.get(Path(path).suffix.lower(), "image/jpeg")


def read_image(path: str | Path) -> bytes:
    """The image file's bytes; a missing file is a :class:`VLMConfigError` naming it."""
    p = Path(path)
    try:
        return p.read_bytes()
    except OSError as exc:
        raise VLMConfigError(f"cannot read image {p}: {exc}") from exc


def image_b64(path: str | Path) -> str:
    return base64.b64encode(read_image(path)).decode("ascii")


def file_sha256(path: str | Path | None) -> str:
    """sha256 of a file's bytes, ``""`` for ``None``."""
    if path is None:
        return ""
    return hashlib.sha256(read_image(path)).hexdigest()


# ---------------------------------------------------------------------------------------------
# Schema
# ---------------------------------------------------------------------------------------------


def theta_schema(v_max: float = 20.0, *, reasoning: bool = True) -> dict:
    """JSON schema of the answer with the SPEC §4 bounds. ``reasoning`` (optional in the answer)
    comes first so that a grammar-constrained backend (which emits properties in schema order)
    reasons before it commits to numbers; ``reasoning=False`` leaves it out of the schema (small
    models fill it up to ``max_tokens``)."""
    props: dict = {"reasoning": {"type": "string"}} if reasoning else {}
    return {
        "type": "object",
        "properties": {
            **props,
            "N": {"type": "integer", "minimum": 5, "maximum": 30},
            "Q": {"type": "number", "exclusiveMinimum": 0},
            "R": {"type": "number", "exclusiveMinimum": 0, "maximum": 10},
            "Q_h": {"type": "number", "minimum": 0, "maximum": 10},
            "v_d": {"type": "number", "minimum": 0, "maximum": float(v_max)},
            "h_d": {"type": "number", "minimum": 0.5, "maximum": 5},
        },
        "required": ["N", "Q", "R", "Q_h", "v_d", "h_d"],
        "additionalProperties": False,
    }


THETA_SCHEMA = theta_schema(20.0)


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------

_KEY_ALIASES = {"n": "N", "horizon": "N", "q": "Q", "r": "R", "qh": "Q_h", "vd": "v_d",
                "hd": "h_d"}
_DECODER = json.JSONDecoder()
_FENCE = re.compile(r"```[a-zA-Z0-9_-]*\s*\n?(.*?)```", re.S)
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LIST6 = re.compile(r"\[\s*(" + _NUM + r")" + r"".join(r"\s*,\s*(" + _NUM + r")" for _ in range(5))
                    + r"\s*\]")


def _norm_key(k: str) -> str | None:
    return _KEY_ALIASES.get(re.sub(r"[^a-z0-9]", "", str(k).lower()))


def _theta_keys(obj: dict) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in obj.items():
        nk = _norm_key(k)
        if nk is not None and nk not in out:
            out[nk] = v
    return out


def _lenient_loads(s: str) -> Any:
    """json.loads, then once more with trailing commas removed and Python-style quotes."""
    try:
        return json.loads(s)
    except ValueError:
        pass
    t = re.sub(r",\s*([}\]])", r"\1", s)
    if '"' not in t:
        t = t.replace("'", '"')
    t = re.sub(r"\bTrue\b", "true", re.sub(r"\bFalse\b", "false", re.sub(r"\bNone\b", "null", t)))
    return json.loads(t)


def _balanced(text: str, start: int, limit: int = 20_000) -> str | None:
    """The balanced ``{...}`` starting at ``start`` (string-aware), or None (unbalanced)."""
    depth, in_str, esc, quote = 0, False, False, ""
    end = min(len(text), start + limit)
    for i in range(start, end):
        c = text[i]
        if in_str:
            if esc:
                esc = False
            elif c == "\\":
                esc = True
            elif c == quote:
                in_str = False
        elif c in "\"'":
            in_str, quote = True, c
        elif c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                return text[start:i + 1]
    return None


def iter_json_objects(text: str):
    """Candidate JSON objects in order of appearance (fenced blocks first)."""
    blocks = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    for block in blocks:
        pos, tries = 0, 0
        while tries < _MAX_CANDIDATES:
            i = block.find("{", pos)
            if i < 0:
                break
            tries += 1
            obj = None
            try:
                obj, end = _DECODER.raw_decode(block, i)
            except ValueError:
                sub = _balanced(block, i)
                if sub is not None:
                    try:
                        obj = _lenient_loads(sub)
                    except ValueError:
                        obj = None
                end = i + 1
            if isinstance(obj, dict):
                yield obj
                # an object without θ keys may wrap one ({"parameters": {...}})
                for v in obj.values():
                    if isinstance(v, dict):
                        yield v
                pos = end if end > i else i + 1
            else:
                pos = i + 1


def _number(name: str, v: Any) -> float:
    if isinstance(v, bool) or v is None:
        raise AnswerError(f"{name} must be a number, got {json.dumps(v)}")
    if isinstance(v, int) and not -1e300 < v < 1e300:
        # JSON keeps a long run of digits as a Python int, which float() cannot take (OverflowError
        # crashed the run: audit of 2026-12-25); a grammar-decoded number has no length limit
        raise AnswerError(f"{name} must be a finite number, got an integer of {v.bit_length()} bits")
    if isinstance(v, (int, float)):
        return v
    if isinstance(v, str):
        m = re.fullmatch(r"\s*(" + _NUM + r")\s*(m/s|s|m)?\s*", v)
        if m:
            unit = m.group(2)
            if unit is not None and unit != _UNITS.get(name):  # "h_d": "2 m" is not 2 s (audit of 2026-12-21)
                want = f"in {_UNITS[name]}" if name in _UNITS else "without a unit"
                raise AnswerError(f"{name} must be a number {want}, got {json.dumps(v)[:60]}")
            x = float(m.group(1))
            return int(x) if name == "N" and x.is_integer() else x
    raise AnswerError(f"{name} must be a number, got {json.dumps(v)[:60]}")


#: the one unit a θ value may carry in an answer (SI, SPEC §4); the others take none
_UNITS = {"v_d": "m/s", "h_d": "s"}


def _from_values(vals: dict[str, Any]) -> DrivingParams:
    missing = [k for k in DrivingParams.FIELDS if k not in vals]
    if missing:
        raise AnswerError(f"the JSON object lacks {', '.join(missing)}; give all six keys "
                          f"N, Q, R, Q_h, v_d, h_d")
    nums = {k: _number(k, vals[k]) for k in DrivingParams.FIELDS}
    n = nums["N"]
    if isinstance(n, float) and n.is_integer():
        n = int(n)
    return DrivingParams(N=n, Q=float(nums["Q"]), R=float(nums["R"]), Q_h=float(nums["Q_h"]),
                         v_d=float(nums["v_d"]), h_d=float(nums["h_d"]))


def parse_theta(text: str, *, v_max: float = 20.0, validate: bool = True) -> DrivingParams:
    """θ from a model's answer.

    Accepts a JSON object with the keys N, Q, R, Q_h, v_d, h_d (case and ``_``/``^`` are
    ignored; inside ``` fences or surrounded by prose: the first object carrying those keys
    wins; one level of wrapping such as ``{"parameters": {...}}`` is looked through), or the
    list form ``[N, Q, R, Q_h, v_d, h_d]``. Numbers given as strings ("12.5") are accepted.
    ``validate``: also check the SPEC §4 bounds (see :func:`validate_and_clamp`).

    Raises :class:`AnswerError` (empty, too long, no object/list, missing keys, non-numeric
    values, out of bounds) with a message meant for a re-ask.
    """
    if text is None or not str(text).strip():
        raise AnswerError("the answer was empty; reply with the JSON object")
    text = str(text)
    if len(text) > MAX_PARSE_CHARS:
        raise AnswerError(f"the answer is {len(text)} characters long (more than {MAX_PARSE_CHARS}); "
                          "reply with only the short JSON object")
    theta: DrivingParams | None = None
    partial: AnswerError | None = None
    for obj in iter_json_objects(text):
        vals = _theta_keys(obj)
        if not vals:
            continue
        try:
            theta = _from_values(vals)
            break
        except AnswerError as exc:
            partial = partial or exc
    if theta is None and partial is not None:
        raise partial
    if theta is None:
        m = _LIST6.search(text)
        if m:
            theta = DrivingParams.from_list([float(g) for g in m.groups()])
    if theta is None:
        hint = " (it looks truncated)" if text.count("{") > text.count("}") else ""
        raise AnswerError("no JSON object with the keys N, Q, R, Q_h, v_d, h_d (or a list "
                          f"[N, Q, R, Q_h, v_d, h_d]) was found in the answer{hint}")
    if validate:
        theta, _ = validate_and_clamp(theta, v_max=v_max, mode="reject")
    return theta


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def validate_and_clamp(theta: DrivingParams, *, v_max: float = 20.0,
                       mode: Literal["reject", "clamp"] = "reject") -> tuple[DrivingParams, list[str]]:
    """Check θ against the SPEC §4 bounds: N integer in [5, 30], Q > 0, R in (0, 10],
    Q_h in [0, 10], v_d in [0, v_max], h_d in [0.5, 5].

    Backends' structured output is not trusted for bounds (llama.cpp's schema converter drops
    minimum/maximum). ``mode="reject"``: an :class:`AnswerError` listing every violation.
    ``mode="clamp"`` (only when configured): out-of-range values are moved to the nearest
    bound (N rounded; Q ≤ 0 → 1, the paper's fixed value; R ≤ 0 → 0.01) and the returned list
    says what was clamped (empty: nothing was). Non-finite values are rejected in both modes.

    Returns ``(theta, clamped)``.
    """
    probs = theta.problems(v_max)
    if not probs:
        return theta, []
    if mode == "reject":
        raise AnswerError("invalid parameters: " + "; ".join(probs)
                          + f". Bounds: N integer 5-30, Q > 0 (use 1), R in (0, 10], Q_h in [0, 10], "
                            f"v_d in [0, {v_max:g}] m/s, h_d in [0.5, 5] s")
    if mode != "clamp":
        raise ValueError(f"mode must be 'reject' or 'clamp', got {mode!r}")
    vals = {}
    for k in DrivingParams.FIELDS:
        try:
            x = float(getattr(theta, k))
        except (TypeError, ValueError):
            raise AnswerError(f"{k} must be a number, got {getattr(theta, k)!r}") from None
        if not math.isfinite(x):
            raise AnswerError(f"{k} must be a finite number, got {x}")
        vals[k] = x
    out = DrivingParams(N=int(min(max(round(vals["N"]), 5), 30)),
                        Q=vals["Q"] if vals["Q"] > 0 else 1.0,
                        R=min(vals["R"], 10.0) if vals["R"] > 0 else 0.01,
                        Q_h=min(max(vals["Q_h"], 0.0), 10.0),
                        v_d=min(max(vals["v_d"], 0.0), float(v_max)),
                        h_d=min(max(vals["h_d"], 0.5), 5.0))
    return out, ["clamped: " + p for p in probs]


# ---------------------------------------------------------------------------------------------
# The ask / re-ask loop
# ---------------------------------------------------------------------------------------------


def truncate_text(text: str, limit: int = MAX_STORED_CHARS) -> str:
    """``text`` cut to ``limit`` characters with a note giving the full length."""
    if text is None:
        return ""
    if len(text) <= limit:
        return text
    return text[:limit] + f"\n…[truncated: {len(text)} characters in total, {limit} kept]"


REASK = ("\n\nYour previous answer could not be used: {error}\n"
         "Previous answer (start): {snippet}\n"
         "Answer again with only the JSON object in the required format.")


@dataclass
class Answer:
    """Outcome of :func:`ask_theta` (or :func:`ask`).

    ``value``: the parsed answer (θ for :func:`ask_theta`) or None. ``valid_first``: the first
    answer was valid *as answered* — an answer that had to be clamped into the bounds is a
    repair, not a valid first attempt (SPEC §7), so ``valid_first`` is False for it while
    ``valid`` is True and ``clamped`` says what was moved. ``valid``: some attempt was. ``attempts``: model calls made. ``turns``:
    one dict per call — ``text`` (truncated), ``text_chars``, ``latency_s``,
    ``prompt_tokens``, ``completion_tokens``, ``cached``, ``error`` ("" when valid).
    ``error``: the last error ("" on success), ``transport_error``: the call ended on a
    :class:`VLMError`. ``clamped``: what clamping changed (clamp mode only).
    """

    value: Any
    valid_first: bool
    valid: bool
    attempts: int
    turns: list[dict] = field(default_factory=list)
    total_latency_s: float = 0.0
    error: str = ""
    transport_error: bool = False
    clamped: list[str] = field(default_factory=list)
    image_sent: bool = False

    @property
    def theta(self):
        return self.value

    @property
    def was_clamped(self) -> bool:
        """The accepted answer was out of bounds and clamped into them (a repair)."""
        return bool(self.clamped)

    @property
    def raw_text(self) -> str:
        """The last answer's (truncated) text."""
        for t in reversed(self.turns):
            if t["text"]:
                return t["text"]
        return ""

    @property
    def cached(self) -> bool:
        return bool(self.turns) and all(t["cached"] for t in self.turns)

    @property
    def prompt_tokens(self) -> int | None:
        vals = [t["prompt_tokens"] for t in self.turns if t["prompt_tokens"] is not None]
        return sum(vals) if vals else None

    @property
    def completion_tokens(self) -> int | None:
        vals = [t["completion_tokens"] for t in self.turns if t["completion_tokens"] is not None]
        return sum(vals) if vals else None


ThetaAnswer = Answer
T = TypeVar("T")


def ask(client: VLMClient, request: VLMRequest, parse: Callable[[str], tuple[T, list[str]]], *,
        retries: int = 2) -> Answer:
    """Call ``client``; ``parse(text) -> (value, notes)`` raises :class:`AnswerError` on an
    invalid answer (``notes``: what ``parse`` repaired, e.g. clamped values; a repaired answer
    is valid but not valid on the first attempt), which is re-asked with the error appended to the user message (at most
    ``retries`` re-asks). Transport errors end the call (no re-ask: a server that is down or
    timing out is not helped by another long request); a :class:`VLMConfigError` is raised."""
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    turns: list[dict] = []
    req = request
    value, notes, error, transport = None, [], "", False
    image_sent = False
    for attempt in range(retries + 1):
        t0 = time.perf_counter()
        try:
            resp = client.complete(req)
        except VLMConfigError:
            raise  # a capability mismatch or a bad client stops the run (SPEC §4), never a fallback
        except VLMError as exc:
            lat = exc.latency_s if exc.latency_s is not None else time.perf_counter() - t0
            error, transport = f"{type(exc).__name__}: {exc}", True
            turns.append({"text": "", "text_chars": 0, "latency_s": float(lat), "prompt_tokens": None,
                          "completion_tokens": None, "cached": False, "error": error})
            break
        image_sent = image_sent or resp.image_sent
        turn = {"text": truncate_text(resp.text), "text_chars": len(resp.text or ""),
                "latency_s": float(resp.latency_s), "prompt_tokens": resp.prompt_tokens,
                "completion_tokens": resp.completion_tokens, "cached": bool(resp.cached), "error": ""}
        turns.append(turn)
        try:
            value, notes = parse(resp.text)
            error = ""
            break
        except AnswerError as exc:
            error = turn["error"] = str(exc)
            value = None
            if attempt < retries:
                snippet = truncate_text((resp.text or "").strip(), 300).replace("\n", " ")
                req = req.with_user(request.user + REASK.format(error=error, snippet=snippet or "(empty)"))
    valid = value is not None
    notes = list(notes) if valid else []
    # a first answer that ``parse`` had to repair (clamp mode: moved into the bounds) was not
    # valid as answered: it counts as valid, not as valid on the first attempt (SPEC §7)
    valid_first = valid and len(turns) == 1 and not notes
    return Answer(value=value, valid_first=valid_first, valid=valid, attempts=len(turns), turns=turns,
                  total_latency_s=float(sum(t["latency_s"] for t in turns)), error=error,
                  transport_error=transport, clamped=notes, image_sent=image_sent)


def ask_theta(client: VLMClient, request: VLMRequest, *, retries: int = 2, v_max: float = 20.0,
              clamp: bool = False) -> Answer:
    """Ask for θ: parse (:func:`parse_theta`), validate (:func:`validate_and_clamp`, clamping
    only when ``clamp``), re-ask with the error on failure. ``answer.theta`` is None when no
    attempt gave valid parameters (the caller keeps the previous θ)."""

    def _parse(text: str):
        th = parse_theta(text, v_max=v_max, validate=False)
        return validate_and_clamp(th, v_max=v_max, mode="clamp" if clamp else "reject")

    return ask(client, request, _parse, retries=retries)

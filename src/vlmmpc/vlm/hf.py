"""A local transformers vision-language model (LLaVA-NeXT class) — the ``hf`` backend.

The model (e.g. ``llava-hf/llava-v1.6-mistral-7b-hf``) is loaded in-process with
``AutoProcessor`` + ``AutoModelForImageTextToText`` (which resolves LLaVA-NeXT checkpoints to
``LlavaNextForConditionalGeneration``, and also covers LLaVA-1.5 and similar image-text-to-text
models) from a local directory or a Hugging Face hub id, on the first call (like
:class:`~vlmmpc.vlm.llamacpp.LlamaCppClient`). Install with ``pip install 'vlmmpc[hf]'``; the
LLaVA-NeXT image processor of transformers 5 needs torchvision, which the extra pins beside
torch. A 7B model in bfloat16 needs a GPU with about 16 GB; on a CPU it is very slow.

Hub ids: a cached model is used without any network access; otherwise it is downloaded unless
downloads are off (``HF_HUB_OFFLINE=1`` / ``TRANSFORMERS_OFFLINE=1`` or
``local_files_only=True``) or the hub cannot be reached — then a :class:`VLMConfigError` says
what is missing and how to provide it (download on a machine with internet, or point
``vlm.model_path`` at a local directory).

Prompt: the processor's chat template renders a system and a user message; the user content
is ``[{"type": "image"}, {"type": "text", ...}]`` when the request has an image (opened with
PIL), else the text alone. A template that rejects the system role gets the system text
folded into the user message. A model without any chat template gets this plain format
(LLaVA-1.5 style; ``<image>`` only with an image)::

    {system}

    USER: <image>
    {user}
    ASSISTANT:

Decoding: greedy (``do_sample=False``) at temperature 0, else sampling at the request's
temperature after ``torch.manual_seed(request.seed)``; ``max_new_tokens = request.max_tokens``
and ``max_time = request.timeout_s`` (the client's ``timeout_s`` when the request has none),
so a call cannot hang: generation stops at the deadline and the call raises
:class:`VLMTimeout` (the prompt's prefill itself cannot be interrupted; it is bounded by the
prompt length). The answer is the decoded new tokens only, special tokens skipped.

Attention (``attention=True``, ``vlm.attention: true``; paper §3.3.3, Fig. 10): the model is
loaded with ``attn_implementation="eager"`` (SDPA returns no weights) and generation runs with
``output_attentions=True, return_dict_in_generate=True``. Each generated token's attention row
(heads and layers averaged), its image / prompt-text / generated shares, the image part of the
rows, the tokens with their character offsets and the image layout (LLaVA-NeXT tiles with the
base image and newline tokens, or a square LLaVA-1.5 grid; see :mod:`vlmmpc.explain`) are
written to ``attention_dir/<prompt sha256>-<image sha256>.npz`` — the hashes are those of
calls.csv, so ``vlmmpc explain RUN_DIR --call K`` finds the record of a call. Only the first
attempt of a call matches its calls.csv row (a re-ask has another user text). Memory: the
prefill keeps ``layers × heads × P²`` weights (P the prompt length, image tokens included), about
18 GB in bfloat16 for LLaVA-1.6-7B on a 1600 × 900 frame — use it on a GPU with room for that, or
shorten the prompt. ``attention_relative``: also one forward pass of a generic prompt on the
same image (:data:`vlmmpc.explain.GENERIC_PROMPT`), stored for the "relative attention"
normalisation. A failure to extract attention is logged and never fails the call.

No grammar or structured output exists here: ``request.json_schema`` is not enforced. The
answer is parsed and validated in :mod:`vlmmpc.vlm.base` (:func:`~vlmmpc.vlm.base.ask_theta`)
like every other backend's, and re-asked when invalid.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import threading
import time
from pathlib import Path
from typing import Any

from vlmmpc.vlm.base import VLMConfigError, VLMRequest, VLMResponse, VLMTimeout, VLMUnavailable

DEVICES = ("auto", "cpu", "cuda")
DTYPES = ("auto", "float32", "bfloat16", "float16")
#: Plain prompt for a model without a chat template (see the module docstring).
PLAIN_PROMPT = "{system}\n\nUSER: {image}{user}\nASSISTANT:"
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*(/[\w.-]+)?$")
_INSTALL = "pip install 'vlmmpc[hf]'"
log = logging.getLogger(__name__)


def _env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def hub_offline() -> bool:
    """Downloads are off by the environment (``HF_HUB_OFFLINE`` or ``TRANSFORMERS_OFFLINE``)."""
    return _env_true("HF_HUB_OFFLINE") or _env_true("TRANSFORMERS_OFFLINE")


def _looks_like_path(s: str) -> bool:
    return (s.startswith(("/", "./", "../", "~", ".\\", "..\\")) or s in (".", "..") or s.count("/") >= 2
            or "\\" in s or bool(re.match(r"^[A-Za-z]:", s)))


def _transformers_version() -> tuple[int, int]:
    import transformers

    m = re.match(r"(\d+)\.(\d+)", transformers.__version__)
    return (int(m.group(1)), int(m.group(2))) if m else (0, 0)


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def _is_connection_error(exc: BaseException) -> bool:
    for e in _chain(exc):
        n = type(e).__name__
        if n in {"OfflineModeIsEnabled", "LocalEntryNotFoundError", "gaierror"} or "Connect" in n or "Timeout" in n:
            return True
        if isinstance(e, ConnectionError) or "couldn't connect" in str(e).lower():
            return True
    return False


def finish_reason(new_ids: list[int], eos_ids: set[int], max_new_tokens: int, gen_s: float,
                  max_time: float) -> str:
    """Why generation ended: ``stop`` (an end-of-sequence token), ``length`` (``max_new_tokens``
    reached) or ``timeout`` (``max_time`` passed before either)."""
    if new_ids and new_ids[-1] in eos_ids:
        return "stop"
    if len(new_ids) >= max_new_tokens:
        return "length"
    return "timeout" if gen_s >= max_time else "stop"


class HFVisionClient:
    """In-process transformers image-text-to-text model. ``model``: a local directory (``str``
    or ``Path``) or a hub id. ``device``: ``auto`` (CUDA when available), ``cpu`` or ``cuda``
    (also ``cuda:N``). ``dtype``: ``auto`` (bfloat16 on a GPU that supports it, else float16;
    float32 on the CPU) or an explicit one. ``local_files_only``: ``None`` follows
    ``HF_HUB_OFFLINE``/``TRANSFORMERS_OFFLINE``; ``True`` never downloads. ``cache_dir``: the
    hub cache (default: transformers' own, under ``HF_HOME``). ``timeout_s``: generation limit
    of a request without its own ``timeout_s``. The model loads on the first call.
    ``attention``: record the attention to the image per call into ``attention_dir`` (default
    :func:`vlmmpc.explain.default_attention_dir`); ``attention_relative``: also the generic
    prompt's (see the module docstring). ``last_attention``: the last record written (a dict)."""

    name = "hf"
    supports_images = True

    def __init__(self, model: str | Path, *, device: str = "auto", dtype: str = "auto",
                 local_files_only: bool | None = None, cache_dir: str | Path | None = None,
                 timeout_s: float = 120.0, attention: bool = False, attention_dir: str | Path | None = None,
                 attention_relative: bool = False):
        if model is None or not str(model).strip():
            raise VLMConfigError("the hf backend needs a model: a hub id such as "
                                 "llava-hf/llava-v1.6-mistral-7b-hf (vlm.model) or a local directory (vlm.model_path)")
        if not (device in DEVICES or re.fullmatch(r"cuda:\d+", str(device))):
            raise VLMConfigError(f"device must be one of {', '.join(DEVICES)} (or cuda:N), got {device!r}")
        if dtype not in DTYPES:
            raise VLMConfigError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        if timeout_s <= 0:
            raise VLMConfigError(f"timeout_s must be > 0, got {timeout_s}")
        s = str(model).strip()
        p = Path(s).expanduser()
        if p.is_dir():
            self.model_path: Path | None = p.resolve()
            self.hub_id: str | None = None
            self.model = p.resolve().name
        elif isinstance(model, Path) or _looks_like_path(s) or not _HUB_ID.match(s):
            raise VLMConfigError(f"model directory {p} does not exist — set vlm.model_path to a directory holding "
                                 "a transformers model (config.json, weights, processor/tokenizer files), or "
                                 "vlm.model to a hub id such as llava-hf/llava-v1.6-mistral-7b-hf")
        else:
            self.model_path, self.hub_id, self.model = None, s, s
        self.device, self.dtype = str(device), dtype
        self.local_files_only = local_files_only
        self.cache_dir = str(cache_dir) if cache_dir is not None else None
        self.timeout_s = float(timeout_s)
        self._processor = None
        self._model = None
        self._torch_device = None
        self._torch_dtype = None
        self._lock = threading.Lock()
        self.attention = bool(attention or attention_relative)
        self.attention_relative = bool(attention_relative)
        self.attention_dir = Path(attention_dir).expanduser() if attention_dir not in (None, "", "default") else None
        self.last_attention: dict | None = None

    # -----------------------------------------------------------------------------------------
    # Loading
    # -----------------------------------------------------------------------------------------

    def _missing_message(self, why: str) -> str:
        where = self.cache_dir or "the Hugging Face cache (HF_HOME, default ~/.cache/huggingface)"
        return (f"the transformers model {self.hub_id!r} is not available: {why}. It is not in {where}. "
                f"Download it on a machine with internet access — `hf download {self.hub_id}` "
                f"(older huggingface_hub: `huggingface-cli download {self.hub_id}`) — and copy the cache "
                f"here, or save it to a directory and set vlm.model_path to that local directory")

    def _from_pretrained(self, source: str, local_only: bool):
        import torch  # noqa: F401  (imported with transformers)
        from transformers import AutoModelForImageTextToText, AutoProcessor

        kw: dict[str, Any] = {"local_files_only": local_only}
        if self.cache_dir is not None:
            kw["cache_dir"] = self.cache_dir
        processor = AutoProcessor.from_pretrained(source, **kw)
        mkw = dict(kw)
        mkw["dtype" if _transformers_version() >= (4, 56) else "torch_dtype"] = self._torch_dtype
        try:
            import accelerate  # noqa: F401

            mkw["device_map"] = str(self._torch_device)  # straight onto the device
        except ImportError:
            pass
        if self.attention:
            mkw["attn_implementation"] = "eager"  # SDPA / flash attention return no weights
        model = AutoModelForImageTextToText.from_pretrained(source, **mkw)
        if "device_map" not in mkw:
            model = model.to(self._torch_device)
        return processor, model.eval()

    def _resolve_device(self):
        import torch

        dev = self.device
        if dev == "auto":
            dev = "cuda" if torch.cuda.is_available() else "cpu"
        if dev.startswith("cuda") and not torch.cuda.is_available():
            raise VLMConfigError(f"device {self.device!r} asked for, but torch sees no CUDA GPU "
                                 f"(torch {torch.__version__}); use device: cpu or auto")
        if self.dtype == "auto":
            if dev.startswith("cuda"):
                dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            else:
                dtype = torch.float32
        else:
            dtype = getattr(torch, self.dtype)
        self._torch_device, self._torch_dtype = torch.device(dev), dtype

    def _load(self):
        if self._model is not None:
            return self._processor, self._model
        try:
            import torch  # noqa: F401
            import transformers  # noqa: F401
        except ImportError as exc:
            raise VLMUnavailable(f"the hf backend needs transformers and torch ({exc}): {_INSTALL}") from exc
        self._resolve_device()
        t0 = time.perf_counter()
        try:
            if self.model_path is not None:
                try:
                    self._processor, self._model = self._from_pretrained(str(self.model_path), True)
                except (OSError, ValueError, KeyError) as exc:
                    raise VLMConfigError(f"cannot load a transformers vision-language model from {self.model_path}: "
                                         f"{exc}") from exc
            else:
                self._load_hub()
        except ImportError as exc:  # e.g. torchvision missing for the image processor
            raise VLMUnavailable(f"loading {self.model} needs a missing package ({exc}): {_INSTALL}") from exc
        except VLMConfigError as exc:
            exc.latency_s = time.perf_counter() - t0
            raise
        return self._processor, self._model

    def _load_hub(self):
        offline = self.local_files_only if self.local_files_only is not None else hub_offline()
        try:  # the cache first: no network access when the model is there
            self._processor, self._model = self._from_pretrained(self.hub_id, True)
            return
        except (OSError, ValueError) as exc:
            if offline:
                raise VLMConfigError(self._missing_message(
                    "downloads are off (HF_HUB_OFFLINE=1 or local_files_only)")) from exc
            if not _is_connection_error(exc):  # cached but broken
                raise VLMConfigError(f"cannot load the cached model {self.hub_id!r}: {exc}") from exc
        self._probe_hub()
        try:
            self._processor, self._model = self._from_pretrained(self.hub_id, False)
        except (OSError, ValueError) as exc:
            if _is_connection_error(exc):
                raise VLMConfigError(self._missing_message(f"the download failed ({exc})")) from exc
            raise VLMConfigError(f"cannot load {self.hub_id!r} from the hub: {exc}") from exc

    def _probe_hub(self):
        """One quick request, so that an unreachable hub fails fast instead of through the
        download retries."""
        import huggingface_hub
        from huggingface_hub import errors

        try:
            huggingface_hub.model_info(self.hub_id, timeout=15)
        except (errors.RepositoryNotFoundError, errors.GatedRepoError) as exc:
            raise VLMConfigError(f"{self.hub_id!r} is not a model on the Hugging Face hub, or it is gated and needs "
                                 f"a token (`hf auth login`): {str(exc).splitlines()[0]}. Check vlm.model, or set "
                                 "vlm.model_path to a local directory") from exc
        except Exception as exc:  # noqa: BLE001
            if _is_connection_error(exc):
                raise VLMConfigError(self._missing_message(
                    f"the Hugging Face hub cannot be reached ({type(exc).__name__}: {exc})")) from exc
            raise VLMConfigError(f"cannot look {self.hub_id!r} up on the hub: {exc}") from exc

    # -----------------------------------------------------------------------------------------
    # Prompt
    # -----------------------------------------------------------------------------------------

    def _image_token(self, processor) -> str:
        return getattr(processor, "image_token", None) or "<image>"

    def prompt(self, request: VLMRequest, with_image: bool) -> str:
        """The rendered prompt text (chat template, or :data:`PLAIN_PROMPT`)."""
        processor = self._load()[0]
        tok = getattr(processor, "tokenizer", processor)
        template = getattr(processor, "chat_template", None) or getattr(tok, "chat_template", None)
        if not template:
            return PLAIN_PROMPT.format(system=request.system, user=request.user,
                                       image=self._image_token(processor) + "\n" if with_image else "")

        def user(text: str) -> dict:
            content = [{"type": "image"}] if with_image else []
            return {"role": "user", "content": content + [{"type": "text", "text": text}]}

        system = {"role": "system", "content": [{"type": "text", "text": request.system}]}
        try:
            return processor.apply_chat_template([system, user(request.user)], add_generation_prompt=True,
                                                 tokenize=False)
        except Exception:  # noqa: BLE001  (a template without a system role raises)
            return processor.apply_chat_template([user(f"{request.system}\n\n{request.user}")],
                                                 add_generation_prompt=True, tokenize=False)

    # -----------------------------------------------------------------------------------------
    # Call
    # -----------------------------------------------------------------------------------------

    @property
    def cache_identity(self) -> str:
        """What besides the model name and the request decides an answer (part of the response
        cache key): where the weights are (a local folder's full path — two folders of one name
        are two models — or the hub id) and the device and dtype asked for."""
        where = str(self.model_path) if self.model_path is not None else f"hub:{self.hub_id}"
        return f"hf;weights={where};device={self.device};dtype={self.dtype}"

    def complete(self, request: VLMRequest) -> VLMResponse:
        with self._lock:
            return self._complete(request)

    def _complete(self, request: VLMRequest) -> VLMResponse:
        import torch

        processor, model = self._load()
        t0 = time.perf_counter()
        image = None
        if request.image:
            from PIL import Image

            try:
                with Image.open(request.image) as im:
                    image = im.convert("RGB")
            except OSError as exc:
                raise VLMConfigError(f"cannot read image {request.image}: {exc}") from exc
        text = self.prompt(request, image is not None)
        tok = getattr(processor, "tokenizer", processor)
        bos = getattr(tok, "bos_token", None)
        add_special = not (bos and text.startswith(bos))  # the template already wrote BOS
        try:
            kw = {"images": image} if image is not None else {}
            inputs = processor(text=text, return_tensors="pt", add_special_tokens=add_special, **kw)
        except (ValueError, TypeError, RuntimeError) as exc:
            raise VLMUnavailable(f"{self.model}: the processor rejected the request: {exc}") from exc
        inputs = inputs.to(self._torch_device, dtype=self._torch_dtype)
        n_prompt = int(inputs["input_ids"].shape[1])
        max_time = float(request.timeout_s or self.timeout_s)
        max_new = int(request.max_tokens)
        gen = model.generation_config
        eos = gen.eos_token_id if gen.eos_token_id is not None else getattr(tok, "eos_token_id", None)
        eos_ids = set(eos if isinstance(eos, (list, tuple)) else ([] if eos is None else [eos]))
        pad = gen.pad_token_id if gen.pad_token_id is not None else getattr(tok, "pad_token_id", None)
        kwargs: dict[str, Any] = {"max_new_tokens": max_new, "max_time": max_time}
        if pad is None and eos_ids:
            pad = min(eos_ids)
        if pad is not None:
            kwargs["pad_token_id"] = pad
        if request.temperature > 0:
            torch.manual_seed(int(request.seed))
            kwargs.update(do_sample=True, temperature=float(request.temperature))
        else:
            kwargs["do_sample"] = False
        if self.attention:
            kwargs.update(output_attentions=True, return_dict_in_generate=True)
        t_gen = time.perf_counter()
        try:
            with torch.inference_mode():
                out = model.generate(**inputs, **kwargs)
        except torch.OutOfMemoryError as exc:
            err = VLMUnavailable(f"{self.model}: out of memory during generation ({exc})")
            err.latency_s = time.perf_counter() - t0
            raise err from exc
        except (RuntimeError, ValueError, IndexError) as exc:
            err = VLMUnavailable(f"{self.model}: generation failed: {exc}")
            err.latency_s = time.perf_counter() - t0
            raise err from exc
        gen_s = time.perf_counter() - t_gen
        latency = time.perf_counter() - t0
        steps = getattr(out, "attentions", None) if self.attention else None
        seq = out.sequences if hasattr(out, "sequences") else out
        new_ids = seq[0, n_prompt:].tolist()
        reason = finish_reason(new_ids, eos_ids, max_new, gen_s, max_time)
        if reason == "timeout":
            err = VLMTimeout(f"{self.model}: generation stopped at max_time={max_time:g} s after {len(new_ids)} of "
                             f"at most {max_new} tokens ({latency:.2f} s in all)")
            err.latency_s = latency
            raise err
        answer = tok.decode(new_ids, skip_special_tokens=True).strip()
        if self.attention:
            try:
                self._record_attention(request, text, inputs, steps, new_ids, image, answer)
            except Exception as exc:  # noqa: BLE001  (attention is a diagnostic: never fail the call)
                log.warning("%s: attention not recorded: %s: %s", self.model, type(exc).__name__, exc)
        return VLMResponse(text=answer, latency_s=latency, prompt_tokens=n_prompt, completion_tokens=len(new_ids),
                           model=self.model, image_sent=image is not None, finish_reason=reason)

    # -----------------------------------------------------------------------------------------
    # Attention to the image
    # -----------------------------------------------------------------------------------------

    def _image_token_id(self) -> int | None:
        cfg = self._model.config
        for name in ("image_token_index", "image_token_id"):
            v = getattr(cfg, name, None)
            if v is not None:
                return int(v)
        tok = getattr(self._processor, "tokenizer", self._processor)
        tid = tok.convert_tokens_to_ids(self._image_token(self._processor))
        return None if tid is None or tid == getattr(tok, "unk_token_id", None) else int(tid)

    def _layout(self, n_image: int, image) -> dict:
        """The image-token layout of this processor and image (see :mod:`vlmmpc.explain`);
        ``{"kind": "unknown"}`` when its token count does not match the span."""
        from vlmmpc import explain as X

        processor, cfg = self._processor, self._model.config
        vc = getattr(cfg, "vision_config", None)
        lay: dict = {"kind": "unknown", "n_tokens": n_image}
        try:
            if hasattr(processor, "_get_unpadded_features") and getattr(cfg, "image_grid_pinpoints", None):
                cand = X.llava_next_layout_of(processor, cfg, (image.height, image.width))
            elif vc is not None:
                cand = X.square_layout(int(vc.image_size) // int(vc.patch_size))
            else:
                return lay
        except Exception as exc:  # noqa: BLE001
            log.info("image layout unknown: %s", exc)
            return lay
        return cand if cand["n_tokens"] == n_image else {**lay, "expected": cand}

    def _generic_image_attention(self, request: VLMRequest, image, span) -> "Any":
        """Mean (heads, layers) attention of the last position of the generic prompt on the
        same image over its image tokens."""
        import numpy as np
        import torch

        from vlmmpc.explain import GENERIC_PROMPT

        processor, model = self._processor, self._model
        text = self.prompt(VLMRequest(system=request.system, user=GENERIC_PROMPT), True)
        tok = getattr(processor, "tokenizer", processor)
        bos = getattr(tok, "bos_token", None)
        inputs = processor(text=text, images=image, return_tensors="pt",
                           add_special_tokens=not (bos and text.startswith(bos)))
        inputs = inputs.to(self._torch_device, dtype=self._torch_dtype)
        with torch.inference_mode():
            res = model(**inputs, output_attentions=True)
        from vlmmpc.explain import image_span

        g_span = image_span(inputs["input_ids"][0].tolist(), self._image_token_id())
        if g_span is None or g_span[1] - g_span[0] != span[1] - span[0]:
            raise ValueError("the generic prompt's image span differs from the call's")
        row = np.mean([a[0, :, -1, :].float().mean(0).cpu().numpy() for a in res.attentions], axis=0)
        return row[g_span[0]:g_span[1]]

    def _record_attention(self, request: VLMRequest, text: str, inputs, steps, new_ids, image, answer: str) -> None:
        from vlmmpc import explain as X
        from vlmmpc.vlm.base import file_sha256

        if not steps:
            raise ValueError("generate returned no attentions (is the model loaded with attn_implementation='eager'?)")
        tok = getattr(self._processor, "tokenizer", self._processor)
        n_prompt = int(inputs["input_ids"].shape[1])
        steps = list(steps)[:len(new_ids)]
        rows = X.reduce_rows(steps, n_prompt)
        ids = new_ids[:len(steps)]
        tid = self._image_token_id()
        span = X.image_span(inputs["input_ids"][0].tolist(), tid) if (image is not None and tid is not None) else None
        layout = self._layout(span[1] - span[0], image) if span is not None else {"kind": "none"}
        pieces, prev = [], ""
        for i in range(len(ids)):
            cur = tok.decode(ids[:i + 1], skip_special_tokens=True)
            pieces.append(cur[len(prev):])  # offsets approximate where decoding is not prefix-stable
            prev = cur
        generic = None
        if self.attention_relative and span is not None:
            generic = self._generic_image_attention(request, image, span)
        prompt_sha = hashlib.sha256((request.system + "\x00" + request.user).encode("utf-8")).hexdigest()
        image_sha = file_sha256(request.image) if request.image else ""
        meta = {"model": self.model, "image": str(request.image) if request.image else None,
                "image_size_hw": [image.height, image.width] if image is not None else None,
                "prompt_sha256": prompt_sha, "image_sha256": image_sha, "answer": answer,
                "temperature": request.temperature, "seed": request.seed, "prompt_tokens": n_prompt}
        rec = X.attention_record(rows, n_prompt, span, token_ids=ids, token_text=pieces, layout=layout,
                                 generic_image=generic, **meta)
        folder = self.attention_dir or X.default_attention_dir()
        X.save_record(folder / f"{X.record_key(prompt_sha, image_sha)}.npz", rec)
        self.last_attention = {**rec, "layout": layout, "meta": meta, "token_text": pieces, "image_span": span}

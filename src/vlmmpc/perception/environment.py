"""Environment encoder E_t (paper §2.2.1, SPEC §4): CLIP zero-shot description of the front camera.

Five categories are scored against the prompts of :data:`CATEGORY_PROMPTS`. For each category the
score of a label is the softmax, over that category's labels, of the cosine similarity between
the normalised image embedding and the normalised prompt embedding times CLIP's logit scale
(``exp(logit_scale)``, 100 for the OpenAI weights). Weather, lighting and road type are always
output (the best label, printed whole: "urban road", never "road"); road conditions are output
only when their score is above 0.3 and static obstacles only above 0.2 (:data:`DEFAULT_THRESHOLDS`).

Encoders:

* :class:`ClipEnvironmentEncoder` — open_clip ViT-B/32 (``pretrained="openai"`` by default, the
  paper's configuration), a local checkpoint file, or a random model built from a config dict
  (:meth:`ClipEnvironmentEncoder.from_config`, for tests and custom architectures). Needs the
  ``clip`` extra (``torch``, ``torchvision``, ``open_clip_torch``); the weights download once
  from the Hugging Face hub, or come from ``checkpoint``. Offline and without weights it raises
  :class:`EnvironmentEncoderUnavailable` quickly (a bounded connectivity check, never a hang).
* :class:`SceneTagsEncoder` — the scene's ground-truth tags rendered in the same format
  (``source="scene_tags"``); no model.
* :func:`make_environment_encoder` — the one callers use: CLIP, optionally falling back to the
  scene tags (flagged, so the run manifest can say "E_t from scene tags").

torch and open_clip are imported lazily: this module imports (and :class:`SceneTagsEncoder`
works) without the ``clip`` extra.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import threading
import urllib.error
import urllib.parse
import urllib.request
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from copy import deepcopy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from vlmmpc.types import SceneTags

log = logging.getLogger(__name__)

#: Category keys, in output order.
CATEGORIES: tuple[str, ...] = ("weather", "lighting", "road_type", "road_condition", "obstacles")

#: Categories whose best label is always output.
ALWAYS_OUTPUT: tuple[str, ...] = ("weather", "lighting", "road_type")

#: Output thresholds of the optional categories (a label is output when its score is *above* it).
DEFAULT_THRESHOLDS: dict[str, float] = {"road_condition": 0.3, "obstacles": 0.2}

#: Zero-shot prompts: category → label → text encoded by CLIP. The labels (keys) are what E_t
#: prints; the prompts (values) are what CLIP compares the image with. Templates used:
#:
#: * weather: "a photo of a road in {label} weather"
#: * lighting: "a photo of a road in the daytime" / "a photo of a road at {dusk, night}"
#: * road type: "a photo of {a/an} {label}"
#: * road condition: "a photo of a road that is {label}" (surface states) and
#:   "a photo of a road with {label}" (construction, traffic levels)
#: * obstacles: "a photo of a road with {label}" (with an article or a qualifier where the bare
#:   label reads badly: "traffic cones", "an accident", "fallen branches")
#:
#: Edit this dict (or pass ``prompts=`` to the encoder) to try other wordings; label sets may be
#: changed too, but the five category keys are required.
CATEGORY_PROMPTS: dict[str, dict[str, str]] = {
    "weather": {
        "clear": "a photo of a road in clear weather",
        "cloudy": "a photo of a road in cloudy weather",
        "rainy": "a photo of a road in rainy weather",
        "foggy": "a photo of a road in foggy weather",
        "snowy": "a photo of a road in snowy weather",
    },
    "lighting": {
        "daytime": "a photo of a road in the daytime",
        "dusk": "a photo of a road at dusk",
        "night": "a photo of a road at night",
    },
    "road_type": {
        "highway": "a photo of a highway",
        "urban road": "a photo of an urban road",
        "rural road": "a photo of a rural road",
        "parking lot": "a photo of a parking lot",
    },
    "road_condition": {
        "wet and slippery": "a photo of a road that is wet and slippery",
        "construction": "a photo of a road with construction",
        "clear and safe": "a photo of a road that is clear and safe",
        "heavy traffic": "a photo of a road with heavy traffic",
        "moderate traffic": "a photo of a road with moderate traffic",
        "light traffic": "a photo of a road with light traffic",
    },
    "obstacles": {
        "cones": "a photo of a road with traffic cones",
        "obstacle": "a photo of a road with an obstacle",
        "traffic sign": "a photo of a road with a traffic sign",
        "accident": "a photo of a road with an accident",
        "parked vehicles": "a photo of a road with parked vehicles",
        "animals": "a photo of a road with animals",
        "pedestrians crossing": "a photo of a road with pedestrians crossing",
        "truck ahead": "a photo of a road with a truck ahead",
        "work zone": "a photo of a road with a work zone",
        "branches": "a photo of a road with fallen branches",
        "potholes": "a photo of a road with potholes",
    },
}

_TEXT_NAMES = {"weather": "Weather", "lighting": "Lighting", "road_type": "Road type",
               "road_condition": "Road condition", "obstacles": "Obstacles"}


class EnvironmentEncoderUnavailable(RuntimeError):
    """The CLIP encoder cannot run here (no weights offline, missing checkpoint, no open_clip).

    The message says how to provide the weights. :func:`make_environment_encoder` with
    ``fallback="scene_tags"`` catches it and uses :class:`SceneTagsEncoder` instead.
    """


@dataclass(frozen=True)
class EnvironmentDescription:
    """E_t at one frame: the labels output, every label's score, and where it came from.

    ``weather``, ``lighting``, ``road_type``: the best label of each (always present).
    ``road_conditions`` / ``obstacles``: labels scoring above their threshold, best first (may be
    empty). ``scores``: category → label → score (each category sums to 1 for CLIP; the scene-tag
    encoder gives 1.0 to the labels it renders). ``source``: ``"clip:<model>/<weights>"`` or
    ``"scene_tags"``.
    """

    weather: str
    lighting: str
    road_type: str
    road_conditions: tuple[str, ...] = ()
    obstacles: tuple[str, ...] = ()
    scores: dict[str, dict[str, float]] = field(default_factory=dict)
    source: str = ""

    @property
    def rain(self) -> bool:
        """Perceived rain (weather == "rainy"), the memory lookup's ``rain``."""
        return self.weather == "rainy"

    @property
    def night(self) -> bool:
        """Perceived night (lighting == "night"), the memory lookup's ``night``."""
        return self.lighting == "night"

    def text(self) -> str:
        """The description for the prompt, e.g. ``"Weather: rainy; Lighting: night; Road type:
        urban road; Road condition: wet and slippery; Obstacles: parked vehicles, truck ahead"``
        (an empty optional part reads ``none``)."""
        parts = [f"{_TEXT_NAMES['weather']}: {self.weather}",
                 f"{_TEXT_NAMES['lighting']}: {self.lighting}",
                 f"{_TEXT_NAMES['road_type']}: {self.road_type}",
                 f"{_TEXT_NAMES['road_condition']}: {', '.join(self.road_conditions) or 'none'}",
                 f"{_TEXT_NAMES['obstacles']}: {', '.join(self.obstacles) or 'none'}"]
        return "; ".join(parts)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists for the tuples, the rendered text under ``"text"``)."""
        return {"weather": self.weather, "lighting": self.lighting, "road_type": self.road_type,
                "road_conditions": list(self.road_conditions), "obstacles": list(self.obstacles),
                "scores": {c: dict(s) for c, s in self.scores.items()}, "source": self.source,
                "text": self.text(), "rain": self.rain, "night": self.night}


def describe_from_scores(scores: Mapping[str, Mapping[str, float]], *, source: str,
                         thresholds: Mapping[str, float] | None = None) -> EnvironmentDescription:
    """Apply the output rules to per-category scores (shared by every scorer).

    Best label for weather, lighting and road type; labels strictly above the threshold, best
    first (ties in prompt order), for road condition and obstacles.
    """
    th = {**DEFAULT_THRESHOLDS, **(thresholds or {})}
    missing = [c for c in CATEGORIES if c not in scores or not scores[c]]
    if missing:
        raise ValueError(f"scores lack categories {missing}")

    def best(cat: str) -> str:
        s = scores[cat]
        return max(s, key=lambda k: s[k])  # first of equal maxima, in prompt order

    def above(cat: str) -> tuple[str, ...]:
        s = scores[cat]
        order = {k: i for i, k in enumerate(s)}
        keep = [k for k, v in s.items() if v > th[cat]]
        return tuple(sorted(keep, key=lambda k: (-s[k], order[k])))

    return EnvironmentDescription(
        weather=best("weather"), lighting=best("lighting"), road_type=best("road_type"),
        road_conditions=above("road_condition"), obstacles=above("obstacles"),
        scores={c: {k: float(v) for k, v in scores[c].items()} for c in scores}, source=source)


def _check_prompts(prompts: Mapping[str, Mapping[str, str]]) -> dict[str, dict[str, str]]:
    missing = [c for c in CATEGORIES if c not in prompts]
    extra = [c for c in prompts if c not in CATEGORIES]
    if missing or extra:
        raise ValueError(f"prompts must have exactly the categories {list(CATEGORIES)}; "
                         f"missing {missing}, unknown {extra}")
    out: dict[str, dict[str, str]] = {}
    for c in CATEGORIES:
        labels = dict(prompts[c])
        if not labels:
            raise ValueError(f"prompts[{c!r}] has no labels")
        for label, text in labels.items():
            if not isinstance(label, str) or not label or not isinstance(text, str) or not text:
                raise ValueError(f"prompts[{c!r}]: label and prompt must be non-empty strings, "
                                 f"got {label!r}: {text!r}")
        out[c] = labels
    return out


def _check_thresholds(thresholds: Mapping[str, float] | None) -> dict[str, float]:
    th = dict(DEFAULT_THRESHOLDS)
    for k, v in (thresholds or {}).items():
        if k not in DEFAULT_THRESHOLDS:
            raise ValueError(f"thresholds apply to {list(DEFAULT_THRESHOLDS)} only, got {k!r}")
        th[k] = float(v)
    return th


# --------------------------------------------------------------------------------------------
# Weight resolution (no hang offline)
# --------------------------------------------------------------------------------------------

_TRUE = {"1", "on", "yes", "true"}


def _env_offline() -> str | None:
    """Name of the set offline variable, if any (read at call time, not at import)."""
    for var in ("HF_HUB_OFFLINE", "VLMMPC_OFFLINE"):
        if os.environ.get(var, "").strip().lower() in _TRUE:
            return var
    return None


def _reachable(url: str, timeout: float) -> tuple[bool, str]:
    """Whether ``url``'s host answers HTTP within ``timeout`` s in total (DNS included).

    Any HTTP status counts as reachable. Runs in a daemon thread so a slow resolver cannot
    stretch the wait; honours the proxy variables like urllib does.
    """
    result: list[tuple[bool, str]] = []

    def probe() -> None:
        try:
            req = urllib.request.Request(url, method="HEAD")
            with urllib.request.urlopen(req, timeout=timeout):
                pass
            result.append((True, "ok"))
        except urllib.error.HTTPError:
            result.append((True, "http error status"))
        except Exception as e:  # URLError, socket.timeout, OSError, ...
            result.append((False, f"{type(e).__name__}: {e}"))

    th = threading.Thread(target=probe, name="vlmmpc-clip-probe", daemon=True)
    th.start()
    th.join(timeout)
    if not result:
        return False, f"no answer within {timeout:g} s"
    return result[0]


def _hf_endpoint() -> str:
    ep = os.environ.get("HF_ENDPOINT")
    if ep:
        return ep.rstrip("/")
    try:
        from huggingface_hub import constants
        return str(constants.ENDPOINT).rstrip("/")
    except Exception:
        return "https://huggingface.co"


def _weights_origin(pcfg: Mapping[str, Any]) -> tuple[str, str]:
    """(``"hf"`` or ``"url"``, where): where open_clip would fetch this tag's weights from."""
    from open_clip.pretrained import has_hf_hub
    if pcfg.get("hf_hub") and has_hf_hub():
        return "hf", str(pcfg["hf_hub"])
    return "url", str(pcfg.get("url", ""))


def _cached_weights(pcfg: Mapping[str, Any], cache_dir: str | None) -> str | None:
    """The weights of a pretrained tag if already on disk; never touches the network."""
    if pcfg.get("file") and os.path.isfile(pcfg["file"]):
        return str(pcfg["file"])
    kind, where = _weights_origin(pcfg)
    if kind == "hf":
        from huggingface_hub import try_to_load_from_cache
        model_id, filename = os.path.split(where)
        filename = filename or "open_clip_pytorch_model.bin"
        # open_clip prefers a .safetensors sibling of the .bin/.pth file when the repo has one
        stem, ext = os.path.splitext(filename)
        names = ([f"{stem}.safetensors"] if ext in (".bin", ".pth") else []) + [filename]
        if filename == "open_clip_pytorch_model.bin":
            names.insert(0, "open_clip_model.safetensors")
        for name in dict.fromkeys(names):
            try:
                p = try_to_load_from_cache(model_id, name, cache_dir=cache_dir)
            except Exception:
                p = None
            if isinstance(p, str) and os.path.isfile(p):
                return p
        return None
    if where:
        d = cache_dir or os.path.expanduser("~/.cache/clip")
        p = os.path.join(d, os.path.basename(where))
        return p if os.path.isfile(p) else None
    return None


def _howto(model_name: str, pretrained: str | None, pcfg: Mapping[str, Any] | None = None) -> str:
    src = ""
    if pcfg:
        kind, where = _weights_origin(pcfg)
        if kind == "hf":
            repo, fname = os.path.split(where)
            src = f" (the file {fname or 'open_clip_pytorch_model.bin'} of the Hugging Face repo {repo})"
        elif where:
            src = f" (from {where})"
    return ("Provide the CLIP weights in one of three ways: "
            f"(1) run once with internet access so open_clip downloads '{model_name}/{pretrained}' "
            "into its cache (the Hugging Face cache, HF_HOME, or the encoder's cache_dir), then it "
            "works offline; "
            "(2) set `checkpoint: /path/to/open_clip_pytorch_model.bin` in the environment-encoder "
            f"config, a local copy of those weights{src}; "
            "(3) set `fallback: scene_tags` to take E_t from the scene's ground-truth tags "
            "(recorded in the run manifest as 'E_t from scene tags').")


def _resolve_weights(model_name: str, pretrained: str | None, checkpoint: str | Path | None,
                     cache_dir: str | None, connect_timeout: float) -> tuple[str, dict[str, Any]]:
    """Local file holding the weights, and the tag's pretrained cfg (``{}`` when unknown)."""
    import open_clip

    clean = model_name.replace("/", "-")
    pcfg = dict(open_clip.get_pretrained_cfg(clean, pretrained)) if pretrained else {}
    if checkpoint is not None:
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise EnvironmentEncoderUnavailable(
                f"CLIP checkpoint not found: {path} (no such file). " + _howto(model_name, pretrained, pcfg))
        return str(path), pcfg
    if not pretrained:
        raise ValueError("ClipEnvironmentEncoder needs a pretrained tag or a checkpoint; "
                         "use ClipEnvironmentEncoder.from_config for a randomly initialised model")
    if os.path.isfile(os.path.expanduser(pretrained)):
        return os.path.expanduser(pretrained), {}
    if not pcfg:
        tags = open_clip.list_pretrained_tags_by_model(clean)
        raise ValueError(f"unknown pretrained tag {pretrained!r} for {model_name} (and no such file); "
                         f"known tags: {tags}")
    cached = _cached_weights(pcfg, cache_dir)
    if cached:
        return cached, pcfg
    where = f" (looked in {cache_dir})" if cache_dir else ""
    offline_var = _env_offline()
    if offline_var:
        raise EnvironmentEncoderUnavailable(
            f"CLIP weights {model_name}/{pretrained} are not in the local cache{where} and "
            f"{offline_var} is set, so they cannot be downloaded. " + _howto(model_name, pretrained, pcfg))
    kind, src = _weights_origin(pcfg)
    if kind == "hf":
        probe_url = _hf_endpoint()
    else:
        u = urllib.parse.urlsplit(src)
        probe_url = f"{u.scheme}://{u.netloc}" if u.netloc else src
    ok, why = _reachable(probe_url, connect_timeout)
    if not ok:
        raise EnvironmentEncoderUnavailable(
            f"CLIP weights {model_name}/{pretrained} are not in the local cache{where} and "
            f"{probe_url} cannot be reached ({why}). " + _howto(model_name, pretrained, pcfg))
    log.info("downloading CLIP weights %s/%s", model_name, pretrained)
    try:
        path = open_clip.download_pretrained(pcfg, cache_dir=cache_dir)
    except Exception as e:
        raise EnvironmentEncoderUnavailable(
            f"downloading CLIP weights {model_name}/{pretrained} failed ({type(e).__name__}: {e}). "
            + _howto(model_name, pretrained, pcfg)) from e
    if not path or not os.path.isfile(path):
        raise EnvironmentEncoderUnavailable(
            f"open_clip returned no weights file for {model_name}/{pretrained}. "
            + _howto(model_name, pretrained, pcfg))
    return str(path), pcfg


def _import_open_clip():
    try:
        import open_clip  # noqa: F401
        import torch  # noqa: F401
    except ImportError as e:
        raise EnvironmentEncoderUnavailable(
            f"the CLIP environment encoder needs torch, torchvision and open_clip_torch ({e}); "
            "install them with `pip install 'vlmmpc[clip]'`, or set `fallback: scene_tags`.") from e
    return open_clip


# --------------------------------------------------------------------------------------------
# Encoders
# --------------------------------------------------------------------------------------------

class ClipEnvironmentEncoder:
    """CLIP zero-shot environment encoder (SPEC §4).

    ``model_name``/``pretrained``: an open_clip architecture and weights tag (the paper's
    ``ViT-B-32``/``openai`` by default; the tag downloads once when online, into ``cache_dir`` or
    the Hugging Face cache). ``checkpoint``: a local weights file instead of the download (the
    ``pretrained`` tag then only says which weights it holds, for QuickGELU and normalisation).
    ``quick_gelu``: override the activation (default: what the tag was trained with).
    ``prompts``/``thresholds``: see :data:`CATEGORY_PROMPTS` / :data:`DEFAULT_THRESHOLDS`.
    ``batch_size``: images per forward pass in :meth:`describe_many`. ``cache_size``: number of
    frames (keyed by the file's sha256) whose description is kept in memory.
    ``connect_timeout``: seconds the offline check may take before giving up.

    Offline and without cached weights it raises :class:`EnvironmentEncoderUnavailable` within
    about ``connect_timeout`` seconds (immediately when ``HF_HUB_OFFLINE=1``).
    """

    def __init__(self, model_name: str = "ViT-B-32", pretrained: str | None = "openai", *,
                 checkpoint: str | Path | None = None, device: str = "cpu",
                 cache_dir: str | Path | None = None, batch_size: int = 8,
                 prompts: Mapping[str, Mapping[str, str]] | None = None,
                 thresholds: Mapping[str, float] | None = None, quick_gelu: bool | None = None,
                 cache_size: int = 1024, connect_timeout: float = 3.0) -> None:
        open_clip = _import_open_clip()
        prompts_ = _check_prompts(prompts if prompts is not None else CATEGORY_PROMPTS)
        thresholds_ = _check_thresholds(thresholds)
        cdir = str(Path(cache_dir).expanduser()) if cache_dir is not None else None
        weights, pcfg = _resolve_weights(model_name, pretrained, checkpoint, cdir, connect_timeout)
        qg = bool(pcfg.get("quick_gelu", False)) if quick_gelu is None else bool(quick_gelu)
        model, _, preprocess = open_clip.create_model_and_transforms(
            model_name, pretrained=weights, device=device, force_quick_gelu=qg,
            image_mean=pcfg.get("mean"), image_std=pcfg.get("std"),
            image_interpolation=pcfg.get("interpolation"),
            image_resize_mode=pcfg.get("resize_mode"), cache_dir=cdir)
        tokenizer = open_clip.get_tokenizer(model_name, cache_dir=cdir)
        shown = str(checkpoint) if checkpoint is not None else str(pretrained)
        self._setup(model=model, preprocess=preprocess, tokenizer=tokenizer,
                    source=f"clip:{model_name}/{shown}", device=device, batch_size=batch_size,
                    prompts=prompts_, thresholds=thresholds_, cache_size=cache_size)
        self.model_name = model_name
        self.pretrained = pretrained
        self.checkpoint = str(checkpoint) if checkpoint is not None else None
        self.weights_file = weights

    @classmethod
    def from_config(cls, model_cfg: Mapping[str, Any], *, seed: int = 0, device: str = "cpu",
                    batch_size: int = 8, prompts: Mapping[str, Mapping[str, str]] | None = None,
                    thresholds: Mapping[str, float] | None = None, cache_size: int = 1024,
                    name: str = "custom", checkpoint: str | Path | None = None) -> "ClipEnvironmentEncoder":
        """A CLIP of a custom architecture, randomly initialised from ``seed`` (or ``checkpoint``).

        ``model_cfg`` is an open_clip model config (``embed_dim``, ``vision_cfg``, ``text_cfg``,
        optionally ``quick_gelu``, ``custom_text``), e.g. the tiny test model
        ``{"embed_dim": 32, "vision_cfg": {"image_size": 64, "layers": 1, "width": 32,
        "patch_size": 16, "head_width": 16}, "text_cfg": {"context_length": 77,
        "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}``. The text uses open_clip's
        CLIP BPE tokenizer (vocab 49408); images are resized/cropped to ``vision_cfg.image_size``
        with the OpenAI mean/std (override with ``model_cfg["preprocess_cfg"]`` = ``{"mean",
        "std"}``). Random weights give meaningless but deterministic labels — for tests and
        plumbing. The global torch RNG is left untouched.
        """
        open_clip = _import_open_clip()
        import torch

        cfg = deepcopy(dict(model_cfg))
        pp = dict(cfg.pop("preprocess_cfg", {}) or {})
        text_cfg = dict(cfg.get("text_cfg", {}))
        if "hf_tokenizer_name" in text_cfg or "hf_model_name" in text_cfg:
            raise ValueError("from_config supports open_clip's native text tower (CLIP BPE tokenizer) only")
        ctx = int(text_cfg.get("context_length", 77))
        if int(text_cfg.get("vocab_size", 49408)) < 49408:
            raise ValueError("text_cfg.vocab_size must be at least 49408 (the CLIP BPE vocabulary)")
        custom_text = bool(cfg.pop("custom_text", False))
        klass = open_clip.CustomTextCLIP if custom_text else open_clip.CLIP
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = klass(**cfg)
        if checkpoint is not None:
            path = Path(checkpoint).expanduser()
            if not path.is_file():
                raise EnvironmentEncoderUnavailable(f"CLIP checkpoint not found: {path} (no such file)")
            open_clip.load_checkpoint(model, str(path), strict=True)
        model = model.to(device)
        preprocess = open_clip.image_transform(model.visual.image_size, is_train=False,
                                               mean=pp.get("mean"), std=pp.get("std"))
        tokenizer = open_clip.SimpleTokenizer(context_length=ctx)
        self = cls.__new__(cls)
        shown = str(checkpoint) if checkpoint is not None else f"random(seed={seed})"
        self._setup(model=model, preprocess=preprocess, tokenizer=tokenizer,
                    source=f"clip:{name}/{shown}", device=device, batch_size=batch_size,
                    prompts=_check_prompts(prompts if prompts is not None else CATEGORY_PROMPTS),
                    thresholds=_check_thresholds(thresholds), cache_size=cache_size)
        self.model_name = name
        self.pretrained = None
        self.checkpoint = str(checkpoint) if checkpoint is not None else None
        self.weights_file = self.checkpoint
        return self

    # -- shared setup -------------------------------------------------------------------------

    def _setup(self, *, model, preprocess, tokenizer, source: str, device: str, batch_size: int,
               prompts: dict[str, dict[str, str]], thresholds: dict[str, float],
               cache_size: int) -> None:
        import torch

        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        self.model = model.eval()
        self.preprocess = preprocess
        self.tokenizer = tokenizer
        self.source = source
        self.device = device
        self.batch_size = int(batch_size)
        self.prompts = prompts
        self.thresholds = thresholds
        self.cache_size = int(cache_size)
        self.fell_back = False
        self.fallback_reason: str | None = None
        self._cache: OrderedDict[str, EnvironmentDescription] = OrderedDict()
        self.cache_hits = 0
        self.cache_misses = 0
        self.n_images_encoded = 0  # images through the vision tower since construction
        texts = [t for c in CATEGORIES for t in prompts[c].values()]
        with torch.inference_mode():
            tokens = tokenizer(texts).to(device)
            feats = model.encode_text(tokens)
            feats = torch.nn.functional.normalize(feats.float(), dim=-1)
            self._logit_scale = float(model.logit_scale.exp().float().mean())
        self._text_feats: dict[str, Any] = {}
        i = 0
        for c in CATEGORIES:
            n = len(prompts[c])
            self._text_feats[c] = feats[i:i + n]
            i += n

    @property
    def manifest_note(self) -> str:
        """What the run manifest says about E_t."""
        return f"E_t from CLIP ({self.source})"

    @property
    def logit_scale(self) -> float:
        """exp(logit_scale) of the model, the factor on the cosine similarities."""
        return self._logit_scale

    # -- encoding -----------------------------------------------------------------------------

    def _score_batch(self, images) -> list[dict[str, dict[str, float]]]:
        import torch

        with torch.inference_mode():
            x = torch.stack([self.preprocess(im) for im in images]).to(self.device)
            f = self.model.encode_image(x)
            self.n_images_encoded += len(images)
            f = torch.nn.functional.normalize(f.float(), dim=-1)
            out: list[dict[str, dict[str, float]]] = [{} for _ in images]
            for c in CATEGORIES:
                p = torch.softmax(self._logit_scale * f @ self._text_feats[c].T, dim=-1).cpu()
                labels = list(self.prompts[c])
                for j in range(len(images)):
                    out[j][c] = {lab: float(p[j, k]) for k, lab in enumerate(labels)}
        return out

    def _remember(self, key: str, desc: EnvironmentDescription) -> None:
        if self.cache_size <= 0:
            return
        self._cache[key] = desc
        self._cache.move_to_end(key)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)

    def describe_many(self, image_paths: Iterable[str | Path],
                      scene: Any = None) -> list[EnvironmentDescription]:
        """E_t for each image, in order; uncached frames are encoded ``batch_size`` at a time.

        Frames are keyed by the sha256 of the file's bytes: a frame seen before (or twice in the
        list) is encoded once. ``scene`` is accepted for interface symmetry and ignored.
        """
        from PIL import Image

        paths = [Path(p) for p in image_paths]
        keys: list[str] = []
        todo: dict[str, bytes] = {}
        known: dict[str, EnvironmentDescription] = {}
        for p in paths:
            data = p.read_bytes()
            k = hashlib.sha256(data).hexdigest()
            keys.append(k)
            if k in self._cache:
                self._cache.move_to_end(k)
                known[k] = self._cache[k]
            elif k not in todo:
                todo[k] = data
        fresh: dict[str, EnvironmentDescription] = {}
        items = list(todo.items())
        for b in range(0, len(items), self.batch_size):
            chunk = items[b:b + self.batch_size]
            images = []
            for _, data in chunk:
                with Image.open(io.BytesIO(data)) as im:
                    images.append(im.convert("RGB"))
            for (k, _), sc in zip(chunk, self._score_batch(images)):
                fresh[k] = describe_from_scores(sc, source=self.source, thresholds=self.thresholds)
        out = []
        seen: set[str] = set()
        for k in keys:
            if k in fresh and k not in seen:
                self.cache_misses += 1
                self._remember(k, fresh[k])
            else:
                self.cache_hits += 1
            seen.add(k)
            out.append(fresh[k] if k in fresh else known[k])
        return out

    def describe(self, image_path: str | Path, scene: Any = None) -> EnvironmentDescription:
        """E_t of one camera frame (``scene`` is ignored: CLIP sees only the image)."""
        return self.describe_many([image_path])[0]

    def cache_info(self) -> dict[str, int]:
        return {"hits": self.cache_hits, "misses": self.cache_misses, "size": len(self._cache),
                "max_size": self.cache_size, "images_encoded": self.n_images_encoded}

    def clear_cache(self) -> None:
        self._cache.clear()


class SceneTagsEncoder:
    """E_t rendered from the scene's ground-truth tags, no model (``source="scene_tags"``).

    Weather rainy/clear from ``tags.rain``; lighting night/daytime from ``tags.night``; road type
    "parking lot" when ``tags.parking_lot`` else "urban road"; road conditions ("wet and
    slippery",) when it rains; no obstacles. Scores give 1.0 to each rendered label.
    """

    source = "scene_tags"
    needs_image = False  # E_t from the tags: a step without a camera frame still has one

    def __init__(self) -> None:
        self.fell_back = False  # set by make_environment_encoder when CLIP was unavailable
        self.fallback_reason: str | None = None

    @property
    def manifest_note(self) -> str:
        if self.fell_back:
            # the first sentence says why; the how-to-fix text is in the run's log
            reason = (self.fallback_reason or "").split(". Provide")[0].strip().rstrip(".")
            return f"E_t from scene tags (CLIP unavailable: {reason})"
        return "E_t from scene tags"

    @staticmethod
    def from_tags(tags: SceneTags) -> EnvironmentDescription:
        weather = "rainy" if tags.rain else "clear"
        lighting = "night" if tags.night else "daytime"
        road_type = "parking lot" if tags.parking_lot else "urban road"
        conditions = ("wet and slippery",) if tags.rain else ()
        scores = {"weather": {weather: 1.0}, "lighting": {lighting: 1.0},
                  "road_type": {road_type: 1.0}, "road_condition": {c: 1.0 for c in conditions},
                  "obstacles": {}}
        return EnvironmentDescription(weather=weather, lighting=lighting, road_type=road_type,
                                      road_conditions=conditions, obstacles=(), scores=scores,
                                      source="scene_tags")

    def describe(self, image_path: str | Path | None = None,
                 scene: Any = None) -> EnvironmentDescription:
        """E_t of ``scene`` (a :class:`~vlmmpc.types.Scene`, anything with ``.tags``, or a
        :class:`~vlmmpc.types.SceneTags`); ``image_path`` is ignored."""
        if scene is None:
            raise ValueError("SceneTagsEncoder.describe needs the scene (its tags are the description)")
        tags = scene if isinstance(scene, SceneTags) else getattr(scene, "tags", None)
        if not isinstance(tags, SceneTags):
            raise TypeError(f"expected a Scene or SceneTags, got {type(scene).__name__}")
        return self.from_tags(tags)

    def describe_many(self, image_paths: Sequence[str | Path | None],
                      scene: Any = None) -> list[EnvironmentDescription]:
        return [self.describe(p, scene) for p in image_paths]


EnvironmentEncoder = ClipEnvironmentEncoder | SceneTagsEncoder


def make_environment_encoder(kind: Literal["clip", "scene_tags"] = "clip", *,
                             fallback: Literal["none", "scene_tags"] = "none",
                             **clip_kwargs: Any) -> ClipEnvironmentEncoder | SceneTagsEncoder:
    """The configured E_t encoder.

    ``kind="clip"``: :class:`ClipEnvironmentEncoder` (``clip_kwargs`` go to its constructor, or
    to :meth:`ClipEnvironmentEncoder.from_config` when they hold ``model_cfg``). When CLIP is
    unavailable (:class:`EnvironmentEncoderUnavailable`) and ``fallback="scene_tags"``, returns a
    :class:`SceneTagsEncoder` with ``fell_back=True`` and ``fallback_reason`` set (its
    ``manifest_note`` says "E_t from scene tags ..."); with ``fallback="none"`` it re-raises.
    ``kind="scene_tags"``: the tag encoder directly.
    """
    fallback = "none" if fallback in (None, False) else fallback
    if fallback not in ("none", "scene_tags"):
        raise ValueError(f"fallback must be 'none' or 'scene_tags', got {fallback!r}")
    if kind == "scene_tags":
        if clip_kwargs:
            raise ValueError(f"kind='scene_tags' takes no CLIP options, got {sorted(clip_kwargs)}")
        return SceneTagsEncoder()
    if kind != "clip":
        raise ValueError(f"kind must be 'clip' or 'scene_tags', got {kind!r}")
    try:
        if "model_cfg" in clip_kwargs:
            kw = dict(clip_kwargs)
            return ClipEnvironmentEncoder.from_config(kw.pop("model_cfg"), **kw)
        return ClipEnvironmentEncoder(**clip_kwargs)
    except EnvironmentEncoderUnavailable as e:
        if fallback != "scene_tags":
            raise
        log.warning("CLIP environment encoder unavailable, E_t from scene tags: %s", e)
        enc = SceneTagsEncoder()
        enc.fell_back = True
        enc.fallback_reason = str(e)
        return enc


__all__ = ["ALWAYS_OUTPUT", "CATEGORIES", "CATEGORY_PROMPTS", "DEFAULT_THRESHOLDS",
           "ClipEnvironmentEncoder", "EnvironmentDescription", "EnvironmentEncoder",
           "EnvironmentEncoderUnavailable", "SceneTagsEncoder", "describe_from_scores",
           "make_environment_encoder"]

"""Attention to the image (paper §3.3.3, Fig. 10): per-token image-attention share and maps.

The core is pure NumPy and is tested on planted attention patterns: the ``hf`` backend
(:mod:`vlmmpc.vlm.hf`) only collects the attention rows at run time and hands them to
:func:`reduce_rows` / :func:`attention_record`; ``vlmmpc explain`` reads the stored record back
and calls :func:`phrase_tokens`, :func:`image_maps` and :func:`overlay`.

Definitions (one call, one image):

- *attention row* of generated token ``t``: the softmax weights of the query that *produces*
  token ``t`` (the last prompt position for ``t = 0``, token ``t − 1`` after that) over every
  earlier position, averaged over the heads and then over the layers of the language model. A
  row sums to 1.
- *image share* of token ``t``: the part of its row on the image-token span (the positions of
  the processor-expanded image placeholder in ``input_ids``); *prompt-text share*: on the other
  prompt positions (system, user text, BOS, chat-template tokens); *generated share*: on the
  tokens generated before ``t``. The three sum to 1; ``text = prompt_text + generated = 1 −
  image``. Fig. 10 of the paper plots the image share per token.
- *image layout* (where each image token sits on the frame). Supported:

  - ``llava_next`` (LLaVA-NeXT / LLaVA-1.6 ``anyres``): ``base_side²`` tokens of the base image
    (the whole frame resized to the vision tower's square input), then the high-resolution
    tiles stitched into one ``rows × cols`` grid (after the processor's un-padding, which keeps
    only the part covering the frame), row-major with one *newline* token after every row —
    ``base_side² + rows·(cols + 1)`` tokens in all. The counts come from the processor's own
    arithmetic (``select_best_resolution``, ``_get_unpadded_features``), and a record whose span
    length does not match them gets no map (shares still computed).
  - ``square`` (LLaVA-1.5 style): one ``side × side`` grid.
  - anything else (Qwen-VL's ``grid_thw`` merges, several images, video): shares only; the
    ``layout`` is ``{"kind": "unknown"}`` and :func:`image_maps` refuses.

- *relative attention* (optional, ``vlm.attention_relative``): the image attention of a phrase
  divided by the image attention of a *generic* prompt on the same image ("Write a general
  description of the image."), each first normalised to sum 1 over the image tokens. Raw
  attention localises poorly — a few image tokens act as attention sinks and get high weight
  whatever the question — and the ratio cancels much of that (Zhang et al., 2025, "MLLMs know
  where to look"). It is a heuristic, not a calibrated saliency measure.

Known limitations: raw attention is not an explanation (it localises poorly and ignores the
value vectors and the MLP paths); the paper's combination with the vision encoder's own
attention is not reproduced here (the LLM's attention over image tokens is mapped directly).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: The generic prompt of relative attention (its attention over the image is the divisor).
GENERIC_PROMPT = "Write a general description of the image."
RECORD_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Image span and layout
# ---------------------------------------------------------------------------------------------


def image_span(input_ids: Sequence[int], image_token_id: int) -> tuple[int, int] | None:
    """``(start, end)`` (end exclusive) of the image-token positions in ``input_ids``, or None
    when there are none. Raises ``ValueError`` when they are not one contiguous run (several
    images, or a processor that interleaves other tokens: not supported)."""
    ids = np.asarray(input_ids).reshape(-1)
    pos = np.flatnonzero(ids == int(image_token_id))
    if pos.size == 0:
        return None
    start, end = int(pos[0]), int(pos[-1]) + 1
    if end - start != pos.size:
        raise ValueError(f"the {pos.size} image tokens are not contiguous (positions {start}…{end - 1}): "
                         "several images or an interleaving processor are not supported")
    return start, end


def llava_next_layout(base_side: int, rows: int, cols: int) -> dict:
    """The LLaVA-NeXT image-token layout (see the module docstring)."""
    return {"kind": "llava_next", "base_side": int(base_side), "rows": int(rows), "cols": int(cols),
            "n_tokens": int(base_side) ** 2 + int(rows) * (int(cols) + 1)}


def square_layout(side: int) -> dict:
    return {"kind": "square", "side": int(side), "n_tokens": int(side) ** 2}


def layout_indices(layout: dict) -> dict[str, np.ndarray]:
    """Index grids into the image span: ``base`` (side × side) and, for LLaVA-NeXT,
    ``highres`` (rows × cols) and ``newline`` (rows,)."""
    kind = layout.get("kind")
    if kind == "square":
        s = layout["side"]
        return {"base": np.arange(s * s).reshape(s, s)}
    if kind == "llava_next":
        b, r, c = layout["base_side"], layout["rows"], layout["cols"]
        hi = b * b + np.arange(r * (c + 1)).reshape(r, c + 1)
        return {"base": np.arange(b * b).reshape(b, b), "highres": hi[:, :c], "newline": hi[:, c]}
    raise ValueError(f"no patch grid for image layout {layout!r} (supported: llava_next, square)")


def llava_next_layout_of(processor: Any, model_config: Any, image_size_hw: tuple[int, int]) -> dict:
    """The layout of one image of height × width ``image_size_hw`` under a LLaVA-NeXT
    processor and model config, from the processor's own arithmetic."""
    from transformers.image_processing_utils import select_best_resolution

    vc = model_config.vision_config
    side = int(vc.image_size) // int(vc.patch_size)
    ip = processor.image_processor
    size = ip.size
    edge = size.get("shortest_edge") if isinstance(size, dict) else getattr(size, "shortest_edge", None)
    if edge is None:
        edge = min(size["height"], size["width"]) if isinstance(size, dict) else min(size.height, size.width)
    h, w = int(image_size_hw[0]), int(image_size_hw[1])
    pinpoints = getattr(model_config, "image_grid_pinpoints", None) or ip.image_grid_pinpoints
    best_h, best_w = select_best_resolution([h, w], pinpoints)
    ph = pw = int(edge) // int(processor.patch_size)
    unpadded, newline = processor._get_unpadded_features(h, w, ph, pw, best_h // int(edge), best_w // int(edge))
    rows = int(newline)
    return llava_next_layout(side, rows, int(unpadded) // rows)


# ---------------------------------------------------------------------------------------------
# Rows → shares
# ---------------------------------------------------------------------------------------------


def reduce_rows(step_attentions: Sequence[Sequence[Any]], n_prompt: int) -> np.ndarray:
    """Attention rows of the generated tokens from ``generate(..., output_attentions=True)``:
    ``step_attentions[t][layer]`` has shape ``(batch=1, heads, q, k)`` (``q`` the prompt length
    at ``t = 0``, 1 after); the last query row of each, averaged over heads and layers, padded
    with zeros to ``n_prompt + T`` columns. Returns ``(T, n_prompt + T)`` float64. Accepts
    tensors or arrays."""
    T = len(step_attentions)
    out = np.zeros((T, n_prompt + T))
    for t, layers in enumerate(step_attentions):
        acc = None
        for a in layers:
            a = a.detach().float().cpu().numpy() if hasattr(a, "detach") else np.asarray(a, dtype=float)
            row = a[0, :, -1, :].mean(axis=0)
            acc = row if acc is None else acc + row
        row = acc / len(layers)
        k = min(row.shape[-1], n_prompt + T)
        out[t, :k] = row[:k]
    return out


def token_shares(rows: np.ndarray, n_prompt: int, span: tuple[int, int] | None) -> dict[str, np.ndarray]:
    """``image``, ``prompt_text``, ``generated`` and ``text`` shares per generated token (each
    row normalised to sum 1 first; a zero row gives zeros). ``span``: the image tokens
    (None: no image, image share 0)."""
    rows = np.asarray(rows, dtype=float)
    tot = rows.sum(axis=1, keepdims=True)
    r = np.divide(rows, tot, out=np.zeros_like(rows), where=tot > 0)
    prompt = r[:, :n_prompt].sum(axis=1)
    gen = r[:, n_prompt:].sum(axis=1)
    img = r[:, span[0]:span[1]].sum(axis=1) if span is not None else np.zeros(len(r))
    img, text_p = np.clip(img, 0.0, 1.0), np.clip(prompt - img, 0.0, 1.0)  # rounding only
    return {"image": img, "prompt_text": text_p, "generated": gen, "text": text_p + gen}


def attention_record(rows: np.ndarray, n_prompt: int, span: tuple[int, int] | None, *, token_ids: Sequence[int],
                     token_text: Sequence[str], layout: dict | None = None,
                     generic_image: np.ndarray | None = None, **meta) -> dict:
    """What is stored per call (``attention/<key>.npz``): the per-token shares, the image
    part of every row (``image_attn``, T × n_image, raw weights), the tokens with their
    character offsets in the decoded answer, the layout and optional generic-prompt image
    attention; ``meta`` (model, image path, answer...) as JSON."""
    sh = token_shares(rows, n_prompt, span)
    img = rows[:, span[0]:span[1]] if span is not None else np.zeros((len(rows), 0))
    starts, ends, pos = [], [], 0
    for piece in token_text:
        starts.append(pos)
        pos += len(piece)
        ends.append(pos)
    rec = {"version": np.array(RECORD_VERSION), "share_image": sh["image"], "share_prompt_text": sh["prompt_text"],
           "share_generated": sh["generated"], "image_attn": img.astype(np.float32),
           "token_ids": np.asarray(token_ids, dtype=np.int64), "token_text": np.array(list(token_text), dtype=object),
           "token_start": np.array(starts, dtype=np.int64), "token_end": np.array(ends, dtype=np.int64),
           "n_prompt": np.array(n_prompt), "image_span": np.array(span if span is not None else (-1, -1)),
           "layout": np.array(json.dumps(layout or {"kind": "none" if span is None else "unknown"})),
           "meta": np.array(json.dumps(meta, default=str))}
    if generic_image is not None:
        rec["generic_image"] = np.asarray(generic_image, dtype=np.float32)
    return rec


def save_record(path: str | Path, rec: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **{k: (v.astype(str) if getattr(v, "dtype", None) == object else v)
                                for k, v in rec.items()})
    tmp.replace(path)
    return path


def load_record(path: str | Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        rec = {k: z[k] for k in z.files}
    rec["layout"] = json.loads(str(rec["layout"]))
    rec["meta"] = json.loads(str(rec["meta"]))
    rec["token_text"] = [str(x) for x in rec["token_text"]]
    span = tuple(int(x) for x in rec["image_span"])
    rec["image_span"] = None if span[0] < 0 else span
    return rec


def record_key(prompt_sha256: str, image_sha256: str | None) -> str:
    """File stem of a call's record: the prompt hash (system + user, as in calls.csv) and the
    image hash ("text" without an image)."""
    img = (image_sha256 or "")[:16] or "text"
    return f"{prompt_sha256[:32]}-{img}"


def shares_table(rec: dict):
    """Per-token CSV rows (pandas DataFrame): index, token, image / prompt-text / generated /
    text shares."""
    import pandas as pd

    img = rec["share_image"]
    return pd.DataFrame({"token_index": np.arange(len(img)), "token": rec["token_text"], "image": img,
                         "prompt_text": rec["share_prompt_text"], "generated": rec["share_generated"],
                         "text": rec["share_prompt_text"] + rec["share_generated"]})


# ---------------------------------------------------------------------------------------------
# Phrases → maps
# ---------------------------------------------------------------------------------------------


def phrase_tokens(answer: str, starts: Sequence[int], ends: Sequence[int], phrase: str,
                  occurrence: int = 0) -> list[int]:
    """Indices of the generated tokens overlapping the ``occurrence``-th (0-based)
    case-insensitive occurrence of ``phrase`` in ``answer`` (the concatenated token texts);
    [] when it does not occur."""
    hits = [m.start() for m in re.finditer(re.escape(phrase.lower()), answer.lower())]
    if occurrence >= len(hits):
        return []
    a, b = hits[occurrence], hits[occurrence] + len(phrase)
    return [i for i, (s, e) in enumerate(zip(starts, ends)) if s < b and e > a and e > s]


def phrase_vector(rec: dict, tokens: Sequence[int], *, relative: bool = False, eps: float = 1e-6) -> np.ndarray:
    """Image-token attention of a phrase: the mean of its tokens' image rows, normalised to
    sum 1 over the image tokens; ``relative``: divided by the generic prompt's (also
    normalised), then normalised again."""
    if not len(tokens):
        raise ValueError("the phrase has no tokens")
    v = np.asarray(rec["image_attn"], dtype=float)[list(tokens)].mean(axis=0)
    v = v / v.sum() if v.sum() > 0 else v
    if relative:
        g = rec.get("generic_image")
        if g is None:
            raise ValueError("this record has no generic-prompt attention: run with vlm.attention_relative: true")
        g = np.asarray(g, dtype=float)
        g = g / g.sum() if g.sum() > 0 else g
        v = v / (g + eps)
        v = v / v.sum() if v.sum() > 0 else v
    return v


def image_maps(vec: np.ndarray, layout: dict) -> dict[str, np.ndarray]:
    """The image-token vector on its patch grids: ``base`` (side × side) and ``highres``
    (rows × cols, LLaVA-NeXT); the newline tokens are left out (their weight is reported as
    ``newline_share``, a 0-d array)."""
    vec = np.asarray(vec, dtype=float)
    if vec.shape[-1] != layout.get("n_tokens", -1):
        raise ValueError(f"{vec.shape[-1]} image tokens, but the layout {layout!r} has {layout.get('n_tokens')}")
    idx = layout_indices(layout)
    out = {k: vec[v] for k, v in idx.items() if k != "newline"}
    if "newline" in idx:
        out["newline_share"] = np.array(vec[idx["newline"]].sum() / max(vec.sum(), 1e-12))
    return out


def upsample(grid: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of a 2-D grid to height × width (each cell covers an equal part of the
    frame), via PIL in float mode."""
    from PIL import Image

    g = np.asarray(grid, dtype=np.float32)
    im = Image.fromarray(g, mode="F").resize((int(size_hw[1]), int(size_hw[0])), Image.BILINEAR)
    return np.asarray(im, dtype=float)


def combined_map(maps: dict[str, np.ndarray], size_hw: tuple[int, int]) -> np.ndarray:
    """The base and high-resolution grids upsampled to the frame, each scaled to [0, 1], and
    averaged (the high-resolution grid alone when there is no base... both always exist for
    LLaVA-NeXT; a square layout has only ``base``)."""
    parts = []
    for k in ("base", "highres"):
        if k in maps:
            m = upsample(maps[k], size_hw)
            lo, hi = float(m.min()), float(m.max())
            parts.append((m - lo) / (hi - lo) if hi > lo else np.zeros_like(m))
    return np.mean(parts, axis=0)


def overlay(frame: str | Path | None, heat: np.ndarray, path: str | Path, *, title: str = "") -> Path:
    """PNG: the camera frame with ``heat`` (frame-sized, [0, 1]) over it (a blank frame when
    the image is missing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 8 * heat.shape[0] / max(heat.shape[1], 1) + 0.6))
    if frame is not None and Path(frame).is_file():
        from PIL import Image

        with Image.open(frame) as im:
            ax.imshow(np.asarray(im.convert("RGB").resize((heat.shape[1], heat.shape[0]))))
    ax.imshow(heat, cmap="jet", alpha=0.45, vmin=0, vmax=1)
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_shares(rec: dict, path: str | Path, *, title: str = "") -> Path:
    """The Fig. 10 line plot: image-attention share per generated token."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = rec["share_image"]
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(np.arange(len(img)), img, lw=1.2, color="tab:blue")
    ax.set_xlabel("generated token")
    ax.set_ylabel("attention share on the image")
    ax.set_ylim(0, max(0.05, float(np.max(img)) * 1.1 if len(img) else 1.0))
    ax.set_title(title or "Fig. 10 — attention to the image per generated token", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# vlmmpc explain: find a call's record and write its outputs
# ---------------------------------------------------------------------------------------------


def default_attention_dir() -> Path:
    """Where the ``hf`` backend writes records when ``vlm.attention_dir`` is ``default``: next to
    the response cache (``$VLMMPC_CACHE/attention`` or ``~/.cache/vlmmpc/attention``)."""
    from vlmmpc.data.cache import default_cache_dir

    return default_cache_dir().parent / "attention"


def _made_calls(run_dir: Path):
    import pandas as pd

    p = Path(run_dir) / "calls.csv"
    if not p.is_file():
        raise FileNotFoundError(f"{p} does not exist: the run has no upper-layer calls")
    calls = pd.read_csv(p, keep_default_na=False, low_memory=False)
    if "skipped" in calls:
        calls = calls[calls["skipped"].astype(str) == ""]
    return calls.reset_index(drop=True)


def search_dirs(run_dir: Path, extra: Sequence[Path] = ()) -> list[Path]:
    """Where records are looked for: ``RUN_DIR/attention``, the extra folders, each
    controller's ``vlm.attention_dir`` from the manifest, and the default folder."""
    run_dir = Path(run_dir)
    dirs = [run_dir / "attention", *map(Path, extra)]
    man = run_dir / "manifest.json"
    if man.is_file():
        try:
            cfg = json.loads(man.read_text()).get("config") or {}
            vals = [(cfg.get("vlm") or {}).get("attention_dir")]
            vals += [(c.get("vlm") or {}).get("attention_dir") for c in cfg.get("controllers") or []]
            dirs += [Path(v) for v in vals if v and v not in ("default",)]
        except (json.JSONDecodeError, AttributeError):
            pass
    dirs.append(default_attention_dir())
    seen, out = set(), []
    for d in dirs:
        if str(d) not in seen:
            seen.add(str(d))
            out.append(d)
    return out


def find_record(run_dir: Path, call: int, *, extra: Sequence[Path] = ()) -> tuple[dict, Path, Any]:
    """(record, its path, the calls.csv row) of call ``call`` (0-based row among the calls
    made, in calls.csv order)."""
    calls = _made_calls(run_dir)
    if not 0 <= call < len(calls):
        raise IndexError(f"--call {call}: the run has {len(calls)} upper-layer calls (0…{len(calls) - 1})")
    row = calls.iloc[call]
    key = record_key(str(row.get("prompt_sha256", "")), str(row.get("image_sha256", "")))
    for d in search_dirs(run_dir, extra):
        p = d / f"{key}.npz"
        if p.is_file():
            return load_record(p), p, row
    where = ", ".join(str(d) for d in search_dirs(run_dir, extra))
    raise FileNotFoundError(
        f"no attention record for call {call} ({row.get('scene_name')} · {row.get('controller')} · call "
        f"{row.get('call_index')}; key {key}) in {where}. Attention is recorded only by the hf backend with "
        "vlm.attention: true, and only for calls the model answered (not the response cache): re-run with "
        "`--set vlm.attention=true --set vlm.cache=none`")


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:40] or "phrase"


def explain_call(run_dir: Path, call: int, phrases: Sequence[str] = (), *, relative: bool = False,
                 out_dir: Path | None = None, extra: Sequence[Path] = ()) -> dict:
    """Write ``call<K>_shares.csv``, ``call<K>_fig10.png`` and one overlay per phrase
    (``call<K>_<phrase>.png``) under ``out_dir`` (default ``RUN_DIR/attention``). Returns
    what was written and, per phrase, its tokens (or why there is no map)."""
    rec, path, row = find_record(run_dir, call, extra=extra)
    out_dir = Path(out_dir) if out_dir is not None else Path(run_dir) / "attention"
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"call{call}"
    tab = shares_table(rec)
    tab.to_csv(out_dir / f"{stem}_shares.csv", index=False)
    label = f"{row.get('scene_name')} · {row.get('controller')} · call {row.get('call_index')}"
    fig = plot_shares(rec, out_dir / f"{stem}_fig10.png",
                      title=f"Fig. 10 — attention to the image per token ({label})")
    answer = "".join(rec["token_text"])
    result: dict = {"record": path, "shares_csv": out_dir / f"{stem}_shares.csv", "fig10": fig,
                    "mean_image_share": float(np.mean(rec["share_image"])) if len(rec["share_image"]) else 0.0,
                    "phrases": {}}
    meta = rec["meta"]
    frame = meta.get("image")
    size = meta.get("image_size_hw")
    for ph in phrases:
        toks = phrase_tokens(answer, rec["token_start"], rec["token_end"], ph)
        if not toks:
            result["phrases"][ph] = {"error": f"{ph!r} does not occur in the answer"}
            continue
        if rec["image_span"] is None or rec["layout"].get("kind") not in ("llava_next", "square"):
            result["phrases"][ph] = {"tokens": toks, "error": f"no patch grid for layout {rec['layout']}"}
            continue
        vec = phrase_vector(rec, toks, relative=relative)
        maps = image_maps(vec, rec["layout"])
        heat = combined_map(maps, tuple(size) if size else (336, 336))
        p = overlay(frame, heat, out_dir / f"{stem}_{_slug(ph)}{'_relative' if relative else ''}.png",
                    title=f"“{ph}” — {'relative ' if relative else ''}attention ({label})")
        result["phrases"][ph] = {"tokens": toks, "overlay": p,
                                 "image_share": float(np.mean(rec["share_image"][toks]))}
    return result


def explain_all(run_dir: Path, *, out_dir: Path | None = None, extra: Sequence[Path] = ()) -> list[dict]:
    """Shares CSV and Fig. 10 plot of every call that has a record; calls without one are
    listed with ``error``."""
    out = []
    for k in range(len(_made_calls(run_dir))):
        try:
            out.append({"call": k, **explain_call(run_dir, k, out_dir=out_dir, extra=extra)})
        except FileNotFoundError as exc:
            out.append({"call": k, "error": str(exc)})
    return out


def attention_wanted(manifest: dict) -> bool:
    """Whether the run recorded attention (``vlm.attention`` in its config or a controller's)."""
    cfg = (manifest or {}).get("config") or {}
    sections = [cfg.get("vlm") or {}] + [(c.get("vlm") or {}) for c in cfg.get("controllers") or [] if isinstance(c, dict)]
    return any(bool(v.get("attention") or v.get("attention_relative")) for v in sections if isinstance(v, dict))


def attention_section(run_dir: Path, manifest: dict, *, max_figures: int = 4, head_tokens: int = 50) -> list[str]:
    """The report's "Attention to the image (Fig. 10)" lines for a run with ``vlm.attention``:
    every recorded call's shares CSV and Fig. 10 plot (``RUN_DIR/attention/``), a table of the
    image share over the first ``head_tokens`` generated tokens and after them (the paper: ≈ 14 %
    in the first 50–60 tokens, less later), and the first ``max_figures`` plots. [] for a run
    without attention."""
    if not attention_wanted(manifest):
        return []
    run_dir = Path(run_dir)
    lines = ["## Attention to the image (Fig. 10)", ""]
    try:
        done = explain_all(run_dir)
    except FileNotFoundError as exc:
        return lines + [f"No attention records: {exc}", ""]
    got = [d for d in done if "error" not in d]
    lines.append(f"{len(got)} of {len(done)} calls have an attention record (looked in "
                 f"{', '.join(f'`{d}`' for d in search_dirs(run_dir))}); per call `attention/call<K>_shares.csv` "
                 f"(per generated token: image, prompt_text, generated, text shares) and `attention/call<K>_fig10.png`; "
                 f"`vlmmpc explain {run_dir.name} --call K --phrase \"...\"` maps a phrase onto the frame.")
    if not got:
        return lines + [""]
    calls = _made_calls(run_dir)
    lines += ["", f"| call | scene | controller | t (s) | tokens | image share, first {head_tokens} | after | mean |",
              "|---|---|---|---|---|---|---|---|"]
    import pandas as pd

    for d in got:
        tab = pd.read_csv(d["shares_csv"])
        row = calls.iloc[d["call"]]
        img = tab["image"].to_numpy(float)
        head, tail = img[:head_tokens], img[head_tokens:]
        lines.append(f"| {d['call']} | {row.get('scene_name', '')} | {row.get('controller', '')} | "
                     f"{float(row.get('t', float('nan')) or 0):.1f} | {len(img)} | {head.mean():.3f} | "
                     f"{(f'{tail.mean():.3f}' if len(tail) else '—')} | {img.mean():.3f} |")
    lines.append("")
    for d in got[:max_figures]:
        fig = Path(d["fig10"])
        lines += [f"![Fig. 10, call {d['call']}]({fig.relative_to(run_dir) if fig.is_relative_to(run_dir) else fig})", ""]
    lines += ["Raw attention localises poorly (a known limitation of attention maps); `--relative` divides a "
              "phrase's attention by that of a generic prompt. See docs/explain.md.", ""]
    return lines

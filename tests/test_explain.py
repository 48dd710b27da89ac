"""Attention to the image (vlmmpc.explain): the pure core on planted attention patterns."""

from __future__ import annotations

import numpy as np
import pytest

from vlmmpc import explain as X


def _planted(n_prompt: int, T: int, span: tuple[int, int], img_mass: list[float], *, heads: int = 2,
             layers: int = 3, target: int | None = None):
    """step_attentions as generate returns them: step 0 a (1, H, P, P) prefill, then (1, H, 1, P+t).
    Token t puts ``img_mass[t]`` on the image span (all of it on ``target`` when given, else
    spread evenly), the rest on position 0 (BOS) — identical in every head and layer except
    for a head-antisymmetric perturbation that averages out."""
    steps = []
    for t in range(T):
        k = n_prompt + t
        row = np.zeros(k)
        if target is not None:
            row[span[0] + target] = img_mass[t]
        else:
            row[span[0]:span[1]] = img_mass[t] / (span[1] - span[0])
        row[0] += 1 - img_mass[t]
        layers_ = []
        for _ in range(layers):
            q = n_prompt if t == 0 else 1
            a = np.zeros((1, heads, q, k))
            for h in range(heads):
                pert = np.zeros(k)
                pert[1], pert[2] = (0.01, -0.01) if h % 2 == 0 else (-0.01, 0.01)
                a[0, h, -1] = row + (pert if heads % 2 == 0 else 0)
            layers_.append(a)
        steps.append(layers_)
    return steps


def test_image_span():
    ids = [1, 5, 6, 9, 9, 9, 9, 7]
    assert X.image_span(ids, 9) == (3, 7)
    assert X.image_span(ids, 42) is None
    with pytest.raises(ValueError, match="contiguous"):
        X.image_span([9, 1, 9], 9)


def test_shares_of_planted_rows_sum_to_one():
    span, n_prompt, T = (4, 4 + 52), 70, 6
    mass = [0.14, 0.14, 0.3, 0.02, 0.0, 1.0]
    rows = X.reduce_rows(_planted(n_prompt, T, span, mass), n_prompt)
    assert rows.shape == (T, n_prompt + T)
    assert np.allclose(rows.sum(axis=1), 1.0)
    sh = X.token_shares(rows, n_prompt, span)
    assert np.allclose(sh["image"], mass)
    assert np.allclose(sh["image"] + sh["text"], 1.0)
    assert np.allclose(sh["image"] + sh["prompt_text"] + sh["generated"], 1.0)
    assert ((sh["image"] >= 0) & (sh["image"] <= 1)).all()
    # a span one token off loses the planted mass at its edge
    off = X.token_shares(rows, n_prompt, (span[0] + 1, span[1] + 1))["image"]
    assert (off < np.array(mass) + 1e-12).all() and off[-1] < 1.0
    assert np.allclose(X.token_shares(rows, n_prompt, None)["image"], 0.0)


def test_generated_share():
    n_prompt, T = 5, 3
    rows = np.zeros((T, n_prompt + T))
    rows[0, 0] = 1
    rows[1, n_prompt] = 1          # token 1 looks at token 0
    rows[2, [0, n_prompt + 1]] = 0.5
    sh = X.token_shares(rows, n_prompt, (1, 3))
    assert np.allclose(sh["generated"], [0, 1, 0.5]) and np.allclose(sh["image"], 0)


def test_llava_next_layout_and_maps():
    lay = X.llava_next_layout(4, 4, 8)
    assert lay["n_tokens"] == 16 + 4 * 9
    idx = X.layout_indices(lay)
    assert idx["base"].shape == (4, 4) and idx["highres"].shape == (4, 8) and idx["newline"].tolist() == [24, 33, 42, 51]
    vec = np.zeros(lay["n_tokens"])
    vec[16 + 1 * 9 + 5] = 1.0   # high-res row 1, column 5
    vec[2 * 4 + 3] = 0.5        # base row 2, column 3
    m = X.image_maps(vec, lay)
    assert np.unravel_index(m["highres"].argmax(), m["highres"].shape) == (1, 5)
    assert np.unravel_index(m["base"].argmax(), m["base"].shape) == (2, 3)
    assert float(m["newline_share"]) == 0.0
    heat = X.combined_map(m, (90, 160))
    assert heat.shape == (90, 160) and 0 <= heat.min() and heat.max() <= 1
    r, c = np.unravel_index(heat.argmax(), heat.shape)
    assert 90 / 4 * 1 <= r < 90 / 4 * 2 + 1 and 160 / 8 * 5 - 1 <= c < 160 / 8 * 6 + 1
    with pytest.raises(ValueError):
        X.image_maps(np.zeros(10), lay)
    with pytest.raises(ValueError):
        X.layout_indices({"kind": "unknown"})
    sq = X.square_layout(3)
    assert X.image_maps(np.arange(9.0), sq)["base"][2, 2] == 8


def test_record_roundtrip_phrase_and_relative(tmp_path):
    span, n_prompt = (2, 2 + 52), 60
    text = ["The", " traffic", " light", " is", " red"]
    lay = X.llava_next_layout(4, 4, 8)
    steps = _planted(n_prompt, len(text), span, [0.1, 0.5, 0.5, 0.05, 0.05], target=16 + 9 + 5)
    rows = X.reduce_rows(steps, n_prompt)
    generic = np.ones(52) / 52
    generic[16 + 9 + 5] = 10.0       # the generic prompt also stares at that token: a sink
    generic[3] = 0.0
    rec = X.attention_record(rows, n_prompt, span, token_ids=range(5), token_text=text, layout=lay,
                             generic_image=generic, model="m", image=None, image_size_hw=[90, 160])
    p = X.save_record(tmp_path / "a.npz", rec)
    back = X.load_record(p)
    assert back["layout"] == lay and back["token_text"] == text and back["image_span"] == span
    answer = "".join(back["token_text"])
    toks = X.phrase_tokens(answer, back["token_start"], back["token_end"], "Traffic light")
    assert toks == [1, 2]
    assert X.phrase_tokens(answer, back["token_start"], back["token_end"], "green") == []
    assert X.phrase_tokens(answer, back["token_start"], back["token_end"], "ght i") == [2, 3]
    raw = X.phrase_vector(back, toks)
    assert np.isclose(raw.sum(), 1) and raw.argmax() == 16 + 9 + 5
    # the phrase splits its image attention between the sink and the traffic light (base cell 2,3)
    back["image_attn"][1:3] = 0.0
    back["image_attn"][1:3, 16 + 9 + 5] = 0.3
    back["image_attn"][1:3, 2 * 4 + 3] = 0.2
    assert X.phrase_vector(back, toks).argmax() == 16 + 9 + 5  # raw: the sink wins
    rel = X.phrase_vector(back, toks, relative=True)
    assert np.isclose(rel.sum(), 1) and rel.argmax() == 2 * 4 + 3  # relative: the sink is divided down
    tab = X.shares_table(back)
    assert list(tab.columns) == ["token_index", "token", "image", "prompt_text", "generated", "text"]
    assert np.allclose(tab["image"] + tab["text"], 1.0)
    fig = X.plot_shares(back, tmp_path / "f.png")
    ov = X.overlay(None, X.combined_map(X.image_maps(raw, lay), (90, 160)), tmp_path / "o.png")
    assert fig.stat().st_size > 0 and ov.stat().st_size > 0


def test_record_key():
    assert X.record_key("ab" * 32, "") == "ab" * 16 + "-text"
    assert X.record_key("ab" * 32, "cd" * 32) == "ab" * 16 + "-" + "cd" * 8


def test_attention_config_needs_the_hf_backend():
    from vlmmpc.config import ConfigError, load_config
    from vlmmpc.experiment import RunConfig, VLMSection

    assert VLMSection(backend="hf", model="m", attention=True).attention
    with pytest.raises(ConfigError, match="only by the hf backend"):
        load_config(None, RunConfig, ["vlm.attention=true"])

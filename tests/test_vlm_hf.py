"""The ``hf`` backend (:mod:`vlmmpc.vlm.hf`) on a tiny random LLaVA-NeXT built here.

No download: a LLaVA-NeXT config with a 2-layer CLIP vision tower (32 px, 8 px patches) and a
2-layer Llama text model, a character-level tokenizer made with ``tokenizers`` (printable ASCII
plus ``<s> </s> <unk> <pad> <image>``) and a small Jinja chat template, a
``LlavaNextImageProcessor`` with 32/64 px grid pinpoints, all saved with ``save_pretrained``
and loaded back by the client's real code path (AutoProcessor + AutoModelForImageTextToText).
The model is random, so its answers are gibberish: the tests check the plumbing, not θ. The
end-of-sequence row of the LM head is zeroed so that greedy decoding never stops early (its
logit is 0 while the largest of the ~100 random others is almost surely positive).
"""

from __future__ import annotations

import string
import sys
from pathlib import Path

import pytest

pytest.importorskip("transformers")
pytest.importorskip("torchvision")  # the LLaVA-NeXT image processor of transformers 5

from conftest import AUTHORS_DIR  # noqa: E402

from vlmmpc.vlm.base import (VLMConfigError, VLMRequest, VLMResponse, VLMTimeout,  # noqa: E402
                             VLMUnavailable, ask, ask_theta)
from vlmmpc.vlm.hf import PLAIN_PROMPT, HFVisionClient, finish_reason  # noqa: E402

TEMPLATE = ("{% for m in messages %}{{ m['role'] | upper }}: "
            "{% if m['content'] is string %}{{ m['content'] }}{% else %}{% for c in m['content'] %}"
            "{% if c['type'] == 'image' %}<image>{{ '\\n' }}{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}"
            "{% endfor %}{% endif %}{{ '\\n' }}{% endfor %}{% if add_generation_prompt %}ASSISTANT:{% endif %}")
PINPOINTS = [[32, 32], [32, 64], [64, 32]]


def build_tiny_llava_next(out: Path) -> Path:
    import torch
    from tokenizers import Tokenizer, decoders, models
    from transformers import (CLIPVisionConfig, GenerationConfig, LlamaConfig, LlavaNextConfig,
                              LlavaNextForConditionalGeneration, LlavaNextImageProcessor, LlavaNextProcessor,
                              PreTrainedTokenizerFast)

    specials = ["<unk>", "<s>", "</s>", "<pad>", "<image>"]
    chars = sorted(set(string.printable) - set("\x0b\x0c\r"))
    vocab = {t: i for i, t in enumerate(specials + chars)}
    core = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))  # one token per character
    core.decoder = decoders.Fuse()
    tok = PreTrainedTokenizerFast(tokenizer_object=core, unk_token="<unk>", bos_token="<s>", eos_token="</s>",
                                  pad_token="<pad>", extra_special_tokens={"image_token": "<image>"})
    image_processor = LlavaNextImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32},
                                              image_grid_pinpoints=PINPOINTS)
    processor = LlavaNextProcessor(image_processor=image_processor, tokenizer=tok, patch_size=8,
                                   vision_feature_select_strategy="default", num_additional_image_tokens=1,
                                   chat_template=TEMPLATE)
    ids = {k: vocab[k] for k in ("<s>", "</s>", "<pad>")}
    config = LlavaNextConfig(
        vision_config=CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                       num_attention_heads=2, image_size=32, patch_size=8, projection_dim=32),
        text_config=LlamaConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                                num_key_value_heads=2, vocab_size=len(tok), max_position_embeddings=4096,
                                bos_token_id=ids["<s>"], eos_token_id=ids["</s>"], pad_token_id=ids["<pad>"]),
        image_token_index=vocab["<image>"], image_grid_pinpoints=PINPOINTS,
        vision_feature_select_strategy="default", vision_feature_layer=-1)
    torch.manual_seed(0)
    model = LlavaNextForConditionalGeneration(config).eval()
    with torch.no_grad():
        model.lm_head.weight[ids["</s>"]] = 0.0
    model.generation_config = GenerationConfig(bos_token_id=ids["<s>"], eos_token_id=ids["</s>"],
                                               pad_token_id=ids["<pad>"])
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory) -> Path:
    return build_tiny_llava_next(tmp_path_factory.mktemp("tiny-llava-next"))


@pytest.fixture(scope="module")
def client(tiny_dir) -> HFVisionClient:
    return HFVisionClient(tiny_dir, device="cpu", dtype="float32")


@pytest.fixture(scope="module")
def frame() -> Path:
    jpgs = sorted(AUTHORS_DIR.glob("*/cam_front/*.jpg")) or sorted(AUTHORS_DIR.rglob("*.jpg"))
    if not jpgs:
        pytest.skip(f"no camera frame under {AUTHORS_DIR}")
    return jpgs[0]


def _req(**kw) -> VLMRequest:
    base = {"system": "You tune an MPC. Answer with JSON only.",
            "user": 'Give {"N": int, "Q": 1, "R": r, "Q_h": q, "v_d": v, "h_d": h}.', "max_tokens": 12,
            "timeout_s": 60.0}
    base.update(kw)
    return VLMRequest(**base)


def test_image_call_deterministic(client, frame):
    a = client.complete(_req(image=str(frame)))
    b = client.complete(_req(image=str(frame)))
    assert isinstance(a, VLMResponse)
    assert a.image_sent and b.image_sent
    assert a.prompt_tokens > 0 and a.completion_tokens > 0
    assert a.completion_tokens == 12 and a.finish_reason == "length"
    assert a.text == b.text and a.text
    assert a.latency_s > 0 and a.model == client.model
    assert client.name == "hf" and client.supports_images
    text_only = client.complete(_req())
    assert a.prompt_tokens > text_only.prompt_tokens  # the image tokens were inserted


def test_text_only_call(client):
    r = client.complete(_req(max_tokens=5))
    assert not r.image_sent
    assert r.prompt_tokens > 0 and r.completion_tokens == 5 and r.finish_reason == "length"
    assert isinstance(r.text, str)


def test_sampling_is_seeded(client):
    a = client.complete(_req(temperature=0.9, seed=3, max_tokens=8))
    b = client.complete(_req(temperature=0.9, seed=3, max_tokens=8))
    assert a.text == b.text


def test_timeout_raises(client):
    with pytest.raises(VLMTimeout) as ei:
        client.complete(_req(timeout_s=1e-4, max_tokens=2000))
    assert ei.value.latency_s is not None and ei.value.latency_s > 0
    assert "max_time" in str(ei.value)


def test_plain_prompt_without_chat_template(client, frame, monkeypatch):
    processor = client._load()[0]
    monkeypatch.setattr(processor, "chat_template", None)
    monkeypatch.setattr(processor.tokenizer, "chat_template", None)
    req = _req(image=str(frame), max_tokens=4)
    assert client.prompt(req, True) == PLAIN_PROMPT.format(system=req.system, user=req.user, image="<image>\n")
    r = client.complete(req)
    assert r.image_sent and r.completion_tokens == 4


def test_template_without_system_role(client, monkeypatch):
    processor = client._load()[0]
    strict = ("{% if messages[0]['role'] == 'system' %}{{ raise_exception('System role not supported') }}{% endif %}"
              + TEMPLATE)
    monkeypatch.setattr(processor, "chat_template", strict)
    req = _req(max_tokens=3)
    prompt = client.prompt(req, False)
    assert prompt.startswith("USER: " + req.system) and "SYSTEM" not in prompt
    assert client.complete(req).completion_tokens == 3


def test_missing_directory(tmp_path):
    missing = tmp_path / "no-such-model"
    with pytest.raises(VLMConfigError) as ei:
        HFVisionClient(missing)
    assert str(missing) in str(ei.value) and "model_path" in str(ei.value)
    with pytest.raises(VLMConfigError):
        HFVisionClient("./models/also-missing")
    with pytest.raises(VLMConfigError, match="device"):
        HFVisionClient(tmp_path, device="tpu")
    with pytest.raises(VLMConfigError, match="dtype"):
        HFVisionClient(tmp_path, dtype="int8")


def test_offline_hub_id(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    hub_id = "llava-hf/llava-v1.6-mistral-7b-hf"
    c = HFVisionClient(hub_id, device="cpu", cache_dir=tmp_path / "empty-hub-cache")
    with pytest.raises(VLMConfigError) as ei:
        c.complete(_req())
    msg = str(ei.value)
    assert hub_id in msg and f"huggingface-cli download {hub_id}" in msg and "vlm.model_path" in msg
    assert "HF_HUB_OFFLINE" in msg
    # through the ask loop: the run stops with that message (a model that is not here is a
    # configuration error, SPEC §4), it does not fall back on the memory at every call
    with pytest.raises(VLMConfigError, match="HF_HUB_OFFLINE"):
        ask(c, _req(), lambda t: (t, []), retries=2)


def test_unreachable_hub(tmp_path, monkeypatch):
    import huggingface_hub

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)

    def no_network(*a, **k):
        raise ConnectionError("[Errno -2] Name or service not known")

    monkeypatch.setattr(huggingface_hub, "model_info", no_network)  # never a real download here
    hub_id = "llava-hf/llava-v1.6-mistral-7b-hf"
    c = HFVisionClient(hub_id, device="cpu", cache_dir=tmp_path / "empty-hub-cache")
    with pytest.raises(VLMConfigError) as ei:
        c.complete(_req())
    msg = str(ei.value)
    assert hub_id in msg and "cannot be reached" in msg and "vlm.model_path" in msg


def test_missing_transformers(tiny_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(VLMUnavailable, match=r"vlmmpc\[hf\]"):
        HFVisionClient(tiny_dir, device="cpu").complete(_req())


def test_ask_theta_on_random_model(client, frame):
    retries = 1
    ans = ask_theta(client, _req(image=str(frame), max_tokens=16), retries=retries)
    assert ans.valid is False and ans.theta is None
    assert ans.attempts == retries + 1 and not ans.transport_error
    assert ans.error and ans.image_sent
    assert all(t["completion_tokens"] == 16 for t in ans.turns)


def test_finish_reason():
    assert finish_reason([5, 2], {2}, 10, 0.1, 1.0) == "stop"
    assert finish_reason([5, 6], {2}, 2, 5.0, 1.0) == "length"
    assert finish_reason([5], {2}, 10, 1.5, 1.0) == "timeout"
    assert finish_reason([], {2}, 10, 0.0, 1.0) == "stop"


def test_config_builds_the_hf_backend(tiny_dir, tmp_path):
    from vlmmpc.experiment import VLMSection, make_client
    from vlmmpc.vlm.cache import CachedClient

    c = make_client(VLMSection(backend="hf", model_path=tiny_dir, device="cpu", dtype="float32", cache="none"))
    assert isinstance(c, HFVisionClient) and c.supports_images and c.name == "hf"
    cached = make_client(VLMSection(backend="hf", model_path=tiny_dir, cache=str(tmp_path / "r.sqlite")))
    assert isinstance(cached, CachedClient)


# ---------------------------------------------------------------------------------------------
# Attention to the image (vlm.attention; vlmmpc.explain)
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def att_client(tiny_dir, tmp_path_factory) -> HFVisionClient:
    return HFVisionClient(tiny_dir, device="cpu", dtype="float32", attention=True, attention_relative=True,
                          attention_dir=tmp_path_factory.mktemp("attention"))


def test_attention_record_on_tiny_model(att_client, frame):
    import numpy as np
    from PIL import Image

    from vlmmpc import explain as X

    req = _req(image=str(frame), max_tokens=6)
    r = att_client.complete(req)
    model = att_client._model
    assert model.config._attn_implementation == "eager"
    assert r.completion_tokens == 6 and r.image_sent
    rec = att_client.last_attention
    assert rec["share_image"].shape == (6,) and rec["image_attn"].shape[0] == 6
    for k in ("share_image", "share_prompt_text", "share_generated"):
        assert ((rec[k] >= 0) & (rec[k] <= 1)).all()
    assert np.allclose(rec["share_image"] + rec["share_prompt_text"] + rec["share_generated"], 1.0, atol=1e-5)
    # the span located independently: one token per character (after BOS when the tokenizer adds
    # one), then the text before <image>
    prompt = att_client.prompt(req, True)
    tok = att_client._processor.tokenizer
    bos = int(tok(prompt)["input_ids"][0] == tok.bos_token_id)
    start = bos + len(prompt.split("<image>")[0])
    with Image.open(frame) as im:
        w, h = im.size
    assert w / h > 1.5  # a 16:9 camera frame: best pinpoint 32 × 64 → 1 × 2 tiles of 4 × 4 patches
    n_img = 16 + 4 * (8 + 1)  # base 4 × 4, high-res 4 × 8 (no un-padding at 16:9) + one newline per row
    assert rec["image_span"] == (start, start + n_img)
    assert rec["layout"] == X.llava_next_layout(4, 4, 8)
    assert rec["image_attn"].shape == (6, n_img)
    assert rec["meta"]["image_size_hw"] == [h, w]
    assert rec["generic_image"].shape == (n_img,)
    assert "".join(rec["token_text"]).strip() == r.text
    # the rows equal a teacher-forced forward pass over prompt + answer (the rows' semantics)
    import torch

    processor = att_client._processor
    with Image.open(frame) as im:
        inputs = processor(text=prompt, images=im.convert("RGB"), return_tensors="pt", add_special_tokens=True)
    ids = torch.tensor([rec["token_ids"][:-1].tolist()])
    full = {**inputs, "input_ids": torch.cat([inputs["input_ids"], ids], 1),
            "attention_mask": torch.ones(1, inputs["input_ids"].shape[1] + ids.shape[1], dtype=torch.long)}
    with torch.inference_mode():
        att = model(**full, output_attentions=True).attentions
    n_prompt = inputs["input_ids"].shape[1]
    ref = torch.stack([a[0].mean(0) for a in att]).mean(0)[n_prompt - 1:, :].numpy()
    share = ref[:, start:start + n_img].sum(1)
    assert np.allclose(share, rec["share_image"], atol=1e-4)
    # the record is on disk under the calls.csv hashes
    import hashlib

    from vlmmpc.vlm.base import file_sha256

    sha = hashlib.sha256((req.system + "\x00" + req.user).encode()).hexdigest()
    assert (att_client.attention_dir / f"{X.record_key(sha, file_sha256(frame))}.npz").is_file()


def test_attention_text_only_call(att_client):
    r = att_client.complete(_req(max_tokens=3))
    rec = att_client.last_attention
    assert rec["image_span"] is None and rec["layout"] == {"kind": "none"}
    assert (rec["share_image"] == 0).all() and r.completion_tokens == 3


def test_explain_cli_on_a_recorded_call(att_client, frame, tmp_path):
    import hashlib
    import json

    import pandas as pd
    from typer.testing import CliRunner

    from vlmmpc.cli import app
    from vlmmpc.vlm.base import file_sha256

    req = _req(image=str(frame), max_tokens=8)
    r = att_client.complete(req)
    run = tmp_path / "run"
    run.mkdir()
    sha = hashlib.sha256((req.system + "\x00" + req.user).encode()).hexdigest()
    pd.DataFrame([{"scene_name": "s", "controller": "vlm_mpc", "call_index": 0, "prompt_sha256": sha,
                   "image_sha256": file_sha256(frame), "raw_text": r.text, "skipped": ""},
                  {"scene_name": "s", "controller": "vlm_mpc", "call_index": 1, "prompt_sha256": "0" * 64,
                   "image_sha256": "", "raw_text": "", "skipped": ""}]).to_csv(run / "calls.csv", index=False)
    (run / "manifest.json").write_text(json.dumps({"config": {"vlm": {"attention_dir": str(att_client.attention_dir)}}}))
    phrase = "".join(att_client.last_attention["token_text"])[1:4]
    res = CliRunner().invoke(app, ["explain", str(run), "--call", "0", "--phrase", phrase, "--phrase", "zzzzzz"])
    assert res.exit_code == 0, res.output
    out = run / "attention"
    assert (out / "call0_shares.csv").is_file() and (out / "call0_fig10.png").is_file()
    assert len(list(out.glob("call0_*.png"))) == 2 and "does not occur" in res.output
    res = CliRunner().invoke(app, ["explain", str(run), "--call", "0", "--phrase", phrase, "--relative"])
    assert res.exit_code == 0 and list(out.glob("call0_*_relative.png")), res.output
    res = CliRunner().invoke(app, ["explain", str(run), "--call", "1"])
    assert res.exit_code == 2 and "no attention record" in res.output
    res = CliRunner().invoke(app, ["explain", str(run)])
    assert res.exit_code == 0 and "1 of 2 calls" in res.output

    # the run report's Fig. 10 section (only for a run that recorded attention)
    from vlmmpc.explain import attention_section

    man = {"config": {"vlm": {"backend": "hf", "attention": True, "attention_dir": str(att_client.attention_dir)}}}
    assert attention_section(run, {"config": {"vlm": {"backend": "openai"}}}) == []
    lines = attention_section(run, man)
    text = "\n".join(lines)
    assert lines[0] == "## Attention to the image (Fig. 10)" and "1 of 2 calls have an attention record" in text
    row = next(ln for ln in lines if ln.startswith("| 0 | s | vlm_mpc |"))
    share = float(row.split("|")[6])
    assert 0.0 <= share <= 1.0
    tab = pd.read_csv(out / "call0_shares.csv")
    assert share == pytest.approx(tab["image"].head(50).mean(), abs=5e-4)
    assert "![Fig. 10, call 0](attention/call0_fig10.png)" in text

"""Environment encoder E_t (SPEC §4): CLIP zero-shot scores, output rules, cache, offline errors.

CLIP runs as a tiny randomly initialised open_clip model (no weights are ever downloaded): its
labels are meaningless, but the scoring, thresholds, batching, caching and text format are the
ones the real ViT-B/32 goes through. Skipped when the ``clip`` extra is not installed.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

open_clip = pytest.importorskip("open_clip")
torch = pytest.importorskip("torch")

from vlmmpc.data.synthetic import generate  # noqa: E402
from vlmmpc.perception import environment as env  # noqa: E402
from vlmmpc.perception.environment import (CATEGORIES, CATEGORY_PROMPTS,  # noqa: E402
                                           ClipEnvironmentEncoder, EnvironmentDescription,
                                           EnvironmentEncoderUnavailable, SceneTagsEncoder,
                                           make_environment_encoder)
from vlmmpc.types import SceneTags  # noqa: E402

AUTHORS = Path(__file__).resolve().parents[2] / "shared" / "data" / "authors-example-scenes"
AUTHOR_TOKENS = ["19640fe4b6894f97b16e0faad51432b4", "28e4134bcd664522907277f1ceec2893"]

TINY = {"embed_dim": 32,
        "vision_cfg": {"image_size": 64, "layers": 1, "width": 32, "patch_size": 16, "head_width": 16},
        "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}

LABELS = {c: list(CATEGORY_PROMPTS[c]) for c in CATEGORIES}


@pytest.fixture(scope="module")
def synth_frames(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("synth1")
    generate(root, n_scenes=1, seed=0)
    frames = sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))
    assert len(frames) >= 10
    return frames


@pytest.fixture(scope="module")
def author_frames() -> list[Path]:
    frames = [AUTHORS / t / "cam_front" / "frame_00.jpg" for t in AUTHOR_TOKENS]
    if not all(f.is_file() for f in frames):
        pytest.skip(f"authors' example scenes not found at {AUTHORS}")
    return frames


@pytest.fixture(scope="module")
def tiny() -> ClipEnvironmentEncoder:
    return ClipEnvironmentEncoder.from_config(TINY, seed=0)


def _check_description(d: EnvironmentDescription, enc: ClipEnvironmentEncoder) -> None:
    assert set(d.scores) == set(CATEGORIES)
    for c in CATEGORIES:
        assert list(d.scores[c]) == LABELS[c]
        assert sum(d.scores[c].values()) == pytest.approx(1.0, abs=1e-5)
        assert all(0.0 < v < 1.0 for v in d.scores[c].values())
    # the always-output categories: the best label, the whole class name
    for c, got in (("weather", d.weather), ("lighting", d.lighting), ("road_type", d.road_type)):
        assert got == max(d.scores[c], key=d.scores[c].get)
        assert got in LABELS[c]
    # optional parts: exactly the labels above their thresholds, best first
    for c, got in (("road_condition", d.road_conditions), ("obstacles", d.obstacles)):
        want = sorted((k for k, v in d.scores[c].items() if v > enc.thresholds[c]),
                      key=lambda k: -d.scores[c][k])
        assert list(got) == want
    assert d.source == enc.source


def test_describe_synthetic_and_real_frames(tiny, synth_frames, author_frames):
    for f in [*synth_frames[:3], *author_frames]:
        d = tiny.describe(f)
        _check_description(d, tiny)
        assert d.source == "clip:custom/random(seed=0)"


def test_text_format_and_dict():
    scores = {"weather": {"clear": 0.1, "rainy": 0.9}, "lighting": {"daytime": 0.2, "night": 0.8},
              "road_type": {"highway": 0.3, "urban road": 0.7},
              "road_condition": {"wet and slippery": 0.6, "clear and safe": 0.3, "light traffic": 0.1},
              "obstacles": {"truck ahead": 0.25, "parked vehicles": 0.5, "cones": 0.2, "animals": 0.05}}
    d = env.describe_from_scores(scores, source="test")
    assert d.text() == ("Weather: rainy; Lighting: night; Road type: urban road; "
                        "Road condition: wet and slippery; Obstacles: parked vehicles, truck ahead")
    assert d.rain and d.night
    # 0.3 is not above 0.3, 0.2 not above 0.2
    assert d.road_conditions == ("wet and slippery",)
    assert d.obstacles == ("parked vehicles", "truck ahead")
    dd = d.as_dict()
    assert dd["road_type"] == "urban road" and dd["obstacles"] == ["parked vehicles", "truck ahead"]
    assert dd["text"] == d.text() and dd["rain"] is True
    json.dumps(dd)
    empty = env.describe_from_scores(scores, source="t", thresholds={"road_condition": 0.99, "obstacles": 0.99})
    assert empty.text().endswith("Road condition: none; Obstacles: none")
    assert not EnvironmentDescription("clear", "dusk", "highway").night


def test_thresholds_both_ways(synth_frames, author_frames):
    frame = author_frames[0]
    everything = ClipEnvironmentEncoder.from_config(
        TINY, seed=0, thresholds={"road_condition": 0.0, "obstacles": 0.0})
    d = everything.describe(frame)
    assert set(d.road_conditions) == set(LABELS["road_condition"])
    assert set(d.obstacles) == set(LABELS["obstacles"])
    scores = [d.scores["obstacles"][k] for k in d.obstacles]
    assert scores == sorted(scores, reverse=True)
    nothing = ClipEnvironmentEncoder.from_config(
        TINY, seed=0, thresholds={"road_condition": 1.1, "obstacles": 1.1})
    d2 = nothing.describe(frame)
    assert d2.road_conditions == () and d2.obstacles == ()
    assert d2.weather and d2.lighting and d2.road_type  # always output
    assert d2.text().endswith("Road condition: none; Obstacles: none")
    assert d2.scores == d.scores
    with pytest.raises(ValueError, match="thresholds"):
        ClipEnvironmentEncoder.from_config(TINY, thresholds={"weather": 0.5})


def test_cache_avoids_recomputation(synth_frames, tmp_path):
    enc = ClipEnvironmentEncoder.from_config(TINY, seed=0)
    calls: list[int] = []
    real = enc.model.encode_image

    def counting(x, *a, **k):
        calls.append(x.shape[0])
        return real(x, *a, **k)

    enc.model.encode_image = counting
    f = synth_frames[0]
    d1 = enc.describe(f)
    d2 = enc.describe(f)
    assert d1 == d2 and calls == [1]
    # the key is the file's content: a copy under another name is the same frame
    copy = tmp_path / "copy.jpg"
    copy.write_bytes(f.read_bytes())
    assert enc.describe(copy) == d1 and calls == [1]
    # a list with repeats: each new frame once, in one batch
    ds = enc.describe_many([synth_frames[1], f, synth_frames[1], synth_frames[2]])
    assert calls == [1, 2] and ds[0] == ds[2] and ds[1] == d1
    assert enc.cache_info()["images_encoded"] == 3
    enc.clear_cache()
    enc.describe(f)
    assert calls == [1, 2, 1]


def test_lru_eviction(synth_frames):
    enc = ClipEnvironmentEncoder.from_config(TINY, seed=0, cache_size=2)
    enc.describe_many(synth_frames[:3])  # the first is evicted
    n = enc.n_images_encoded
    enc.describe(synth_frames[2])
    assert enc.n_images_encoded == n
    enc.describe(synth_frames[0])
    assert enc.n_images_encoded == n + 1


def test_batching_matches_one_by_one(synth_frames, author_frames):
    frames = [*synth_frames[:7], *author_frames]
    batched = ClipEnvironmentEncoder.from_config(TINY, seed=0, batch_size=4)
    single = ClipEnvironmentEncoder.from_config(TINY, seed=0, batch_size=1)
    many = batched.describe_many(frames)
    assert batched.n_images_encoded == len(frames)
    for f, db in zip(frames, many):
        ds = single.describe(f)
        for c in CATEGORIES:
            np.testing.assert_allclose([db.scores[c][k] for k in LABELS[c]],
                                       [ds.scores[c][k] for k in LABELS[c]], atol=1e-5)


def test_deterministic_for_a_seed(author_frames):
    state = torch.random.get_rng_state()
    a = ClipEnvironmentEncoder.from_config(TINY, seed=3).describe(author_frames[1])
    b = ClipEnvironmentEncoder.from_config(TINY, seed=3).describe(author_frames[1])
    c = ClipEnvironmentEncoder.from_config(TINY, seed=4).describe(author_frames[1])
    assert a.scores == b.scores
    assert a.scores != c.scores
    assert torch.equal(torch.random.get_rng_state(), state)  # global RNG untouched


def test_prompts_are_configurable(author_frames):
    prompts = {c: dict(v) for c, v in CATEGORY_PROMPTS.items()}
    prompts["weather"] = {"sunny": "a photo of a sunny road", "stormy": "a photo of a stormy road"}
    enc = ClipEnvironmentEncoder.from_config(TINY, seed=0, prompts=prompts)
    d = enc.describe(author_frames[0])
    assert set(d.scores["weather"]) == {"sunny", "stormy"} and d.weather in {"sunny", "stormy"}
    bad = dict(prompts)
    del bad["lighting"]
    with pytest.raises(ValueError, match="lighting"):
        ClipEnvironmentEncoder.from_config(TINY, prompts=bad)
    assert set(CATEGORY_PROMPTS) == set(CATEGORIES)
    assert list(CATEGORY_PROMPTS["weather"]) == ["clear", "cloudy", "rainy", "foggy", "snowy"]
    assert list(CATEGORY_PROMPTS["lighting"]) == ["daytime", "dusk", "night"]
    assert list(CATEGORY_PROMPTS["road_type"]) == ["highway", "urban road", "rural road", "parking lot"]
    assert len(CATEGORY_PROMPTS["road_condition"]) == 6 and len(CATEGORY_PROMPTS["obstacles"]) == 11


def test_scores_are_softmax_of_scaled_cosines(tiny, author_frames):
    from PIL import Image

    d = tiny.describe(author_frames[0])
    with torch.no_grad():
        im = tiny.preprocess(Image.open(author_frames[0]).convert("RGB")).unsqueeze(0)
        f = tiny.model.encode_image(im, normalize=True)
        tok = tiny.tokenizer(list(CATEGORY_PROMPTS["weather"].values()))
        t = tiny.model.encode_text(tok, normalize=True)
        p = torch.softmax(tiny.model.logit_scale.exp() * f @ t.T, dim=-1)[0].numpy()
    np.testing.assert_allclose([d.scores["weather"][k] for k in LABELS["weather"]], p, atol=1e-5)
    assert tiny.preprocess.transforms[1].size == (64, 64)  # preprocessing follows the model's size


def test_named_architecture_with_local_checkpoint(tmp_path, author_frames):
    """The create_model_and_transforms path, with a registered tiny architecture on disk."""
    cfg_dir = tmp_path / "cfg"
    cfg_dir.mkdir()
    (cfg_dir / "vlmmpc-tiny-test.json").write_text(json.dumps(TINY))
    open_clip.add_model_config(cfg_dir / "vlmmpc-tiny-test.json")
    ref = ClipEnvironmentEncoder.from_config(TINY, seed=5)
    ckpt = tmp_path / "open_clip_pytorch_model.bin"
    torch.save(ref.model.state_dict(), ckpt)
    enc = ClipEnvironmentEncoder("vlmmpc-tiny-test", pretrained=None, checkpoint=ckpt)
    assert enc.source == f"clip:vlmmpc-tiny-test/{ckpt}"
    d, r = enc.describe(author_frames[0]), ref.describe(author_frames[0])
    for c in CATEGORIES:
        np.testing.assert_allclose(list(d.scores[c].values()), list(r.scores[c].values()), atol=1e-5)


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_offline_raises_fast_with_howto(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    t0 = time.monotonic()
    with pytest.raises(EnvironmentEncoderUnavailable) as ei:
        ClipEnvironmentEncoder("ViT-B-32", pretrained="openai", cache_dir=tmp_path)
    assert time.monotonic() - t0 < 10
    msg = str(ei.value)
    assert "HF_HUB_OFFLINE" in msg
    assert "checkpoint: /path/to/open_clip_pytorch_model.bin" in msg
    assert "fallback: scene_tags" in msg and "internet" in msg


@pytest.mark.parametrize("server", ["refused", "silent"])
def test_unreachable_network_raises_fast(tmp_path, monkeypatch, server):
    """No HF_HUB_OFFLINE: the bounded connectivity check gives up (loopback only, no real traffic)."""
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("VLMMPC_OFFLINE", raising=False)
    listener = None
    if server == "refused":
        port = _closed_port()
    else:  # accepts the connection and never answers
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)
        port = listener.getsockname()[1]
    monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
    try:
        t0 = time.monotonic()
        with pytest.raises(EnvironmentEncoderUnavailable, match="cannot be reached") as ei:
            ClipEnvironmentEncoder(pretrained="openai", cache_dir=tmp_path, connect_timeout=1.0)
        assert time.monotonic() - t0 < 10
        assert "checkpoint:" in str(ei.value) and "fallback: scene_tags" in str(ei.value)
    finally:
        if listener is not None:
            listener.close()


def test_hanging_resolver_is_bounded(tmp_path, monkeypatch):
    """A probe that never returns (a stuck DNS lookup) still gives up after connect_timeout."""
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("VLMMPC_OFFLINE", raising=False)
    release = threading.Event()

    def stuck(*a, **k):
        release.wait(30)
        raise OSError("released")

    monkeypatch.setattr(env.urllib.request, "urlopen", stuck)
    try:
        t0 = time.monotonic()
        with pytest.raises(EnvironmentEncoderUnavailable, match="no answer within 0.5 s"):
            ClipEnvironmentEncoder(pretrained="openai", cache_dir=tmp_path, connect_timeout=0.5)
        assert time.monotonic() - t0 < 5
    finally:
        release.set()


def test_cached_tag_weights_are_used_offline(tmp_path, monkeypatch):
    """Weights already in the HF cache layout resolve with no network (HF_HUB_OFFLINE=1)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    repo = tmp_path / "models--timm--vit_base_patch32_clip_224.openai"
    (repo / "snapshots" / "abc").mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("abc")
    weights = repo / "snapshots" / "abc" / "open_clip_model.safetensors"
    weights.write_bytes(b"not really weights")
    path, pcfg = env._resolve_weights("ViT-B-32", "openai", None, str(tmp_path), 1.0)
    assert Path(path) == weights and pcfg["quick_gelu"] is True


def test_missing_checkpoint_names_the_path(tmp_path):
    missing = tmp_path / "nowhere" / "open_clip_pytorch_model.bin"
    with pytest.raises(EnvironmentEncoderUnavailable, match="checkpoint not found") as ei:
        ClipEnvironmentEncoder(checkpoint=missing)
    assert str(missing) in str(ei.value)
    with pytest.raises(EnvironmentEncoderUnavailable, match="nowhere"):
        ClipEnvironmentEncoder.from_config(TINY, checkpoint=missing)


def test_unknown_tag_is_a_config_error(tmp_path):
    with pytest.raises(ValueError, match="unknown pretrained tag"):
        ClipEnvironmentEncoder(pretrained="no-such-tag", cache_dir=tmp_path)


def test_scene_tags_encoder():
    enc = SceneTagsEncoder()
    wet_night = enc.describe(None, types.SimpleNamespace(tags=SceneTags(rain=True, night=True)))
    assert (wet_night.weather, wet_night.lighting, wet_night.road_type) == ("rainy", "night", "urban road")
    assert wet_night.rain and wet_night.night
    assert wet_night.road_conditions == ("wet and slippery",) and wet_night.obstacles == ()
    assert wet_night.source == "scene_tags"
    assert wet_night.text() == ("Weather: rainy; Lighting: night; Road type: urban road; "
                                "Road condition: wet and slippery; Obstacles: none")
    dry_day = enc.describe("frame.jpg", SceneTags(parking_lot=True))
    assert (dry_day.weather, dry_day.lighting, dry_day.road_type) == ("clear", "daytime", "parking lot")
    assert not dry_day.rain and not dry_day.night and dry_day.road_conditions == ()
    assert dry_day.text().endswith("Road condition: none; Obstacles: none")
    wet_day = enc.describe(None, SceneTags(rain=True, night=False))
    dry_night = enc.describe(None, SceneTags(rain=False, night=True, intersection=True))
    assert (wet_day.weather, wet_day.lighting, wet_day.rain, wet_day.night) == ("rainy", "daytime", True, False)
    assert (dry_night.weather, dry_night.lighting, dry_night.rain, dry_night.night) == (
        "clear", "night", False, True)
    assert dry_night.road_conditions == ()
    with pytest.raises(ValueError):
        enc.describe("frame.jpg")


def test_factory_fallback_is_flagged(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    enc = make_environment_encoder("clip", fallback="scene_tags", cache_dir=tmp_path)
    assert isinstance(enc, SceneTagsEncoder) and enc.fell_back
    assert "HF_HUB_OFFLINE" in enc.fallback_reason
    assert enc.manifest_note.startswith("E_t from scene tags")
    assert enc.describe(None, SceneTags(rain=True)).source == "scene_tags"
    with pytest.raises(EnvironmentEncoderUnavailable):
        make_environment_encoder("clip", cache_dir=tmp_path)
    with pytest.raises(EnvironmentEncoderUnavailable):
        make_environment_encoder("clip", fallback="none", checkpoint=tmp_path / "missing.bin")
    plain = make_environment_encoder("scene_tags")
    assert isinstance(plain, SceneTagsEncoder) and not plain.fell_back
    assert plain.manifest_note == "E_t from scene tags"
    clip = make_environment_encoder("clip", fallback="scene_tags", model_cfg=TINY, seed=0)
    assert isinstance(clip, ClipEnvironmentEncoder) and not clip.fell_back
    assert clip.manifest_note == "E_t from CLIP (clip:custom/random(seed=0))"
    with pytest.raises(ValueError):
        make_environment_encoder("blip")
    with pytest.raises(ValueError):
        make_environment_encoder("clip", fallback="memory")


def test_missing_open_clip_is_unavailable(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_open_clip(name, *a, **k):
        if name == "open_clip" or name.startswith("open_clip."):
            raise ImportError("No module named 'open_clip'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_open_clip)
    with pytest.raises(EnvironmentEncoderUnavailable, match=r"vlmmpc\[clip\]"):
        ClipEnvironmentEncoder()
    enc = make_environment_encoder("clip", fallback="scene_tags")
    assert isinstance(enc, SceneTagsEncoder) and enc.fell_back


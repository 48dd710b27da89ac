"""The embedded ``llamacpp`` backend on xllamacpp: options, errors, and the packaged SmolLM2.

The option and error tests need neither xllamacpp nor the model; the others skip without them.
"""

from __future__ import annotations

import importlib.util
import json
import os
import pickle
from pathlib import Path
from types import SimpleNamespace

import pytest

from vlmmpc.experiment import RunConfig, UpperLayerFactory
from vlmmpc.vlm import llamacpp as L
from vlmmpc.vlm.base import THETA_SCHEMA, VLMConfigError, VLMRequest, VLMTimeout, theta_schema


def _smollm2():
    if importlib.util.find_spec("xllamacpp") is None:
        pytest.skip("xllamacpp is not installed (pip install 'vlmmpc[llm]')")
    try:
        return L.packaged_smollm2()
    except VLMConfigError as exc:
        pytest.skip(str(exc))


@pytest.fixture()
def gguf(tmp_path):
    f = tmp_path / "model.gguf"
    f.write_bytes(b"GGUF")  # not loaded by these tests
    return f


def test_threads_default_to_the_cores_of_one_worker(monkeypatch, gguf):
    monkeypatch.setattr(L, "available_cpus", lambda: 8)
    assert L.default_threads(1) == 8 and L.default_threads(2) == 4 and L.default_threads(3) == 2
    assert L.default_threads(16) == 1 and L.default_threads(None) == 8
    assert L.LlamaCppClient(gguf).n_threads == 8
    assert L.LlamaCppClient(gguf, n_threads=3).n_threads == 3
    with pytest.raises(VLMConfigError, match="threads"):
        L.LlamaCppClient(gguf, n_threads=0)


def test_factory_gives_each_worker_its_share_of_the_cores(monkeypatch, gguf):
    monkeypatch.setattr(L, "available_cpus", lambda: 8)
    base = {"controllers": [{"name": "llm_mpc"}], "environment": {"kind": "scene_tags"},
            "vlm": {"backend": "llamacpp", "model_path": str(gguf), "cache": "none"}}
    for executor, want in [({"kind": "process", "workers": 2}, 4), ({"kind": "serial"}, 8),
                           ({"kind": "process", "workers": 3}, 2)]:
        cfg = RunConfig.model_validate({**base, "executor": executor})
        assert UpperLayerFactory(cfg).client.n_threads == want
    cfg = RunConfig.model_validate({**base, "executor": {"kind": "process", "workers": 2},
                                    "vlm": {**base["vlm"], "threads": 1}})
    assert UpperLayerFactory(cfg).client.n_threads == 1


def test_mmproj_turns_images_on_and_missing_files_are_clear_errors(tmp_path, gguf):
    assert L.LlamaCppClient(gguf).supports_images is False
    proj = tmp_path / "mmproj.gguf"
    proj.write_bytes(b"GGUF")
    c = L.LlamaCppClient(gguf, mmproj=proj)
    assert c.supports_images is True
    with pytest.raises(VLMConfigError, match=r"vlm\.mmproj: vision projector .*nope\.gguf does not exist"):
        L.LlamaCppClient(gguf, mmproj=tmp_path / "nope.gguf")
    with pytest.raises(VLMConfigError, match=r"vlm\.model_path: GGUF model .*missing\.gguf does not exist"):
        L.LlamaCppClient(tmp_path / "missing.gguf")
    # the image goes out as a data URL only with the projector
    img = tmp_path / "f.jpg"
    img.write_bytes(b"\xff\xd8\xff")
    req = VLMRequest(system="s", user="u", image=str(img), json_schema=THETA_SCHEMA)
    body = c.body(req, 5.0)
    content = body["messages"][1]["content"]
    assert content[0] == {"type": "text", "text": "u"}
    assert content[1]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["schema"] == THETA_SCHEMA
    assert body["temperature"] == 0.0 and body["seed"] == 0 and body["cache_prompt"] is True
    assert L.LlamaCppClient(gguf).body(req, 5.0)["messages"][1]["content"] == "u"
    assert L.LlamaCppClient(gguf, prefix_reuse=False).body(req, 5.0)["cache_prompt"] is False


@pytest.fixture(scope="module")
def synth1(tmp_path_factory):
    from vlmmpc.data.synthetic import generate

    root = tmp_path_factory.mktemp("synth1")
    generate(root, n_scenes=1, seed=0)  # with camera frames
    return root


@pytest.mark.parametrize("with_mmproj", [True, False])
def test_mmproj_config_reaches_the_client_and_the_call_log(synth1, tmp_path, gguf, monkeypatch, with_mmproj):
    """``vlm.mmproj`` → the embedded client sends the frame and calls.csv says ``image_sent``;
    without it nothing is sent. (llama.cpp itself is faked: no vision GGUF exists here.)"""
    import pandas as pd
    from typer.testing import CliRunner

    from vlmmpc.cli import app
    from vlmmpc.vlm.base import VLMResponse

    proj = tmp_path / "mmproj.gguf"
    proj.write_bytes(b"GGUF")
    seen = []

    def fake_complete(self, request):
        body = self.body(request, 5.0)
        seen.append((self.supports_images, request.image, isinstance(body["messages"][1]["content"], list)))
        return VLMResponse(text=json.dumps({"N": 10, "Q": 1, "R": 1, "Q_h": 1, "v_d": 5, "h_d": 2}), latency_s=0.1,
                           model=self.model, image_sent=request.image is not None and self.supports_images)

    monkeypatch.setattr(L.LlamaCppClient, "complete", fake_complete)
    out = tmp_path / "run"
    args = ["run", "--config", "configs/vlm_mpc.yaml", "--out", str(out), "--set", f"scenes.dataroot={synth1}",
            "--set", "controllers=[{name: llm_mpc}, {name: vlm_mpc}]", "--set", "environment.kind=scene_tags",
            "--set", "executor.kind=serial", "--set", "vlm.cache=none", "--set", f"vlm.model_path={gguf}"]
    if with_mmproj:
        args += ["--set", f"vlm.mmproj={proj}"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    calls = pd.read_csv(out / "calls.csv", keep_default_na=False)
    made = calls[calls.get("skipped", pd.Series([""] * len(calls), index=calls.index)) == ""]
    vlm, llm = made[made.controller == "vlm_mpc"], made[made.controller == "llm_mpc"]
    assert len(vlm) >= 2 and len(llm) == 1
    assert llm.image_sent.astype(str).eq("False").all()  # LLM-MPC is text only
    assert vlm.image_sent.astype(str).eq(str(with_mmproj)).all()
    assert (vlm.image_sha256 != "").all() == with_mmproj
    assert any(img is not None for _, img, _ in seen) == with_mmproj
    assert all(as_list == (img is not None) for _, img, as_list in seen)


def test_missing_mmproj_stops_the_run_with_one_message(synth1, tmp_path, gguf):
    from typer.testing import CliRunner

    from vlmmpc.cli import app

    res = CliRunner().invoke(app, ["run", "--config", "configs/vlm_mpc.yaml", "--out", str(tmp_path / "run"),
                                   "--set", f"scenes.dataroot={synth1}", "--set", "controllers=[{name: vlm_mpc}]",
                                   "--set", "environment.kind=scene_tags", "--set", "executor.kind=serial",
                                   "--set", f"vlm.model_path={gguf}", "--set", f"vlm.mmproj={tmp_path / 'none.gguf'}"])
    assert res.exit_code != 0
    assert "vlm.mmproj: vision projector" in res.output and "none.gguf does not exist" in res.output
    assert "Traceback" not in res.output


def test_prefix_reuse_answers_are_cached_apart(gguf, tmp_path):
    from vlmmpc.vlm.cache import CachedClient, ResponseCache

    cache = ResponseCache(tmp_path / "r.sqlite")
    on, off = (CachedClient(L.LlamaCppClient(gguf, prefix_reuse=r), cache) for r in (True, False))
    assert on.name == "llamacpp+prefix_reuse" and off.name == "llamacpp" and on.model == off.model
    assert on.key(REQ) != off.key(REQ)
    # the thread count changes llama.cpp's numbers, so it keys the cache too
    one, two = (CachedClient(L.LlamaCppClient(gguf, n_threads=n), cache) for n in (1, 2))
    assert one.key(REQ) != two.key(REQ)
    assert one.key(REQ) == CachedClient(L.LlamaCppClient(gguf, n_threads=1), cache).key(REQ)


def test_client_pickles_without_its_model(gguf):
    c = L.LlamaCppClient(gguf, n_threads=2, slots=3)
    c2 = pickle.loads(pickle.dumps(c))
    assert c2.n_threads == 2 and c2.slots == 3 and c2._server is None


def test_params_of_the_embedded_server(gguf):
    pytest.importorskip("xllamacpp")
    c = L.LlamaCppClient(gguf, n_threads=3, n_ctx=2048, slots=2, prefix_reuse=False, seed=7)
    p = c.params()
    assert p.model.path == str(gguf) and p.n_parallel == 2 and p.n_ctx == 4096  # per slot: 2048
    assert p.cpuparams.n_threads == 3 and p.cpuparams_batch.n_threads == 3
    assert p.cache_prompt is False and p.n_cache_reuse == 0 and p.cache_ram_mib == 0
    assert p.hostnames == ["127.0.0.1"] and p.sampling.seed == 7 and p.slot_save_path


def test_bad_gguf_is_a_config_error(gguf):
    pytest.importorskip("xllamacpp")
    with pytest.raises(VLMConfigError, match="could not load"):
        L.LlamaCppClient(gguf, n_threads=1).complete(VLMRequest(system="s", user="u", max_tokens=16))


# ---------------------------------------------------------------------------------------------
# The packaged SmolLM2
# ---------------------------------------------------------------------------------------------

REQ = VLMRequest(system="Answer with JSON only.", user="Give N, Q, R, Q_h, v_d and h_d for an MPC.",
                 json_schema=THETA_SCHEMA, max_tokens=64)


@pytest.fixture(scope="module")
def smollm2():
    _smollm2()
    return L.LlamaCppClient(n_threads=1, n_ctx=2048)


def test_embedded_smollm2_answers_the_schema_deterministically(smollm2):
    r1, r2 = smollm2.complete(REQ), smollm2.complete(REQ)
    assert r1.text == r2.text  # temperature 0 and a seed
    assert r1.latency_s > 0 and 0 < r1.completion_tokens <= 64 and r1.prompt_tokens > 10 and not r1.image_sent
    assert r1.text.lstrip().startswith("{")  # the JSON-schema grammar constrains the output
    if r1.finish_reason == "stop":
        assert set(json.loads(r1.text)) >= {"N", "Q", "R", "Q_h", "v_d", "h_d"}
    smollm2.reset_state()  # erases the slots (needs the loopback listener)
    assert smollm2.complete(REQ).text == r1.text


def test_fixed_prefix_is_evaluated_once_and_restored_at_every_scene(smollm2):
    """A scene's first call starts from the saved fixed prefix (not from nothing), and the
    answers do not depend on which scene ran before."""
    from vlmmpc.prompting.generator import PromptGenerator
    from vlmmpc.types import DrivingParams

    gen = PromptGenerator(reasoning=False)
    mem = DrivingParams(N=12, R=1.5, Q_h=2.0, v_d=8.0, h_d=2.0)

    def state(v):
        return SimpleNamespace(t=5.0, text=lambda: f"Ego speed {v:.1f} m/s; preceding vehicle 20 m ahead.")

    scenes = {k: [gen.initial(mem, None, state(v)), gen.update(None, state(v + 1), mem)] for k, v in (("a", 5.0), ("b", 9.0))}
    assert all(p.fixed_prefix and p.user.startswith(p.fixed_prefix) for ps in scenes.values() for p in ps)
    schema = theta_schema(20.0, reasoning=False)

    def ask(p):
        return smollm2.complete(VLMRequest(system=p.system, user=p.user, json_schema=schema, max_tokens=48,
                                           fixed_prefix=p.fixed_prefix)).text

    answers = {}
    for order in (("a", "b"), ("b", "a")):
        got = {}
        for k in order:
            smollm2.reset_state()
            got[k] = [ask(p) for p in scenes[k]]
            assert smollm2.last_timings.get("cache_n", 0) > 0  # even the scene's first call reused the prefix
        answers[order] = got
    assert answers[("a", "b")] == answers[("b", "a")]
    smollm2.reset_state()
    ask(scenes["b"][0])
    n_prefix = smollm2.last_timings["cache_n"]
    assert n_prefix > 100  # the system prompt and the chain-of-thought steps, not re-evaluated
    # the saved prefix lies inside the client's own temp folder (removed with it), not beside it
    slot_dir = Path(smollm2._slot_dir.name)
    assert [f.name for f in slot_dir.iterdir()] == [f"base-{k}.bin" for k in smollm2._bases if smollm2._bases[k]]
    assert not list(slot_dir.parent.glob(slot_dir.name + "?*"))


def test_embedded_timeout_and_errors(smollm2):
    with pytest.raises(VLMTimeout) as ei:
        smollm2.complete(VLMRequest(system="s " * 200, user="Write a long story.", max_tokens=512, timeout_s=0.05))
    assert ei.value.latency_s < 1.0
    # the abandoned call finishes before the next one starts; the next one answers
    assert smollm2.complete(REQ).text
    from vlmmpc.vlm.base import VLMProtocolError

    with pytest.raises(VLMProtocolError, match="context"):
        smollm2.complete(VLMRequest(system="s", user="word " * 5000, max_tokens=16))
    with pytest.raises(VLMConfigError, match="image"):  # no projector: never sent, and refused if forced
        smollm2.supports_images = True
        try:
            smollm2.complete(VLMRequest(system="s", user="u", image=__file__, max_tokens=8))
        finally:
            smollm2.supports_images = False


def test_stale_slot_folders_of_dead_processes_are_removed(tmp_path):
    """A killed worker cannot remove its slot folder (≈ 15 MB per saved prefix): the next
    client removes folders whose process is gone, and the saved prefixes that versions before
    the fix left beside their folder — nothing of a live process."""
    import subprocess
    import sys

    if os.name != "posix":
        pytest.skip("the clean-up runs on POSIX only")
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(done.stdout)  # exited: its pid is free (reused only after the pid space wraps)
    pre = L.SLOT_PREFIX

    def folder(name):
        d = tmp_path / name
        d.mkdir()
        (d / "base-x.bin").write_bytes(b"kv")
        return d

    stale = folder(f"{pre}{dead}-ab_12")
    mine = folder(f"{pre}{os.getpid()}-cd34")
    parent = folder(f"{pre}{os.getppid()}-ef56")
    old_style = folder(f"{pre}k7xyq2dl")  # an old folder (no pid): left alone
    orphan = tmp_path / f"{pre}07cr_lk4base-4fc5.bin"  # an old leak whose folder is gone
    orphan2 = tmp_path / f"{pre}vx3kd746base.bin"  # an older name of the same leak
    kept = tmp_path / f"{pre}k7xyq2dlbase-4fc5.bin"  # its folder still exists: maybe in use
    other = tmp_path / "unrelated-base-1.bin"
    for f in (orphan, orphan2, kept, other):
        f.write_bytes(b"kv")
    removed = L.remove_stale_slot_folders(tmp_path)
    assert sorted(removed) == sorted([stale, orphan, orphan2])
    assert not stale.exists() and not orphan.exists() and not orphan2.exists()
    assert all(p.exists() for p in (mine, parent, old_style, kept, other))
    assert L.remove_stale_slot_folders(tmp_path) == []  # idempotent


def test_the_slot_folder_is_named_with_the_pid():
    d = L.slot_folder()
    try:
        assert Path(d.name).name.startswith(f"{L.SLOT_PREFIX}{os.getpid()}-")
    finally:
        d.cleanup()


# ---------------------------------------------------------------------------------------------
# answer_decoding: fill_in
# ---------------------------------------------------------------------------------------------


def test_fill_in_skeleton_applies_to_theta_answers_only():
    from vlmmpc.policies import plan_schema

    fields = L.fill_in_fields(theta_schema(20.0, reasoning=False))
    assert [f[2] for f in fields] == ["N", "Q", "R", "Q_h", "v_d", "h_d"]
    skeleton = "".join(before + "{}" + sep for before, sep, _k, _s in fields)
    assert skeleton == '{"N": {}, "Q": {}, "R": {}, "Q_h": {}, "v_d": {}, "h_d": {}}'
    assert fields[0][3] == {"type": "integer", "minimum": 5, "maximum": 30}
    # a string (its commas would end the value), a list, a free object: the grammar path
    assert L.fill_in_fields(theta_schema(20.0, reasoning=True)) is None
    assert L.fill_in_fields(plan_schema(reasoning=False)) is None
    assert L.fill_in_fields({"type": "object", "properties": {"N": {"type": "integer"}}}) is None  # extra keys allowed
    assert L.fill_in_fields(None) is None
    g = L.fill_in_grammar({"type": "number", "minimum": 0}, ",")
    # the value's type, not its bounds (validated and clamped in code, as for the grammar path)
    assert g.startswith("%llguidance") and 'start: val ","' in g and '"type": "number"' in g and "minimum" not in g


def test_fill_in_is_a_config_choice_keyed_apart_in_the_cache(gguf, tmp_path):
    from pydantic import ValidationError

    from vlmmpc.experiment import VLMSection
    from vlmmpc.vlm.cache import CachedClient, ResponseCache

    with pytest.raises(VLMConfigError, match="answer_decoding"):
        L.LlamaCppClient(gguf, answer_decoding="fast")
    with pytest.raises(ValidationError, match="answer_decoding"):
        VLMSection(answer_decoding="fast")
    # the other backends ignore it: a controller overriding the backend (TABLE 6) still validates
    assert VLMSection(backend="openai", answer_decoding="fill_in").backend == "openai"
    cache = ResponseCache(tmp_path / "r.sqlite")
    g, f = (CachedClient(L.LlamaCppClient(gguf, answer_decoding=d, n_threads=1), cache) for d in ("grammar", "fill_in"))
    assert g.key(REQ) != f.key(REQ)
    assert pickle.loads(pickle.dumps(L.LlamaCppClient(gguf, answer_decoding="fill_in"))).answer_decoding == "fill_in"


def test_fill_in_answers_follow_the_schema_and_count_their_tokens():
    _smollm2()
    schema = theta_schema(20.0, reasoning=False)
    req = VLMRequest(system=REQ.system, user=REQ.user, json_schema=schema, max_tokens=64)
    c = L.LlamaCppClient(n_threads=1, n_ctx=2048, answer_decoding="fill_in")
    r1, r2 = c.complete(req), c.complete(req)
    assert r1.text == r2.text and r1.finish_reason == "stop"
    theta = json.loads(r1.text)
    assert list(theta) == ["N", "Q", "R", "Q_h", "v_d", "h_d"] and isinstance(theta["N"], int)
    assert all(isinstance(theta[k], (int, float)) for k in theta)
    t = c.last_timings
    assert t["fill_in_decoded_n"] >= 6 and t["fill_in_forced_n"] > 0
    assert r1.completion_tokens == t["fill_in_decoded_n"] + t["fill_in_forced_n"] == t["predicted_n"]
    assert t["cache_n"] > 0  # the second call reused the first one's prompt
    # a schema it does not apply to goes through the grammar, and the budget is respected
    plan = c.complete(VLMRequest(system="s", user="Give s as a list of 6 numbers.",
                                 json_schema={"type": "object", "properties": {"s": {"type": "array", "items": {"type": "number"}}},
                                              "required": ["s"]}, max_tokens=40))
    assert plan.text.lstrip().startswith("{") and "fill_in_decoded_n" not in c.last_timings
    short = c.complete(VLMRequest(system=REQ.system, user=REQ.user, json_schema=schema, max_tokens=16))
    assert short.finish_reason == "length" and short.completion_tokens <= 16 + 8  # + the last key's skeleton
    with pytest.raises(ValueError):
        json.loads(short.text)  # cut short: the policy re-asks or keeps the θ in force


def test_action_prompts_start_from_their_own_saved_prefix(smollm2):
    """LLM-to-Action prompts have a fixed prefix too (``action_steps.j2``): a scene's first
    action call reuses it even right after θ prompts, and its answers do not depend on the
    prompts asked before."""
    from vlmmpc.policies import plan_schema
    from vlmmpc.prompting.generator import PromptGenerator
    from vlmmpc.types import DrivingParams

    gen = PromptGenerator(reasoning=False)
    mem = DrivingParams(N=12, R=1.5, Q_h=2.0, v_d=8.0, h_d=2.0)
    st = SimpleNamespace(t=0.0, text=lambda: "Ego speed 7.0 m/s; preceding vehicle 15 m ahead.")
    act, theta = gen.action(mem, None, st), gen.initial(mem, None, st)
    assert act.fixed_prefix and act.user.startswith(act.fixed_prefix)

    def ask(p, schema):
        return smollm2.complete(VLMRequest(system=p.system, user=p.user, json_schema=schema, max_tokens=48,
                                           fixed_prefix=p.fixed_prefix)).text

    smollm2.reset_state()
    alone = ask(act, plan_schema(reasoning=False))
    smollm2.reset_state()
    ask(theta, theta_schema(20.0, reasoning=False))  # the slots now hold the θ prompts' prefix
    after = ask(act, plan_schema(reasoning=False))
    n_reused = smollm2.last_timings.get("cache_n", 0)
    assert after == alone
    assert n_reused > 150  # the system prompt and the steps/answer format (≈ 460 characters)


def test_model_load_is_not_part_of_the_first_calls_latency():
    """The first call of a worker loads the model (seconds): its recorded response time — what
    `latency: measured` applies, TABLE 6 and the cache replay — is the answer's alone."""
    import time

    _smollm2()
    c = L.LlamaCppClient(n_threads=1, n_ctx=2048)
    real = c._load

    def slow_load():  # a load that takes 3 s more than this machine's
        if c._server is None:
            time.sleep(3.0)
        return real()

    c._load = slow_load
    t0 = time.perf_counter()
    r = c.complete(REQ)
    wall = time.perf_counter() - t0
    assert wall > 3.0 and 0 < r.latency_s < wall - 2.9

"""Upper-layer policies in the closed loop, with a scripted client (no model needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlmmpc.control.mpc import MPCConfig
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate
from vlmmpc.memory import ReferenceMemory
from vlmmpc.policies import LLMMPCPolicy, LLMToActionPolicy, VLMMPCPolicy, parse_plan
from vlmmpc.prompting import PromptGenerator
from vlmmpc.sim import simulate
from vlmmpc.types import DrivingParams
from vlmmpc.vlm import AnswerError, CachedClient, ResponseCache, ScriptedClient, VLMTimeout, VLMUnavailable
from vlmmpc.vlm.base import file_sha256

MEM = ReferenceMemory.load()
QP = MPCConfig(backend="qpoases")
A = DrivingParams(N=12, Q=1.0, R=2.0, Q_h=1.5, v_d=4.0, h_d=2.0)
B = DrivingParams(N=15, Q=1.0, R=3.0, Q_h=2.0, v_d=3.0, h_d=3.0)


def js(th: DrivingParams, reasoning="ok") -> str:
    return json.dumps({"reasoning": reasoning, **th.as_dict()})


class FakeEnvEncoder:
    """Stand-in for the CLIP environment encoder: says rain and night, records its calls."""

    def __init__(self, rain=True, night=True):
        self.rain, self.night, self.calls = rain, night, []

    def describe(self, image_path, scene):
        self.calls.append(image_path)
        rain, night = self.rain, self.night

        class Desc:
            def text(self):
                return f"Weather: {'rainy' if rain else 'clear'}; Lighting: {'night' if night else 'daytime'}"

        d = Desc()
        d.rain, d.night = rain, night
        return d


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth1")
    generate(root / "data", n_scenes=1, images=True)
    sc = load_scenes(root / "data", cache_dir=root / "c")[0]
    assert sc.t[-1] > 15.0 and all(i is not None for i in sc.images)
    return sc


def _run(scene, policy):
    return simulate(scene, MEM.lookup(scene.tags), policy, mpc=QP)


def test_vlm_mpc_calls_every_5s_and_answers_take_effect_after_latency(scene):
    client = ScriptedClient([js(A), js(B), js(A), js(B)], latency_s=[1.2, 0.7, 2.3, 0.4])
    enc = FakeEnvEncoder()
    res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), enc, MEM))
    calls, tr, mem = res.calls, res.trajectory, MEM.lookup(scene.tags)
    assert [c["t_call"] for c in calls] == [0.0, 5.0, 10.0, 15.0]
    assert [c["call_index"] for c in calls] == [0, 1, 2, 3] and len(enc.calls) == 4
    assert [c["t_effective"] for c in calls] == pytest.approx([1.2, 5.7, 12.3, 15.4])
    v_d = tr.set_index(np.round(tr.t, 6))["v_d"]
    assert (tr.loc[tr.t < 1.2 - 1e-9, "v_d"] == mem.v_d).all()  # memory until the first answer
    assert v_d[1.3] == A.v_d and v_d[5.6] == A.v_d and v_d[5.8] == B.v_d
    assert v_d[12.2] == B.v_d and v_d[12.4] == A.v_d and v_d[15.5] == B.v_d
    assert (tr.loc[(tr.t > 1.3) & (tr.t < 5.6), "N"] == A.N).all()
    for i, c in enumerate(calls):
        assert len(c["prompt_sha256"]) == 64 and c["image_sent"] and c["valid_first"] and c["valid"]
        assert c["image_sha256"] == file_sha256(client.requests[i].image) and c["image_sha256"]
        assert c["fallback"] == "" and c["error"] == "" and not c["cached"] and c["attempts"] == 1
        assert json.loads(c["theta"]) == (A if i % 2 == 0 else B).as_list()
        assert json.loads(c["turn_latencies"]) == [pytest.approx(c["latency"])]
    assert len({c["prompt_sha256"] for c in calls}) == 4
    # the first prompt is eq. 7 with the memory of the ground-truth cell, later ones eq. 8
    assert calls[0]["prompt_kind"] == "initial" and all(c["prompt_kind"] == "update" for c in calls[1:])
    assert "Reference memory" in client.requests[0].user and "Reference memory" not in client.requests[1].user
    assert f"v_d = {A.v_d:g} m/s" in client.requests[1].user  # θ_prev in the update
    assert "rainy" in client.requests[0].user and client.requests[0].image.endswith(".jpg")
    assert not res.collisions


def test_memory_key_perceived_uses_the_environment_encoder(scene):
    mem_gt = MEM.lookup(scene.tags)
    assert scene.tags.cell == (False, False, False)
    mem_p = MEM.lookup((True, False, False))
    assert mem_p != mem_gt  # TABLE 2: rain by day differs from clear by day
    for key, want, tag in (("perceived", mem_p, "rain=1,night=0"), ("ground_truth", mem_gt, "rain=0,night=0")):
        client = ScriptedClient([js(A)] * 4)
        enc = FakeEnvEncoder(rain=True, night=False)
        res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), enc, MEM, memory_key=key))
        assert f"R = {want.R:g}, Q_h = {want.Q_h:g}" in client.requests[0].user
        assert res.calls[0]["memory_cell"].startswith(tag)


def test_invalid_answer_keeps_previous_theta_and_is_a_fallback(scene):
    bad = '{"N": 50, "Q": 1, "R": 2, "Q_h": 1, "v_d": 4, "h_d": 0.1}'
    client = ScriptedClient([js(A), bad, bad, bad, js(B), js(A)], latency_s=0.5)
    res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), FakeEnvEncoder(), MEM, retries=2))
    c = res.calls
    assert c[1]["valid"] is False and c[1]["valid_first"] is False and c[1]["attempts"] == 3
    assert c[1]["fallback"] == "previous" and c[1]["theta"] == "" and "N must be in [5, 30]" in c[1]["error"]
    assert c[1]["latency"] == pytest.approx(1.5) and len(json.loads(c[1]["turn_latencies"])) == 3
    assert "N must be in [5, 30], got 50" in client.requests[2].user  # re-asked with the error
    tr = res.trajectory
    assert (tr.loc[(tr.t > 1.0) & (tr.t < 10.5 - 1e-9), "v_d"] == A.v_d).all()  # A stays in force
    assert (tr.loc[tr.t > 10.6, "N"].iloc[:10] == B.N).all()
    assert c[2]["valid"] and c[2]["fallback"] == ""


def test_garbage_and_transport_errors_complete_the_scene(scene):
    client = ScriptedClient(["", "x" * 1_000_000, "{truncated", VLMTimeout("no answer within 60 s"),
                             VLMUnavailable("connection refused"), "[1, 2]", "fast please"], latency_s=0.3,
                            cycle=True)
    res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), FakeEnvEncoder(), MEM, retries=2))
    mem = MEM.lookup(scene.tags)
    assert len(res.trajectory) == int(scene.t[-1] / 0.1 + 1e-9) + 1  # completed
    assert [c["fallback"] for c in res.calls] == ["memory"] * 4
    assert not any(c["valid"] for c in res.calls)
    assert (res.trajectory["v_d"] == mem.v_d).all()
    assert any("VLMTimeout" in c["error"] for c in res.calls)
    assert any("VLMUnavailable" in c["error"] for c in res.calls)
    assert all(len(c["raw_text"]) <= 20_100 for c in res.calls)


def test_a_timeout_keeps_the_upper_layer_busy(scene):
    """A scripted 60 s timeout at t = 0: the later calls are skipped until it has "returned"."""
    client = ScriptedClient([VLMTimeout("no answer within 60 s")], latency_s=60.0)
    res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), FakeEnvEncoder(), MEM))
    assert res.calls[0]["fallback"] == "memory" and len(client.requests) == 1
    assert all(c.get("skipped") == "upper layer busy" for c in res.calls[1:])


def test_no_env_ablation_and_text_only_client(scene):
    client = ScriptedClient([js(A)] * 4, supports_images=False)
    gen = PromptGenerator(include_environment=False)
    res = _run(scene, VLMMPCPolicy(client, gen, None, MEM))
    for c, r in zip(res.calls, client.requests):
        assert r.image is None and not c["image_sent"] and c["image_sha256"] == "" and c["env_text"] == ""
        assert "Weather" not in r.user and "attached" not in r.user
    assert "rain:" not in client.requests[0].user  # no_env: the memory cell is not named either


def test_llm_mpc_makes_exactly_one_call(scene):
    client = ScriptedClient([js(B)], latency_s=0.8)
    res = _run(scene, LLMMPCPolicy(client, PromptGenerator(), MEM))
    assert len(res.calls) == 1 and len(client.requests) == 1
    req = client.requests[0]
    assert req.image is None and "Reference memory" in req.user and "attached" not in req.user
    assert res.calls[0]["image_sha256"] == "" and not res.calls[0]["image_sent"]
    tr = res.trajectory
    assert (tr.loc[tr.t >= 0.9, "v_d"] == B.v_d).all()


def test_cached_client_replays_the_same_run(scene, tmp_path):
    db = tmp_path / "resp.sqlite"
    answers = [js(A), "garbage", js(B), js(A), js(B)]
    r1 = _run(scene, VLMMPCPolicy(CachedClient(ScriptedClient(answers, latency_s=[1.1, 0.4, 0.6, 2.2, 0.9]),
                                               ResponseCache(db)), PromptGenerator(), FakeEnvEncoder(), MEM))
    r2 = _run(scene, VLMMPCPolicy(CachedClient(ScriptedClient([]), ResponseCache(db)), PromptGenerator(),
                                  FakeEnvEncoder(), MEM))
    assert all(c["cached"] for c in r2.calls) and not any(c["cached"] for c in r1.calls)
    assert [c["t_effective"] for c in r1.calls] == [c["t_effective"] for c in r2.calls]
    assert [c["theta"] for c in r1.calls] == [c["theta"] for c in r2.calls]
    np.testing.assert_array_equal(r1.trajectory["v"].to_numpy(), r2.trajectory["v"].to_numpy())


# ---------------------------------------------------------------------------------------------
# llm_to_action
# ---------------------------------------------------------------------------------------------


def test_parse_plan():
    assert parse_plan('{"s": [2, 4, 6, 8, 10, 12]}') == [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]
    assert parse_plan('Plan:\n```json\n{"reasoning": "slow", "s": [1,2,3,4,5,6]}\n```') == [1, 2, 3, 4, 5, 6]
    assert parse_plan("[0, 0, 0, 0, 0, 0]") == [0.0] * 6
    for bad, match in [("", "empty"), ('{"s": [1, 2, 3]}', "6 numbers"), ('{"s": [3, 2, 4, 5, 6, 7]}', "non-decreasing"),
                       ('{"s": [-1, 2, 3, 4, 5, 6]}', "non-decreasing"), ('{"s": [1, 2, 3, "x", 5, 6]}', "number"),
                       ('{"s": [30, 31, 32, 33, 34, 35]}', "maximum speed"), ("go fast", "no JSON")]:
        with pytest.raises(AnswerError, match=match):
            parse_plan(bad)
    assert parse_plan('{"s": [5, 10, 15, 20, 25, 30]}', v_max=10.0)[-1] == 30.0
    with pytest.raises(AnswerError):
        parse_plan('{"s": [5, 10, 15, 20, 25, 30]}', v_max=5.0)


def test_llm_to_action_logs_plans_and_leaves_theta(scene):
    client = ScriptedClient(['{"s": [2, 4, 6, 8, 10, 12]}', "nonsense", "nonsense", "nonsense",
                             '{"s": [1, 2, 3, 4, 5, 6]}', '{"s": [0, 0, 0, 0, 0, 0]}'], latency_s=0.5)
    res = _run(scene, LLMToActionPolicy(client, PromptGenerator(), MEM))
    c = res.calls
    assert [x["t_call"] for x in c] == [0.0, 5.0, 10.0, 15.0]
    assert json.loads(c[0]["plan"]) == [2, 4, 6, 8, 10, 12] and c[0]["theta"] == ""
    assert json.loads(c[0]["plan_t"]) == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert c[1]["plan"] == "" and c[1]["fallback"] == "previous" and c[1]["attempts"] == 3
    assert all(r.image is None for r in client.requests) and '"s"' in client.requests[0].user
    assert (res.trajectory["v_d"] == MEM.lookup(scene.tags).v_d).all()  # follower not wired yet


def test_works_with_the_real_environment_description(scene):
    """The other half of perception (perception/environment.py): its tag-based encoder plugs in."""
    envmod = pytest.importorskip("vlmmpc.perception.environment")
    client = ScriptedClient([js(A)] * 4)
    res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), envmod.SceneTagsEncoder(), MEM,
                                   memory_key="perceived"))
    assert all(c["valid"] for c in res.calls)
    assert "Lighting: daytime" in client.requests[0].user and "Lighting: daytime" in res.calls[0]["env_text"]


def test_a_step_without_a_camera_frame_gets_no_environment_description(scene):
    """A CLIP-like encoder is not asked to describe a missing frame (it would fail on it); the
    call goes on without E_t. An encoder that does not need the image is still asked."""
    import dataclasses

    no_frames = dataclasses.replace(scene, images=[None] * len(scene.images))

    class NeedsFrame(FakeEnvEncoder):
        def describe(self, image_path, scene):
            assert image_path is not None, "asked to describe a missing frame"
            return super().describe(image_path, scene)

    enc, client = NeedsFrame(), ScriptedClient([js(A)] * 4)
    res = _run(no_frames, VLMMPCPolicy(client, PromptGenerator(), enc, MEM))
    made = [c for c in res.calls if not c.get("skipped")]
    assert len(made) == 4 and not enc.calls and all(c["env_text"] == "" and not c["image_sent"] for c in made)
    assert all("Weather" not in r.user for r in client.requests)
    tags = FakeEnvEncoder()
    tags.needs_image = False
    _run(no_frames, VLMMPCPolicy(ScriptedClient([js(A)] * 4), PromptGenerator(), tags, MEM))
    assert tags.calls == [None] * 4


def test_clamped_answer_is_used_but_not_valid_first(scene):
    # issue #10 item 6: with clamp on (the embedded default) N=50, v_d=35 is clamped and used,
    # but calls.csv must not count it as valid on the first attempt
    wild = json.dumps({"N": 50, "Q": 1, "R": 2.0, "Q_h": 1.5, "v_d": 35, "h_d": 2.0})
    client = ScriptedClient([wild, js(A)], latency_s=0.5, cycle=True)
    res = _run(scene, VLMMPCPolicy(client, PromptGenerator(), FakeEnvEncoder(), MEM, clamp=True))
    c = res.calls
    assert c[0]["valid"] and not c[0]["valid_first"] and c[0]["attempts"] == 1
    assert json.loads(c[0]["theta"])[0] == 30 and json.loads(c[0]["theta"])[4] == 20.0
    assert len(json.loads(c[0]["clamped"])) == 2 and c[0]["fallback"] == ""
    assert c[1]["valid_first"] and c[1]["clamped"] == ""
    from vlmmpc.experiment import metrics_row

    row = metrics_row(scene, "vlm_mpc", res)
    assert row["calls_clamped"] == 2 and row["calls_valid_first"] == row["n_calls"] - 2
    assert row["calls_valid"] == row["n_calls"]

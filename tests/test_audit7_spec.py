"""Audit 7 (spec conformance, SPEC §1–§4, §7): regression tests for deviations found by reading the
code line by line against SPEC.md and checking by small experiments.

Each test that is not marked as a property check failed on the code as audited (97c14ff), for the
reason in its docstring, and passes since its fix. They use a 16-scene synthetic set without images (generated once, ≈ 3 s), the
daqp backend and scripted / local fake VLM servers (no model).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from vlmmpc.control.mpc import MPCConfig
from vlmmpc.data.synthetic import generate
from vlmmpc.memory import ReferenceMemory
from vlmmpc.perception.environment import EnvironmentDescription, SceneTagsEncoder
from vlmmpc.policies import VLMMPCPolicy
from vlmmpc.prompting.generator import PromptGenerator
from vlmmpc.sim import SimConfig, replay_log, simulate
from vlmmpc.vlm.base import VLMUnavailable
from vlmmpc.vlm.fake import ScriptedClient

GOOD = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})


@pytest.fixture(scope="module")
def scenes16(tmp_path_factory):
    import vlmmpc as vm

    root = tmp_path_factory.mktemp("audit7_synth")
    generate(root, n_scenes=16, seed=0, images=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no camera image" notes of a --no-images set
        return {s.name: s for s in vm.load_scenes(dataroot=root, source="synthetic")}


@pytest.fixture()
def with_frames(tmp_path):
    """A scene copy whose every keyframe has a (tiny) CAM_FRONT frame, so an image controller
    attaches it."""
    from PIL import Image

    img = tmp_path / "frame.jpg"
    Image.new("RGB", (32, 24), (90, 90, 90)).save(img)

    def _f(scene):
        return dataclasses.replace(scene, images=(str(img),) * len(scene.t))
    return _f


# ---------------------------------------------------------------------------------------------
# SPEC §4: "Capability mismatch is an error, not a fallback"
# ---------------------------------------------------------------------------------------------

#: what llama.cpp's server answers to an image part without a vision projector (HTTP 500)
_NO_VISION = (b'{"error":{"code":500,"message":"image input is not supported - hint: if this is '
              b'unexpected, you may need to provide the mmproj","type":"server_error"}}')


class _TextOnlyServer(BaseHTTPRequestHandler):
    """An OpenAI-compatible server without a vision projector: a request with an image part gets
    HTTP 500 "image input is not supported"; a text-only one a valid θ."""

    def log_message(self, *args):
        pass

    def do_POST(self):  # noqa: N802
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        has_image = isinstance(body["messages"][1]["content"], list)
        if has_image:
            out, code = _NO_VISION, 500
        else:
            out, code = json.dumps({"choices": [{"message": {"content": GOOD}}]}).encode(), 200
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)


@pytest.fixture()
def text_only_server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _TextOnlyServer)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{srv.server_port}/v1"
    srv.shutdown()
    srv.server_close()


def test_a_server_that_refuses_images_fails_the_image_controller_at_its_first_call(
        scenes16, with_frames, text_only_server):
    """SPEC §4: "a backend or server that refuses images (e.g. an OpenAI-compatible server without
    a vision projector: HTTP 500 'image input is not supported') fails an image controller at its
    first call with a message naming the server and the fix (a vision model, or
    `vlm.send_image: false` ...)". Observed: the HTTP 500 is a ``VLMProtocolError``, which
    ``vlm.base.ask`` treats like any transport error — every call of the scene is a
    ``transport_error`` with fallback "memory", the run completes and its numbers are the memory
    θ̄'s (only the end-of-run "every call failed" warning hints at it, and `vlmmpc run` re-asks the
    model on every re-run). Expected: an exception at the first call naming the image refusal."""
    from vlmmpc.vlm.openai_compat import OpenAICompatClient

    scene = with_frames(scenes16["scene-0061"])
    mem = ReferenceMemory.load()
    client = OpenAICompatClient(text_only_server, "text-only-model", timeout_s=5)
    policy = VLMMPCPolicy(client, PromptGenerator(), SceneTagsEncoder(), mem)
    with pytest.raises(Exception, match="(?i)image input is not supported") as info:
        simulate(scene, mem.lookup(scene.tags), policy, mpc=MPCConfig(backend="daqp"),
                 cfg=SimConfig(latency="none"))
    assert not isinstance(info.value, AssertionError)


def test_the_embedded_backends_image_refusal_is_not_a_transport_fallback(scenes16, with_frames):
    """The embedded llama.cpp client turns llama.cpp's "image input is not supported" into a
    ``VLMConfigError`` (vlm/llamacpp.py, on purpose), but ``VLMConfigError`` subclasses
    ``VLMError`` and ``ask`` catches every ``VLMError`` as a transport error: the capability
    mismatch falls back silently here too (SPEC §4: "an error, not a fallback")."""
    from vlmmpc.vlm.base import VLMConfigError

    scene = with_frames(scenes16["scene-0061"])
    mem = ReferenceMemory.load()
    err = VLMConfigError("llama.cpp rejected the request: image input is not supported")
    client = ScriptedClient([err], cycle=True, name="llamacpp", model="textonly.gguf")
    policy = VLMMPCPolicy(client, PromptGenerator(), SceneTagsEncoder(), mem)
    with pytest.raises(Exception, match="(?i)image input is not supported"):
        simulate(scene, mem.lookup(scene.tags), policy, mpc=MPCConfig(backend="daqp"),
                 cfg=SimConfig(latency="none"))


# ---------------------------------------------------------------------------------------------
# SPEC §4: memory lookup key "perceived" and "until the first answer arrives ... memory"
# ---------------------------------------------------------------------------------------------


class _PerceivesRain:
    """E_t that sees rain in a dry scene (what CLIP may do on a wet-looking frame)."""

    needs_image = False

    def describe(self, image, scene):
        return EnvironmentDescription(weather="rainy", lighting="daytime", road_type="urban road")


def test_perceived_memory_key_puts_the_perceived_cell_in_force_before_the_first_answer(scenes16):
    """SPEC §4: "Reference memory M(E_t) ... Lookup key: rain and night from the environment
    encoder (perceived) or from scene tags (ground truth), per config" and "Until the first answer
    arrives the MPC uses the reference-memory parameters". With ``memory_key="perceived"`` the
    prompt's M(E₀) and calls.csv's ``memory_cell`` are the perceived cell (rain=1: R 1.15, Q_h
    1.99, v_d 5.09, h_d 2.55), but the θ the MPC drives with before the first answer — and for the
    whole scene when every call fails (``fallback`` "memory") — is the ground-truth cell's
    (R 1.68, Q_h 2.75, v_d 6.44, h_d 2.60): ``UpperLayerMPC.run`` always passes
    ``memory.lookup(scene.tags)``. Expected: the memory θ in force equals the M(E₀) the run
    reports."""
    scene = scenes16["scene-0061"]  # the (rain, night, intersection) = (0, 0, 0) cell
    assert not any(scene.tags.cell)
    mem = ReferenceMemory.load()
    client = ScriptedClient([VLMUnavailable("server down")], cycle=True)
    policy = VLMMPCPolicy(client, PromptGenerator(), _PerceivesRain(), mem, memory_key="perceived")
    from vlmmpc.controllers import UpperLayerMPC

    ctl = UpperLayerMPC(memory=mem, mpc=MPCConfig(backend="daqp", front_offset=scene.ego.rear_axle_to_front),
                        sim=SimConfig(latency="fixed", fixed_latency=1.0), policy=policy, name="vlm_mpc")
    res = ctl.run(scene)
    first = res.calls[0]
    assert first["memory_cell"].startswith("rain=1,night=0,intersection=0,perceived")
    assert first["fallback"] == "memory"
    perceived = mem.lookup((True, False, False))
    in_force = res.trajectory[["R", "Q_h", "v_d", "h_d"]].iloc[0].to_dict()
    assert in_force == pytest.approx({"R": perceived.R, "Q_h": perceived.Q_h, "v_d": perceived.v_d,
                                      "h_d": perceived.h_d})


# ---------------------------------------------------------------------------------------------
# SPEC §2: the logged drive is scored with the same obstacle selection as the MPC
# ---------------------------------------------------------------------------------------------


def test_the_logged_drive_uses_the_runs_braking_limit_and_lag_for_the_yield_look_ahead(scenes16):
    """SPEC §2: the crossing-traffic look-ahead "is never shorter than the ego's own stopping time
    at that moment, v/|u_min| + τ + 0.5 s"; ``replay_log``'s docstring: ``mpc`` "supplies the
    braking limit and engine lag of the yield look-ahead" so the logged drive's metrics compare
    with the simulated controllers'. But ``controllers.RealWorld.run`` calls ``replay_log(scene,
    self.sim)`` without the run's MPC config, so the ``real_world`` rows always use u_min = −3.5,
    τ = 0.5 whatever ``mpc.u_min`` / ``mpc.tau`` say (scene-0001 with u_min −1, τ 2: 32 steps whose
    respected obstacle — ``gap``, ``obstacle_kind``, and so the PET segments and ``pet_paper`` —
    differ from a replay with the run's values). Expected: the same obstacles as
    ``replay_log(scene, sim, run's MPCConfig)``."""
    from vlmmpc.experiment import RunConfig, build_controllers

    cfg = RunConfig.model_validate({"controllers": [{"name": "real_world"}, {"name": "mpc"}],
                                    "mpc": {"u_min": -1.0, "tau": 2.0}})
    ctls = build_controllers(cfg)
    scene = scenes16["scene-0001"]
    got = ctls["real_world"].run(scene).trajectory
    want = replay_log(scene, cfg.sim_config(), cfg.mpc_config()).trajectory
    np.testing.assert_array_equal(got["obstacle_kind"].to_numpy(), want["obstacle_kind"].to_numpy())
    np.testing.assert_allclose(got["gap"].to_numpy(), want["gap"].to_numpy(), equal_nan=True)


# ---------------------------------------------------------------------------------------------
# SPEC §4: "Every call is logged with ... raw text, ... tokens and latency (each turn)"
# ---------------------------------------------------------------------------------------------


def test_a_reasked_call_keeps_the_raw_text_of_its_first_answer(scenes16):
    """SPEC §4: "Every call is logged with prompt hash, image hash, raw text, parsed θ, validity,
    attempts, tokens and latency (each turn)". A call whose first answer was unusable and whose
    re-ask succeeded keeps only the *last* answer in ``raw_text`` (policies._row: ``ans.raw_text``);
    the first answer's text — the one that decides the completion rate "as answered" (SPEC §7) —
    is in no column of calls.csv nor in the result JSON (``turn_errors`` has only the parser's
    message, ``prompt_tokens`` is summed over turns). Expected: every turn's raw text in the row."""
    scene = scenes16["scene-0061"]
    mem = ReferenceMemory.load()
    first = "I would drive carefully, maybe N around 40?"
    client = ScriptedClient([first, GOOD], latency_s=0.2)
    policy = VLMMPCPolicy(client, PromptGenerator(), SceneTagsEncoder(), mem, update_interval=None)
    res = simulate(scene, mem.lookup(scene.tags), policy, mpc=MPCConfig(backend="daqp"),
                   cfg=SimConfig(latency="none"))
    row = res.calls[0]
    assert row["attempts"] == 2 and row["valid"] and not row["valid_first"]
    assert any(first in str(v) for v in row.values()), "the first turn's answer was not logged"


# ---------------------------------------------------------------------------------------------
# SPEC §7: completion rate and response time (property checks, verified here)
# ---------------------------------------------------------------------------------------------


def test_table6_recomputed_from_calls_csv_property(scenes16, tmp_path):
    """Property check (passes): TABLE 6's completion shares, clamped and fallback counts and
    latency mean/median/p95 equal an independent recomputation from calls.csv's per-turn columns
    (valid first = one turn, no error in it, no transport error, not clamped; a scene all valid =
    every call valid after the re-asks and none clamped), on a scripted run with valid,
    out-of-bounds (clamped), unparsable and timed-out answers."""
    import pandas as pd

    import vlmmpc.experiment as E
    from vlmmpc.experiment import RunConfig, run_experiment
    from vlmmpc.report import completion_table
    from vlmmpc.vlm.base import VLMTimeout

    oob = json.dumps({"N": 50, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
    answers = [GOOD, oob, GOOD, "garbage", GOOD, VLMTimeout("t/o"), GOOD, GOOD, oob]
    cfg = RunConfig.model_validate({
        "name": "audit7", "controllers": [{"name": "vlm_mpc"}], "memory_key": "ground_truth",
        "vlm": {"clamp": True, "retries": 1, "cache": "none"}, "environment": {"kind": "scene_tags"},
        "mpc": {"backend": "daqp"}, "sim": {"latency": "measured"}, "executor": {"kind": "serial"}})
    orig = E.make_client
    E.make_client = lambda v: ScriptedClient(answers, latency_s=[0.3, 1.1, 2.5, 0.7, 6.0, 0.2, 0.9], cycle=True)
    try:
        scenes = [scenes16[n] for n in ("scene-0061", "scene-0001", "scene-0002")]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run_experiment(cfg, tmp_path, scenes=scenes)
    finally:
        E.make_client = orig
    calls = pd.read_csv(tmp_path / "calls.csv")
    made = calls[calls["skipped"].isna()] if "skipped" in calls else calls
    g = made[made.controller == "vlm_mpc"]
    clamped = g["clamped"].fillna("").astype(str).str.len() > 2
    first_ok = g["turn_errors"].map(lambda s: json.loads(s)[0] == "")
    vf = (g["attempts"] == 1) & first_ok & ~g["transport_error"].astype(bool) & ~clamped
    ok = g["valid"].astype(bool) & ~clamped
    scenes_ok = ok.groupby(g["scene_name"]).all()
    lat = g["latency"].astype(float)
    t6 = completion_table(calls, ["vlm_mpc"]).loc["vlm_mpc"]
    assert t6["valid first attempt (%)"] == pytest.approx(100 * vf.mean())
    assert t6["scenes all valid (%)"] == pytest.approx(100 * scenes_ok.mean())
    assert t6["clamped"] == int(clamped.sum())
    assert t6["fallbacks"] == int((~g["valid"].astype(bool)).sum())
    assert (t6["latency mean (s)"], t6["median (s)"], t6["p95 (s)"]) == pytest.approx(
        (lat.mean(), lat.median(), np.percentile(lat, 95)))
    assert 0 < vf.mean() < 1 and clamped.any() and (~g["valid"].astype(bool)).any()

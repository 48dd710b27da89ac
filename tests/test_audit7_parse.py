"""Audit 7 (parse): the upper layer's answer handling, completion classification and timing.

Each ``test_defect_*`` failed on the code audited (97c14ff, 2026-12-25) for the defect its docstring
names and passes since its fix;
the ``test_property_*`` tests are property checks that passed there.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vlmmpc.control.mpc import MPCConfig
from vlmmpc.controllers import UpperLayerMPC
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate
from vlmmpc.memory import ReferenceMemory
from vlmmpc.policies import VLMMPCPolicy, parse_plan
from vlmmpc.prompting import PromptGenerator
from vlmmpc.sim import SimConfig, simulate
from vlmmpc.types import DrivingParams
from vlmmpc.vlm.base import AnswerError, VLMRequest, ask_theta
from vlmmpc.vlm.cache import CachedClient, ResponseCache
from vlmmpc.vlm.fake import ScriptedClient

MEM = ReferenceMemory.load()
G = {"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5}
F = list(DrivingParams.FIELDS)


def js(**kw) -> str:
    d = dict(G)
    d.update(kw)
    return json.dumps(d)


def raw(**kw) -> str:
    """The answer with values written verbatim (NaN, 1e400, huge integers...)."""
    d = {k: json.dumps(v) for k, v in G.items()}
    d.update(kw)
    return "{" + ", ".join(f'"{k}": {v}' for k, v in d.items()) + "}"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("a7p")
    generate(root / "data", n_scenes=1, seed=0, images=False)
    return load_scenes(root / "data", cache_dir=root / "c")[0]


def _mpc(scene, **kw):
    return MPCConfig(front_offset=scene.ego.rear_axle_to_front, **kw)


# ---------------------------------------------------------------------------------------------
# Defects
# ---------------------------------------------------------------------------------------------

HUGE = "1" + "0" * 400  # a JSON integer beyond float range (json.loads keeps it as a Python int)


@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("key", ["N", "Q", "R", "Q_h", "v_d", "h_d"])
def test_defect_huge_integer_in_theta_answer_is_invalid_not_a_crash(key, clamp):
    """A model answering a 401-digit integer (``"Q": 1000…0``; a runaway grammar-decoded number)
    made ``ask_theta`` raise ``OverflowError`` (``DrivingParams.problems`` / ``validate_and_clamp``
    call ``float()`` on it and catch only TypeError/ValueError): the scene's run failed and
    ``vlmmpc run`` exited 2 with no tables ("runs failed for: scene-…: OverflowError").
    SPEC §4: an invalid answer is re-asked with the validation error, then the θ in force kept —
    never a crash. Expected: the first answer is invalid (not finite), the re-ask's valid θ is used
    (valid_first False, valid True, attempts 2). (N in reject mode is caught by the integer/range
    check first: that case passes, a property check; the other eleven fail.)"""
    client = ScriptedClient([raw(**{key: HUGE}), js()], latency_s=1.0)
    ans = ask_theta(client, VLMRequest(system="s", user="u"), retries=1, clamp=clamp)
    assert not ans.valid_first and ans.valid and ans.attempts == 2
    assert ans.theta.as_list() == [10, 1.0, 1.5, 2.0, 5.0, 2.5]


def test_defect_huge_integer_in_plan_is_invalid_not_a_crash():
    """The LLM-to-Action plan parser: ``math.isfinite(10**400)`` raises ``OverflowError`` instead
    of an :class:`AnswerError` (re-ask). Expected: AnswerError."""
    with pytest.raises(AnswerError):
        parse_plan('{"s": [' + HUGE + ', 4, 6, 8, 10, 12]}')


def test_defect_huge_integer_answer_does_not_abort_the_closed_loop(scene):
    """The same through the closed loop (what `vlmmpc run` does per scene): one such answer ended
    the whole scene with OverflowError. Expected: the call is logged invalid (fallback: the
    memory θ̄ stays), the other calls go on."""
    client = ScriptedClient([raw(Q=HUGE), js(v_d=4.0)], latency_s=0.5, cycle=True)
    pol = VLMMPCPolicy(client, PromptGenerator(), None, MEM, retries=0)
    res = simulate(scene, MEM.lookup(scene.tags), pol, mpc=_mpc(scene), cfg=SimConfig(latency="measured"))
    made = [c for c in res.calls if not c.get("skipped")]
    assert not made[0]["valid"] and made[0]["fallback"] == "memory"
    assert made[1]["valid_first"]


class _PerceivesNight:
    """An E_t encoder that perceives night (the scene's tags say day)."""

    needs_image = False

    def describe(self, image_path, scene):
        class D:
            rain, night = False, True

            def text(self):
                return "Weather: clear; Lighting: night"

        return D()


def test_defect_perceived_memory_key_sets_the_theta_in_force_before_the_first_answer(scene):
    """``memory_key: perceived`` (SPEC §4: the memory's lookup key — rain and night — comes from the
    environment encoder, per config; "until the first answer arrives the MPC uses the
    reference-memory parameters"). The prompt got M(E₀) of the perceived cell (night), but
    the MPC drove the first latency (3.42 s under the shipped fixed latency) — and every later
    ``fallback: memory`` — with the θ̄ of the scene's *ground-truth* cell
    (``UpperLayerMPC.run`` looks up ``scene.tags``): ground truth leaks into a perceived run.
    Expected: before the first answer the trajectory's θ is the perceived cell's θ̄."""
    assert not scene.tags.rain and not scene.tags.night
    perceived = MEM.lookup((False, True, scene.tags.intersection))
    truth = MEM.lookup(scene.tags)
    assert perceived.as_list() != truth.as_list()
    client = ScriptedClient([js(v_d=4.0)], latency_s=0.5, cycle=True)
    pol = VLMMPCPolicy(client, PromptGenerator(), _PerceivesNight(), MEM, memory_key="perceived")
    ctl = UpperLayerMPC(memory=MEM, mpc=_mpc(scene), sim=SimConfig(latency="fixed", fixed_latency=2.0),
                        policy=pol, name="vlm_mpc")
    res = ctl.run(scene)
    assert res.calls[0]["memory_cell"].startswith("rain=0,night=1")
    tr = res.trajectory
    before = tr[tr.t < 2.0 - 1e-9]
    assert np.allclose(before[F].to_numpy(float), np.array(perceived.as_list(), float))


def test_defect_cached_answer_slower_than_the_timeout_is_replayed_as_valid(tmp_path):
    """The response cache key leaves out the timeout (cache.py says so), and a hit is returned
    whatever its recorded latency: an answer recorded in 50 s under ``vlm.timeout_s: 60`` is
    replayed as a valid answer in a run with ``timeout_s: 10`` — where the model itself would have
    timed out (transport error, fallback). The completion rate and θ of a cached run then differ
    from a fresh run of the same config (SPEC §4: cached calls replay so replays are
    deterministic; the timeout bounds every call). Expected: a hit slower than the request's
    timeout is a timeout (transport error, not valid)."""
    cache = ResponseCache(tmp_path / "r.sqlite")
    slow = CachedClient(ScriptedClient([js()], latency_s=50.0, cycle=True), cache)
    slow.complete(VLMRequest(system="s", user="u", timeout_s=60.0))  # recorded under a 60 s timeout
    ans = ask_theta(slow, VLMRequest(system="s", user="u", timeout_s=10.0), retries=0)
    assert slow.hits == 1
    assert ans.transport_error and not ans.valid, (ans.total_latency_s, ans.valid)


def test_defect_valid_large_Q_drives_the_plant_far_beyond_the_input_limits(scene):
    """SPEC §4 puts no upper bound on Q (Q > 0; docs/upper-layer.md: "Q = 2·10⁸ is valid"), while
    SPEC §3's input bounds u ∈ [−3.5, 3] are soft with a fixed ρ = 1e4. A valid answer Q = 1e6
    (the other values TABLE-2-like) makes the slack cheap against the speed term: the MPC commands
    u ≈ −39 m/s² and the simulated car decelerates at ≈ −10.6 m/s² (Q = 2e8: u −308…+218, a −55
    m/s²) — no car can, so that run's RMS^a, PET and collisions describe no physical vehicle.
    Expected: a valid θ keeps the commanded input within the stated bounds up to the soft slack's
    usual overshoot (here < 1 m/s²), e.g. by scaling ρ with the cost weights (the optimum is
    invariant to scaling Q, R, Q_h and ρ together) or by making the input bounds hard."""
    th = DrivingParams(N=10, Q=1e6, R=1.0, Q_h=2.0, v_d=5.0, h_d=2.5)
    assert not th.problems()  # valid per SPEC §4
    tr = simulate(scene, th, mpc=_mpc(scene)).trajectory
    assert tr.u.min() >= -3.5 - 1.0 and tr.u.max() <= 3.0 + 1.0, (tr.u.min(), tr.u.max(), tr.a.min())


# ---------------------------------------------------------------------------------------------
# Properties (passed)
# ---------------------------------------------------------------------------------------------

# answer -> (valid_first, valid, attempts) with retries=1, reject mode; then the clamp-mode triple
# (valid_first, valid, clamped). The second scripted answer is always the good G.
CASES = {
    "plain": (js(), (1, 1, 1), (1, 1, 0)),
    "fenced": ("```json\n" + js() + "\n```", (1, 1, 1), (1, 1, 0)),
    "prose": ("Here: " + js() + " done", (1, 1, 1), (1, 1, 0)),
    "trailing comma": (js()[:-1] + ",}", (1, 1, 1), (1, 1, 0)),
    "numbers as strings": (js(R="1.5", N="10"), (1, 1, 1), (1, 1, 0)),
    "N 10.0": (raw(N="10.0"), (1, 1, 1), (1, 1, 0)),
    "N 10.5": (raw(N="10.5"), (0, 1, 2), (0, 1, 1)),
    "N '10.5'": (js(N="10.5"), (0, 1, 2), (0, 1, 1)),
    "N true": (raw(N="true"), (0, 1, 2), (0, 1, 0)),
    "NaN": (raw(R="NaN"), (0, 1, 2), (0, 1, 0)),
    "Infinity": (raw(Q="Infinity"), (0, 1, 2), (0, 1, 0)),
    "1e400": (raw(R="1e400"), (0, 1, 2), (0, 1, 0)),
    "negative v_d": (js(v_d=-1), (0, 1, 2), (0, 1, 1)),
    "R 0": (js(R=0), (0, 1, 2), (0, 1, 1)),
    "Q 0": (js(Q=0), (0, 1, 2), (0, 1, 1)),
    "bounds low": (js(N=5, Q_h=0, v_d=0, h_d=0.5, R=1e-9), (1, 1, 1), (1, 1, 0)),
    "bounds high": (js(N=30, Q_h=10, v_d=20, h_d=5, R=10), (1, 1, 1), (1, 1, 0)),
    "N 31": (js(N=31), (0, 1, 2), (0, 1, 1)),
    "h_d 5.0001": (js(h_d=5.0001), (0, 1, 2), (0, 1, 1)),
    "own units": (js(v_d="5 m/s", h_d="2.5 s"), (1, 1, 1), (1, 1, 0)),
    "wrong unit": (js(h_d="2.5 m"), (0, 1, 2), (0, 1, 0)),
    "km/h": (js(v_d="18 km/h"), (0, 1, 2), (0, 1, 0)),
    "unicode minus": (js(Q_h="\u22121"), (0, 1, 2), (0, 1, 0)),
    "comma decimal": (js(R="0,5"), (0, 1, 2), (0, 1, 0)),
    "scientific": (raw(R="15e-1"), (1, 1, 1), (1, 1, 0)),
    "nested one level": (json.dumps({"parameters": G}), (1, 1, 1), (1, 1, 0)),
    "missing key": (json.dumps({k: v for k, v in G.items() if k != "h_d"}), (0, 1, 2), (0, 1, 0)),
    "extra keys": (js(foo=1, reasoning="x" * 1000), (1, 1, 1), (1, 1, 0)),
    "too long": (js(reasoning="x" * 250_000), (0, 1, 2), (0, 1, 0)),
    "list form": ("[10, 1, 1.5, 2.0, 5.0, 2.5]", (1, 1, 1), (1, 1, 0)),
    "empty": ("", (0, 1, 2), (0, 1, 0)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_property_answer_classification(name):
    """SPEC §4/§7: valid first attempt only as answered; a clamped answer is used but is not
    valid first; an invalid answer is re-asked (reject mode) or, in clamp mode, re-asked unless
    clamping into the bounds repairs it (non-finite/unparsable answers are never clamped)."""
    text, (vf, v, att), (cvf, cv, ccl) = CASES[name]
    a = ask_theta(ScriptedClient([text, js()]), VLMRequest(system="s", user="u"), retries=1)
    assert (int(a.valid_first), int(a.valid), a.attempts) == (vf, v, att)
    assert not a.clamped
    c = ask_theta(ScriptedClient([text, js()]), VLMRequest(system="s", user="u"), retries=1, clamp=True)
    assert (int(c.valid_first), int(c.valid), int(bool(c.clamped))) == (cvf, cv, ccl)
    if c.clamped:
        assert c.attempts == 1 and not c.theta.problems()


def test_property_theta_in_force_follows_calls_with_measured_latency(scene):
    """The θ of every step is the memory θ̄ until the first valid answer's t_effective, then the
    last valid answer's θ as logged in the call row (clamped values included); slots while busy
    are skipped; an answer due after the scene's end never takes effect; invalid answers keep the
    θ in force (fallback "previous" after a valid one)."""
    answers = [js(v_d=7), "bad", js(h_d=9), js(v_d=3), js(N=12.0)]
    lats = [6.3, 0.4, 9.0]  # 6.3 > Δt^u: the slot at 5 s is skipped; 15 + 9 s is after the end
    client = ScriptedClient(answers, latency_s=lats, cycle=True)
    pol = VLMMPCPolicy(client, PromptGenerator(), None, MEM, retries=0, clamp=True)
    res = simulate(scene, MEM.lookup(scene.tags), pol, mpc=_mpc(scene), cfg=SimConfig(latency="measured"))
    tr = res.trajectory
    t = tr.t.to_numpy()
    exp = np.tile(np.array(MEM.lookup(scene.tags).as_list(), float), (len(t), 1))
    made = [c for c in res.calls if not c.get("skipped")]
    assert [c["t_call"] for c in res.calls if c.get("skipped")] == [5.0]
    for c in made:
        if c["theta"]:
            exp[np.searchsorted(t, c["t_effective"] - 1e-9):] = json.loads(c["theta"])
    assert np.allclose(tr[F].to_numpy(float), exp, rtol=0, atol=1e-6)
    assert [bool(c["valid"]) for c in made] == [True, False, True]
    assert made[1]["fallback"] == "previous" and made[2]["clamped"]
    assert math.isclose(made[0]["t_effective"], 6.3) and made[2]["t_effective"] > t[-1]
    assert np.allclose(tr[F].to_numpy(float)[-1], json.loads(made[0]["theta"]))  # the late answer never applied


def test_plan_values_written_as_strings_are_numbers_as_in_theta_answers():
    """``{"s": ["2", "4", …]}`` was invalid while ``"R": "1.5"`` is accepted in a θ answer: a plan's
    numbers written as strings are numbers too; a unit or a word is still invalid."""
    assert parse_plan('{"s": ["2", "4", "6", "8", "10", "12.5"]}') == [2.0, 4.0, 6.0, 8.0, 10.0, 12.5]
    for bad in ('"2 m"', '"two"', '"1e400"'):
        with pytest.raises(AnswerError):
            parse_plan('{"s": [' + bad + ', 4, 6, 8, 10, 12]}')

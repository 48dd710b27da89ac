"""The closed loop: safety on all scenes, crossing-traffic yield, asynchronous latency."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from conftest import AUTHORS_DIR
from vlmmpc.control.mpc import MPCConfig
from vlmmpc.data.authors_csv import load_authors_scene
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.memory import ReferenceMemory
from vlmmpc.sim import SimConfig, UpperLayerAnswer, replay_log, simulate
from vlmmpc.types import DrivingParams

MEM = ReferenceMemory.load()
QP = MPCConfig(backend="qpoases")


@pytest.fixture(scope="module")
def synth_scenes(synth_root, tmp_path_factory):
    return load_scenes(synth_root, cache_dir=tmp_path_factory.mktemp("c"))


@pytest.fixture(scope="module")
def authors_scenes():
    if not AUTHORS_DIR.is_dir():
        pytest.skip(f"authors' scenes absent: {AUTHORS_DIR}")
    return [load_authors_scene(p) for p in sorted(AUTHORS_DIR.iterdir()) if p.is_dir()]


def _check_safe(scene, res):
    tr = res.trajectory
    assert not res.collisions, (scene.name, res.collisions)
    assert res.solver_failures == 0
    assert tr["a"].min() >= -3.5 - 1e-6 and tr["a"].max() <= 3.0 + 1e-6, scene.name
    assert tr["v"].min() >= 0.0
    assert len(tr) == int(scene.t[-1] / 0.1 + 1e-9) + 1


def test_mpc_baseline_never_collides_on_the_synthetic_set(synth_scenes):
    for sc in synth_scenes:
        _check_safe(sc, simulate(sc, MEM.lookup(sc.tags), mpc=QP))


def test_mpc_baseline_never_collides_on_the_authors_scenes(authors_scenes):
    """Their own saved MPC run drove through the stopped truck of 28e4134b; ours stops."""
    for sc in authors_scenes:
        for backend in ("ipopt", "qpoases"):
            res = simulate(sc, MEM.lookup(sc.tags), mpc=MPCConfig(backend=backend))
            _check_safe(sc, res)
    truck = next(s for s in authors_scenes if s.name.startswith("28e4134b"))
    tr = simulate(truck, MEM.lookup(truck.tags), mpc=QP).trajectory
    assert tr["v"].iloc[-1] < 0.2 and tr["gap"].iloc[-1] > 0.5


def test_crossing_traffic_is_yielded_to(synth_scenes):
    """Without the yield rule the MPC only sees a crossing pedestrian once it is in the
    corridor: in one synthetic scene it drives past the crosswalk and the pedestrian walks into
    its side (a contact, not at fault under nuPlan's rules since the ego cannot steer, and a
    crossing overrun). With yielding on (the default) there is no contact and no overrun."""
    conflicts, contacts = [], []
    for sc in synth_scenes:
        res = simulate(sc, MEM.lookup(sc.tags), mpc=QP, cfg=SimConfig(crossing_yield=False))
        conflicts += [(sc.name, o["object"]) for o in res.overruns if o["kind"] == "crossing"]
        contacts += [(sc.name, c["object"]) for c in res.contacts if c["cls"] != "active_rear"]  # not followers
        on = simulate(sc, MEM.lookup(sc.tags), mpc=QP)
        assert not on.collisions and not on.overruns, (sc.name, on.collisions, on.overruns)
        # the only contacts left are replayed followers running into a slower ego (scene-0757)
        assert all(c["cls"] == "active_rear" and c["kind"] == "vehicle" for c in on.contacts), on.contacts
    assert conflicts, "expected a crossing overrun when yielding is off"
    assert set(contacts) <= set(conflicts)


def test_followed_obstacle_is_reselected_against_the_simulated_ego(synth_scenes):
    sc = next(s for s in synth_scenes if "cuts in" in s.description)
    tr = simulate(sc, MEM.lookup(sc.tags), mpc=QP).trajectory
    followed = [i for i in dict.fromkeys(tr["obstacle_id"]) if i]
    assert len(followed) == 2  # far leader, then the car that cut in
    assert (tr["gap"].dropna() > 0).all()


def test_red_light_stop_then_release(synth_scenes):
    sc = next(s for s in synth_scenes if "red light" in s.description.lower())
    sl = sc.stop_lines[0]
    tr = simulate(sc, MEM.lookup(sc.tags), mpc=QP).trajectory
    before = tr[tr.t < sl.bind_end]
    assert (before["front_s"] <= sl.s + 0.05).all()  # never past the line while it binds
    assert before["v"].iloc[-1] < 0.3
    assert tr["v"].iloc[-1] > 1.0  # moves off once released


def test_replay_of_the_log_matches_the_scene(synth_scenes):
    sc = synth_scenes[0]
    res = replay_log(sc)
    tr = res.trajectory
    inside = sc.t <= tr.t.iloc[-1]
    # the 10 Hz grid does not hit the keyframes: linear reading of the PCHIP resampling
    np.testing.assert_allclose(np.interp(sc.t[inside], tr.t, tr.s), sc.ego_s[inside], atol=0.05)
    assert not res.collisions and res.leader_segments


@dataclass
class ScriptedPolicy:
    """Answers θ at each call with a fixed reported latency."""

    theta: DrivingParams
    latency: float
    name: str = "scripted"
    update_interval: float | None = 5.0
    calls: int = 0

    def __call__(self, ctx):
        self.calls += 1
        assert ctx.history["t"][-1] == pytest.approx(ctx.t)
        return UpperLayerAnswer(theta=self.theta, latency=self.latency, log={"n": self.calls})


SLOW = DrivingParams(N=12, Q=1.0, R=2.0, Q_h=1.0, v_d=3.0, h_d=3.0)


def test_answers_take_effect_after_their_latency(synth_scenes):
    sc = synth_scenes[5]
    mem = MEM.lookup(sc.tags)
    pol = ScriptedPolicy(SLOW, latency=1.25)
    res = simulate(sc, mem, pol, mpc=QP, cfg=SimConfig(latency="measured"))
    tr = res.trajectory
    assert (tr.loc[tr.t < 1.25 - 1e-9, "v_d"] == mem.v_d).all()  # memory until the answer arrives
    assert (tr.loc[tr.t >= 1.25 + 0.1 - 1e-9, "v_d"] == SLOW.v_d).all()
    assert [c["t_call"] for c in res.calls] == [0.0, 5.0, 10.0, 15.0]
    assert res.calls[0]["t_effective"] == pytest.approx(1.25)
    res0 = simulate(sc, mem, ScriptedPolicy(SLOW, 1.25), mpc=QP, cfg=SimConfig(latency="none"))
    assert (res0.trajectory["v_d"] == SLOW.v_d).all()
    resf = simulate(sc, mem, ScriptedPolicy(SLOW, 1.25), mpc=QP, cfg=SimConfig(latency="fixed", fixed_latency=3.0))
    t = resf.trajectory
    assert (t.loc[t.t < 3.0 - 1e-9, "v_d"] == mem.v_d).all() and t["v_d"].iloc[-1] == SLOW.v_d


def test_a_busy_upper_layer_skips_calls(synth_scenes):
    sc = synth_scenes[5]
    res = simulate(sc, MEM.lookup(sc.tags), ScriptedPolicy(SLOW, latency=7.0), mpc=QP)
    assert [c.get("skipped") for c in res.calls] == [None, "upper layer busy", None, "upper layer busy"]


def test_invalid_answers_are_rejected(synth_scenes):
    from vlmmpc.types import InvalidParamsError

    sc = synth_scenes[5]
    with pytest.raises(InvalidParamsError):
        simulate(sc, MEM.lookup(sc.tags), ScriptedPolicy(DrivingParams(3, 1, 1, 1, 5, 2), 0.0), mpc=QP)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_no_at_fault_collision_over_synthetic_seeds(seed, tmp_path):
    """Under the at-fault definition (oriented boxes, nuPlan classes), on other seeds of the
    synthetic set: the logged drive has no contact at all; the MPC with the one-sided gap cost
    has no at-fault collision and no overrun; the paper's two-sided cost (eq. 15) collides only
    in the named scenario of SPEC §3 — it speeds far above v_d behind a far leader, so a car
    cutting in from the side cannot be avoided — and never runs a red light or a crossing."""
    from vlmmpc.data.synthetic import generate

    generate(tmp_path / "ds", n_scenes=16, seed=seed, images=False)
    scenes = load_scenes(tmp_path / "ds", cache_dir=tmp_path / "c")
    daqp = {g: MPCConfig(backend="daqp", gap_cost=g) for g in ("one_sided", "two_sided")}
    for sc in scenes:
        log = replay_log(sc)
        assert not log.contacts and not log.overruns, (sc.name, log.contacts, log.overruns)
        one = simulate(sc, MEM.lookup(sc.tags), mpc=daqp["one_sided"])
        assert not one.collisions and not one.overruns, (sc.name, one.collisions, one.overruns)
        assert one.solver_failures == 0
        two = simulate(sc, MEM.lookup(sc.tags), mpc=daqp["two_sided"])
        assert not two.overruns, (sc.name, two.overruns)
        if two.collisions:
            assert "cuts in" in sc.description, (sc.name, sc.description, two.collisions)
            assert two.trajectory["v"].max() > 2 * MEM.lookup(sc.tags).v_d


def test_a_replayed_follower_is_the_egos_collision_only_once_it_is_ahead(tmp_path):
    """Follower scenes beyond the default set (issue #10 item 1, seen at 303 scenes): a follower
    replayed from the log drives into and through the slower one-sided MPC ego. While it comes
    through — even where the overlap breaks up and it is already past the front bumper when it
    touches again — it is never an at-fault collision (without the from-behind record it would
    be, checked below). Once it has come out wholly ahead of the front bumper, a new contact is
    classified by its geometry (audit of 2026-12-22): on these scenes the MPC, which never
    follows such a car (SPEC §2), cruises on at v_d into it as it slows — the ego's front into
    its rear, ``active_front``, at fault (it was labelled ``active_rear``, not at fault)."""
    from vlmmpc.data.scenarios import SynthMix
    from vlmmpc.data.synthetic import generate

    generate(tmp_path / "ds", n_scenes=40, seed=0, images=False,
             mix=SynthMix.from_dict({"cells": {"---": 1, "r--": 1, "-n-": 1, "rn-": 1},
                                     "scenarios": {"follower": 1}}))
    scenes = [s for s in load_scenes(tmp_path / "ds", cache_dir=tmp_path / "c") if "close behind" in s.description]
    assert len(scenes) >= 20
    one = MPCConfig(backend="daqp", gap_cost="one_sided")
    rear = after = 0
    for sc in scenes:
        res = simulate(sc, MEM.lookup(sc.tags), mpc=one)
        rear += sum(c["cls"] == "active_rear" for c in res.contacts)
        tr = res.trajectory
        for c in res.collisions:
            # every at-fault contact is with a car that had been wholly ahead of the front bumper
            # (a gap > 0) since it came from behind, and hit by the ego's front
            o = next(o for o in sc.obstacles if o.instance_token == c["object"])
            before = tr[tr.t < c["t"] - 0.05]
            gaps = np.array([o.state_at(t)[0] - o.length / 2 for t in before.t]) - before.front_s.to_numpy()
            assert c["cls"] == "active_front" and gaps.max() > 0.5, (sc.name, c)
            assert c["speed"] > c["object_speed"] + 0.5, (sc.name, c)  # the faster ego ran into it
            after += 1
        first = [c for c in res.contacts if c["object"] in {x["object"] for x in res.collisions}]
        assert all(c["cls"] == "active_rear" for c in first[:1]), (sc.name, first)  # it came through first
    assert rear > 0 and after > 0  # the followers do reach the ego, and some are hit once ahead

"""The batched calibration replays (vlmmpc.sim.batch) are the closed loop of `simulate`, bit for bit.

`build-memory` scores its DE generations with `simulate_states_batch`; a difference from
`simulate` would make the memory fit a different simulator from the one `vlmmpc run` drives.
The states are compared with ``np.array_equal`` (no tolerance) over synthetic sets of two seeds,
the authors' real scenes, random θ over the whole admissible range, every MPC variant, the
crossing-yield switch, and forced solver failures (the fallbacks)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from vlmmpc.calibrate import BuildMemoryConfig, SceneObjective, fit_scene
from vlmmpc.control import daqp_backend
from vlmmpc.control.mpc import MPCBank, MPCConfig
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.sources import load_authors_dir
from vlmmpc.data.synthetic import generate
from vlmmpc.sim import SceneTracks, SimConfig, _grid, simulate
from vlmmpc.sim.batch import batch_supported, simulate_states_batch
from vlmmpc.types import DrivingParams

AUTHORS_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "authors-example-scenes"


def _random_thetas(rng: np.random.Generator, n: int, n_max: int = 30) -> list[DrivingParams]:
    return [DrivingParams(N=int(rng.integers(5, n_max + 1)), Q=float(rng.uniform(0.2, 3.0)),
                          R=float(rng.uniform(0.05, 6.0)), Q_h=float(rng.uniform(0.05, 6.0)),
                          v_d=float(rng.uniform(0.5, 19.0)), h_d=float(rng.uniform(0.5, 4.8)))
            for _ in range(n)]


def _serial(scene, thetas, mpc, sim, tracks):
    bank = MPCBank(mpc)
    return np.array([simulate(scene, th, mpc=mpc, cfg=sim, bank=bank, tracks=tracks, states_only=True)
                     .trajectory[["s", "v", "a"]].to_numpy() for th in thetas])


def _check(scenes, mpc_kw: dict, sim_kw: dict, seed: int, per_scene: int = 6) -> int:
    rng = np.random.default_rng(seed)
    sim = SimConfig(**sim_kw)
    compared = 0
    for sc in scenes:
        mpc = MPCConfig(backend="daqp", dt=sim.dt, front_offset=sc.ego.rear_axle_to_front, **mpc_kw)
        thetas = _random_thetas(rng, per_scene)
        tracks = SceneTracks(sc, _grid(sc, sim.dt))
        batch = simulate_states_batch(sc, thetas, mpc=mpc, cfg=sim, tracks=tracks)
        serial = _serial(sc, thetas, mpc, sim, tracks)
        assert batch.shape == serial.shape
        bad = [i for i in range(len(thetas)) if not np.array_equal(batch[i], serial[i])]
        assert not bad, (f"{sc.name}: batched replay differs from simulate for θ {[thetas[i] for i in bad]}: "
                         f"max |Δ| {np.abs(batch - serial).max()}")
        compared += len(thetas)
    return compared


@pytest.fixture(scope="module")
def seed5_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch5")
    generate(root, n_scenes=24, seed=5, images=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenes(root)


def test_batch_equals_simulate_on_the_default_synthetic_set(synth_root):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_scenes(synth_root)
    assert _check(scenes, {}, {}, seed=0) == 6 * len(scenes)


@pytest.mark.parametrize("mpc_kw,sim_kw", [
    ({"gap_cost": "one_sided"}, {}),
    ({"soft_min_gap": True, "min_time_headway": 1.0}, {}),
    ({"gap_cost": "one_sided", "soft_min_gap": True}, {"crossing_yield": False}),
    ({}, {"corridor_half_width": 2.5, "look_ahead": 4.0, "crossing_angle_deg": 30.0}),
], ids=["one_sided", "soft_gap_headway", "one_sided_soft_no_yield", "wide_corridor"])
def test_batch_equals_simulate_for_every_variant(seed5_scenes, mpc_kw, sim_kw):
    _check(seed5_scenes[:12], mpc_kw, sim_kw, seed=hash(str(mpc_kw) + str(sim_kw)) % 1000, per_scene=4)


def test_batch_equals_simulate_on_another_seed_and_the_authors_scenes(seed5_scenes):
    scenes = list(seed5_scenes)
    if AUTHORS_DIR.is_dir():
        cfg = BuildMemoryConfig(scenes={"source": "authors", "dataroot": AUTHORS_DIR,
                                        "tags_table": "configs/authors_scenes_tags.csv"})
        scenes += load_authors_dir(AUTHORS_DIR, cfg.scenes)
    _check(scenes, {}, {}, seed=11, per_scene=5)


def test_batch_equals_simulate_through_solver_failures(seed5_scenes, monkeypatch):
    """Every 5th solve of a run fails (both paths use WarmQP.run): the shifted plan, the
    maximum-braking and the coasting fallbacks, and the restart from scratch, must match too."""
    orig = daqp_backend.WarmQP.run
    counts: dict[int, int] = {}
    alive = []  # keeps every WarmQP alive, so no id is reused within the test

    def flaky(self, parts, key, f, bl, bu):
        if id(self) not in counts:
            alive.append(self)
        c = counts[id(self)] = counts.get(id(self), 0) + 1
        z, flag = orig(self, parts, key, f, bl, bu)
        if c % 5 == 0 or (c > 40 and c % 23 < 12):  # single failures and long outages
            return z, -4  # iteration limit
        return z, flag

    monkeypatch.setattr(daqp_backend.WarmQP, "run", flaky)
    # each run's WarmQP is fresh, so the failure pattern follows each run's own solve count
    _check(seed5_scenes[:8], {}, {}, seed=3, per_scene=4)
    # the pattern reaches every fallback
    seen = set()
    for sc in seed5_scenes[:8]:
        for N in (5, 12):
            th = DrivingParams(N=N, Q=1.0, R=1.0, Q_h=1.0, v_d=12.0, h_d=1.5)
            mpc = MPCConfig(backend="daqp", front_offset=sc.ego.rear_axle_to_front)
            seen |= set(simulate(sc, th, mpc=mpc).trajectory["fallback"])
    assert {"shifted_plan", "max_brake", "coast"} <= seen, seen


def test_objective_many_equals_one_by_one(seed5_scenes):
    cfg = BuildMemoryConfig()
    sc = seed5_scenes[0]
    obj = SceneObjective(sc, cfg.mpc_config(), cfg.sim_config(), cfg.calibration)
    assert obj.batch_reason == ""
    rng = np.random.default_rng(2)
    xs = np.column_stack([rng.integers(5, 16, 9), rng.uniform(0.1, 5, 9), rng.uniform(0.1, 5, 9),
                          rng.uniform(0.5, 15, 9), rng.uniform(0.5, 4, 9)]).astype(float)
    batched = obj.many(xs.T)  # SciPy's vectorised layout: (parameters, S)
    one_by_one = np.array([obj(x) for x in xs])
    assert np.array_equal(batched, one_by_one)
    assert obj.evaluations == 18


def test_unsupported_setups_say_why_and_fall_back(seed5_scenes):
    sc = seed5_scenes[0]
    th = _random_thetas(np.random.default_rng(0), 1)
    for mpc_kw, sim_kw, word in [({"backend": "qpoases"}, {}, "backend"), ({}, {"agents": "idm"}, "agents"),
                                 ({}, {"stop_on_collision": True}, "stop_on_collision")]:
        mpc = MPCConfig(**{"backend": "daqp", **mpc_kw})
        sim = SimConfig(**sim_kw)
        assert word in batch_supported(mpc, sim)
        with pytest.raises(ValueError, match=word):
            simulate_states_batch(sc, th, mpc=mpc, cfg=sim)
    # the objective then scores one replay at a time, with the same losses
    cfg = BuildMemoryConfig(sim={"agents": "idm"})
    obj = SceneObjective(sc, cfg.mpc_config(), cfg.sim_config(), cfg.calibration)
    assert "agents" in obj.batch_reason
    x = np.array([[8, 1.0, 1.0, 10.0, 1.5], [12, 2.0, 0.5, 8.0, 2.5]])
    assert np.array_equal(obj.many(x.T), np.array([obj(r) for r in x]))


def test_many_reads_columns_even_for_five_thetas(seed5_scenes):
    """Five θ rows of five parameters — the identifiability probes when every parameter sits at
    a bound — are scored as the θ they are, not transposed; rows not in (5, S) layout are refused."""
    sc = seed5_scenes[0]
    cfg = BuildMemoryConfig()
    obj = SceneObjective(sc, cfg.mpc_config(), cfg.sim_config(), cfg.calibration)
    x = np.array([[8, 1.0, 1.0, 10.0, 1.5], [12, 2.0, 0.5, 8.0, 2.5], [20, 0.5, 3.0, 6.0, 1.0],
                  [5, 4.0, 0.2, 12.0, 3.0], [30, 0.1, 5.0, 4.0, 4.5]])
    assert np.array_equal(obj.many(x.T), np.array([obj(r) for r in x]))
    with pytest.raises(ValueError, match="columns"):
        obj.many(x[:2])


def test_deferred_fit_is_consistent_and_immediate_is_the_previous_scheme(seed5_scenes):
    """Both update schemes spend the budget; each reports the loss of the θ it returns."""
    sc = seed5_scenes[1]
    for updating in ("deferred", "immediate"):
        cfg = BuildMemoryConfig(calibration={"popsize": 3, "maxiter": 2, "updating": updating})
        row = fit_scene(sc, cfg)
        assert row["fit_evaluations"] == cfg.calibration.budget
        obj = SceneObjective(sc, cfg.mpc_config(), cfg.sim_config(), cfg.calibration)
        x = np.array([row["N"], row["R"], row["Q_h"], row["v_d"], row["h_d"]], dtype=float)
        assert obj(x) == pytest.approx(row["rmse"], abs=1e-12)
    with pytest.raises(ValueError, match="updating"):
        BuildMemoryConfig(calibration={"updating": "sometimes"})


def test_early_stopping_gives_the_same_fit(seed5_scenes):
    """A trial stopped once surely worse than its population member is rejected, as it would have
    been after the whole replay: θ, losses and identifiability are identical with and without."""
    stopped = 0
    for sc in seed5_scenes[2:6]:
        rows = []
        for early in (False, True):
            cfg = BuildMemoryConfig(calibration={"popsize": 3, "maxiter": 4, "early_stop": early})
            rows.append(fit_scene(sc, cfg))
        a, b = rows
        for k in ("N", "R", "Q_h", "v_d", "h_d", "rmse", "rmse_s", "rmse_v", "collisions",
                  *(f"identified_{p}" for p in ("N", "R", "Q_h", "v_d", "h_d"))):
            assert a[k] == b[k], (sc.name, k, a[k], b[k])
        assert a["stopped_early"] == 0
        stopped += b["stopped_early"]
    assert stopped > 0  # it did stop trials


def test_batch_equals_simulate_with_follow_overtakers_on_follower_scenes(tmp_path):
    """``sim.follow_overtakers`` (a follower that came through the ego is followed once wholly
    ahead) in the batched replay as in simulate, on scenes where followers do come through."""
    from vlmmpc.data.scenarios import SynthMix

    generate(tmp_path, n_scenes=40, seed=0, images=False,
             mix=SynthMix.from_dict({"cells": {"---": 1, "r--": 1, "-n-": 1, "rn-": 1},
                                     "scenarios": {"follower": 1}}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = [s for s in load_scenes(tmp_path, cache_dir=tmp_path / "c") if "close behind" in s.description]
    assert len(scenes) >= 6
    _check(scenes[:6], {"gap_cost": "one_sided"}, {"follow_overtakers": True}, seed=3, per_scene=4)

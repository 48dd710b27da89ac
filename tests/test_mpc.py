"""The MPC: backends agree in closed loop, known rest points, validation and fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from vlmmpc.control.mpc import LongitudinalMPC, MPCBank, MPCConfig, MPCResult
from vlmmpc.control.plant import Plant
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.memory import ReferenceMemory
from vlmmpc.sim import SceneTracks, SimConfig, _grid, prediction_limit, select_obstacles
from vlmmpc.types import DrivingParams, InvalidParamsError

TABLE2 = DrivingParams(N=9, Q=1.0, R=1.68, Q_h=2.75, v_d=6.44, h_d=2.60)


@pytest.fixture(scope="module")
def scenes(small_synth, tmp_path_factory):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenes(small_synth, cache_dir=tmp_path_factory.mktemp("c"))


def test_backends_agree_on_u0_at_every_step_of_a_closed_loop(scenes):
    """ipopt drives; qpoases and osqp solve the same problem at every state: |Δu₀| < 1e-3."""
    cfg = SimConfig()
    ref = {b: MPCBank(MPCConfig(backend=b)) for b in ("ipopt", "qpoases", "osqp")}
    mem = ReferenceMemory.load()
    worst, steps = 0.0, 0
    for scene in scenes:  # a braking leader, a cut-in, a red light
        theta = mem.lookup(scene.tags)
        grid = _grid(scene, cfg.dt)
        tracks = SceneTracks(scene, grid)
        plant = Plant(x=np.array([scene.ego_s[0], scene.ego_v[0], scene.ego_a[0]]))
        for b in ref.values():
            b.reset()
        for k, t in enumerate(grid):
            x = plant.x
            obs = select_obstacles(tracks, k, t, x[0], x[0] + scene.ego.rear_axle_to_front, scene, cfg)
            lim = prediction_limit(obs, theta.N, cfg.dt)
            u = {b: bank.control(x, theta, lim).u for b, bank in ref.items()}
            assert all(bank.failures == 0 for bank in ref.values())
            worst = max(worst, abs(u["qpoases"] - u["ipopt"]), abs(u["osqp"] - u["ipopt"]))
            steps += 1
            plant.step(u["ipopt"])
    assert steps > 500
    assert worst < 1e-3


def test_free_road_settles_at_the_desired_speed():
    mpc = MPCBank(MPCConfig(backend="qpoases"))
    p = Plant(x=np.array([0.0, 2.0, 0.0]))
    for _ in range(300):
        p.step(mpc.control(p.x, TABLE2, None).u)
    assert p.x[1] == pytest.approx(TABLE2.v_d, abs=0.01)


def test_rest_point_behind_a_stopped_obstacle():
    """SPEC §2: with these weights the rest gap is d0 − Q·v_d/(Q_h·h_d) (it creeps below d0)."""
    cfg = MPCConfig(backend="qpoases")
    mpc = MPCBank(cfg)
    p = Plant(x=np.array([0.0, 6.0, 0.0]))
    obstacle = 60.0
    for _ in range(600):
        lim = np.full(TABLE2.N, obstacle)
        p.step(mpc.control(p.x, TABLE2, lim).u)
    gap = obstacle - (p.x[0] + cfg.front_offset)
    expect = cfg.d0 - TABLE2.Q * TABLE2.v_d / (TABLE2.Q_h * TABLE2.h_d)
    assert p.x[1] < 0.05
    assert gap == pytest.approx(expect, abs=0.15)


def test_bounds_hold_when_braking_hard():
    mpc = MPCBank(MPCConfig(backend="ipopt"))
    p = Plant(x=np.array([0.0, 15.0, 0.0]))
    us = []
    for _ in range(100):
        lim = np.full(TABLE2.N, 45.0)
        u = mpc.control(p.x, TABLE2, lim).u
        us.append(u)
        p.step(u)
    assert min(us) >= -3.5 - 0.05 and max(us) <= 3.0 + 0.05  # soft bounds, slack ρ = 1e4


def test_invalid_parameters_never_reach_the_solver():
    mpc = MPCBank(MPCConfig(backend="qpoases"))
    for bad in (DrivingParams(4, 1, 1, 1, 5, 2), DrivingParams(9, 1, 0.0, 1, 5, 2),
                DrivingParams(9, 1, 1, 1, 25.0, 2), DrivingParams(9, 1, 1, 1, 5, 0.2),
                DrivingParams(9.5, 1, 1, 1, 5, 2)):
        with pytest.raises(InvalidParamsError):
            mpc.control(np.array([0.0, 5.0, 0.0]), bad, None)
    assert not mpc._mpcs  # nothing was even built


def test_failed_solves_fall_back_and_are_counted(monkeypatch):
    bank = MPCBank(MPCConfig(backend="qpoases"))
    x = np.array([0.0, 10.0, 0.0])
    ok = bank.control(x, TABLE2, np.full(9, 80.0))
    assert ok.success and bank.failures == 0

    def fail(self, x0, theta, limit):
        return MPCResult(u0=np.nan, plan=np.zeros(0), status="forced failure", success=False, solve_time=0.0)

    monkeypatch.setattr(LongitudinalMPC, "solve", fail)
    first = bank.control(x, TABLE2, np.full(9, 80.0))
    assert first.fallback == "shifted_plan" and first.u == pytest.approx(bank._plan[1])
    for _ in range(TABLE2.N):
        out = bank.control(x, TABLE2, np.full(9, 12.0), gap0=8.0)
    assert out.fallback == "max_brake" and out.u == -3.5
    far = bank.control(x, TABLE2, None, gap0=np.nan)
    assert far.fallback == "coast" and far.u == 0.0
    assert bank.failures == TABLE2.N + 2


def test_soft_min_gap_weight_must_stay_below_rho():
    with pytest.raises(ValueError, match="rho_gap must be below"):
        MPCConfig(soft_min_gap=True, rho_gap=1e5, rho=1e4)
    mpc = LongitudinalMPC(9, MPCConfig(backend="qpoases", soft_min_gap=True))
    r = mpc.solve(np.array([0.0, 10.0, 0.0]), TABLE2, np.full(9, 10.0))
    assert r.success and r.u0 == pytest.approx(-3.5, abs=0.1)

"""The MPC: backends agree in closed loop, known rest points, validation and fallbacks."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vlmmpc.control.mpc import LongitudinalMPC, MPCBank, MPCConfig, MPCResult
from vlmmpc.control.plant import Plant
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.memory import ReferenceMemory
from vlmmpc.sim import SceneTracks, SimConfig, _grid, prediction_limit
from vlmmpc.types import DrivingParams, InvalidParamsError

try:  # the obstacles the simulator gives the MPC at a step (its own helper, with the yield look-ahead)
    from vlmmpc.sim import obstacles_at as _obstacles_at
except ImportError:  # older simulator API
    from vlmmpc.sim import select_obstacles as _select

    def _obstacles_at(tracks, k, t, front, v, scene, cfg, mpc):
        return _select(tracks, k, t, front - scene.ego.rear_axle_to_front, front, scene, cfg)

TABLE2 = DrivingParams(N=9, Q=1.0, R=1.68, Q_h=2.75, v_d=6.44, h_d=2.60)
BACKENDS = ("ipopt", "qpoases", "osqp", "daqp")
#: |u₀ − u₀(ipopt)| allowed, m/s²: SPEC §3 for the CasADi QP backends; issue #15 for daqp
TOL = {"qpoases": 1e-3, "osqp": 1e-3, "daqp": 1e-6, "daqp-qpoases": 1e-8}
VARIANTS = {
    "two_sided": {},
    "one_sided": {"gap_cost": "one_sided"},
    "min_time_headway": {"min_time_headway": 1.5},
    "soft_min_gap": {"soft_min_gap": True, "d_min": 3.0},
    "one_sided+headway+min_gap": {"gap_cost": "one_sided", "min_time_headway": 1.5, "soft_min_gap": True,
                                  "d_min": 3.0},
}


@pytest.fixture(scope="module")
def scenes(small_synth, tmp_path_factory):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenes(small_synth, cache_dir=tmp_path_factory.mktemp("c"))


def _closed_loop_agreement(scenes, variant: dict) -> tuple[dict, int, float]:
    """IPOPT drives; every other backend solves the same problem at every state. Returns the
    worst |Δu₀| per backend, the step count and the largest |Δu₀| between the variant and eq. 15
    as written at the same state (0 for the default: the variant's terms did something)."""
    cfg = SimConfig()
    # IPOPT at its default tol 1e-9 is up to 5e-6 m/s² off the QP optimum when the soft minimum gap
    # binds (the three QP solvers agree with each other to 1e-10 there): the reference gets 1e-12
    banks = {b: MPCBank(MPCConfig(backend=b, **variant, **({"ipopt_tol": 1e-12} if b == "ipopt" else {})))
             for b in BACKENDS}
    mem = ReferenceMemory.load()
    ref = MPCBank(MPCConfig(backend="qpoases")) if variant else None  # eq. 15 as written, same states
    worst = {b: 0.0 for b in BACKENDS if b != "ipopt"} | {"daqp-qpoases": 0.0}
    steps, effect = 0, 0.0
    for scene in scenes:  # a braking leader, a cut-in, a red light
        theta = mem.lookup(scene.tags)
        grid = _grid(scene, cfg.dt)
        tracks = SceneTracks(scene, grid)
        plant = Plant(x=np.array([scene.ego_s[0], scene.ego_v[0], scene.ego_a[0]]))
        mcfg = banks["ipopt"].cfg
        for b in [*banks.values(), ref]:
            if b is not None:
                b.reset()
        for k, t in enumerate(grid):
            x = plant.x
            front = x[0] + scene.ego.rear_axle_to_front
            obs = _obstacles_at(tracks, k, t, front, x[1], scene, cfg, mcfg)
            lim = prediction_limit(obs, theta.N, cfg.dt)
            res = {b: bank.control(x, theta, lim) for b, bank in banks.items()}
            assert all(bank.failures == 0 for bank in banks.values()), (scene.name, k)
            for b in BACKENDS[1:]:
                worst[b] = max(worst[b], abs(res[b].u - res["ipopt"].u))
            worst["daqp-qpoases"] = max(worst["daqp-qpoases"], abs(res["daqp"].u - res["qpoases"].u))
            if ref is not None:
                effect = max(effect, abs(ref.control(x, theta, lim).u - res["ipopt"].u))
            steps += 1
            plant.step(res["ipopt"].u)
    return worst, steps, effect


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_backends_agree_on_u0_at_every_step_of_a_closed_loop(scenes, variant):
    """ipopt drives; qpoases and osqp agree with it on u₀ to 1e-3 m/s², daqp to 1e-6 (and with
    qpOASES, another exact QP method, to 1e-8), at every step."""
    worst, steps, effect = _closed_loop_agreement(scenes, VARIANTS[variant])
    assert steps > 500
    if variant != "two_sided":
        assert effect > 0.05, f"{variant} never changed u0: the test would not exercise it"
    for b, w in worst.items():
        assert w < TOL[b], f"{b} ({variant}): max |Δu0| = {w:.3g}"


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


def _follow(cfg: MPCConfig, theta: DrivingParams, lead_gap: float, lead_v: float, v0: float,
            steps: int = 400) -> dict:
    """Closed loop behind a constant-speed (or parked) leader whose rear bumper starts
    ``lead_gap`` m ahead of the ego's front bumper."""
    bank = MPCBank(cfg)
    p = Plant(x=np.array([0.0, v0, 0.0]))
    vs, us, gaps = [], [], []
    for k in range(steps):
        rear = cfg.front_offset + lead_gap + lead_v * k * cfg.dt
        lim = rear + lead_v * cfg.dt * np.arange(1, theta.N + 1)
        u = bank.control(p.x, theta, lim).u
        gaps.append(rear - (p.x[0] + cfg.front_offset))
        us.append(u)
        vs.append(p.x[1])
        p.step(u)
    assert bank.failures == 0
    return {"v_max": max(vs), "u0": us[0], "u_max": max(us), "min_gap": min(gaps), "gap": gaps[-1], "v": vs[-1]}


@pytest.mark.parametrize("backend", ["qpoases", "daqp"])
def test_one_sided_gap_cost_does_not_speed_up_towards_a_far_or_parked_obstacle(backend):
    """Issue #10 item 8 / SPEC §3: eq. 15 as written accelerates at the bound towards a parked car
    56 m ahead (to 11.5 m/s with v_d = 6.44) and to ≈ 18 m/s behind a far 10 m/s leader; the
    one-sided cost holds v_d, then stops behind the car / stays at v_d, with no contact."""
    two, one = (MPCConfig(backend=backend, gap_cost=g) for g in ("two_sided", "one_sided"))
    parked2, parked1 = _follow(two, TABLE2, 56.0, 0.0, TABLE2.v_d), _follow(one, TABLE2, 56.0, 0.0, TABLE2.v_d)
    assert parked2["u0"] > 2.9 and parked2["v_max"] > TABLE2.v_d + 4.0
    assert parked1["u_max"] < 1e-3 and parked1["v_max"] <= TABLE2.v_d + 1e-3
    assert parked1["v"] < 0.05 and parked1["min_gap"] > 0.5  # stopped behind it, no contact
    far2, far1 = _follow(two, TABLE2, 60.0, 10.0, TABLE2.v_d), _follow(one, TABLE2, 60.0, 10.0, TABLE2.v_d)
    assert far2["v_max"] > 16.0
    assert far1["v_max"] <= TABLE2.v_d + 1e-3 and far1["v"] == pytest.approx(TABLE2.v_d, abs=0.01)
    # a close slower leader: both follow at h_d·v + d0 (the one-sided term binds there)
    near2, near1 = _follow(two, TABLE2, 30.0, 5.0, TABLE2.v_d), _follow(one, TABLE2, 30.0, 5.0, TABLE2.v_d)
    for r in (near2, near1):
        assert r["v"] == pytest.approx(5.0, abs=0.02)
    assert near1["gap"] == pytest.approx(near2["gap"], abs=0.05)


@pytest.mark.parametrize("gap_cost", ["two_sided", "one_sided"])
def test_rest_point_behind_a_stopped_obstacle_for_either_gap_cost(gap_cost):
    """At rest the one-sided shortfall is active (gap < d0), so both costs stop at the same
    d0 − Q·v_d/(Q_h·h_d)."""
    cfg = MPCConfig(backend="daqp", gap_cost=gap_cost)
    r = _follow(cfg, TABLE2, 60.0 - cfg.front_offset, 0.0, 6.0, steps=600)
    expect = cfg.d0 - TABLE2.Q * TABLE2.v_d / (TABLE2.Q_h * TABLE2.h_d)
    assert r["v"] < 0.05 and r["gap"] == pytest.approx(expect, abs=0.15)


def test_min_time_headway_keeps_the_gap_above_T_times_v():
    """A short h_d = 0.5 s follows at ≈ 0.5·v + d0 = 7 m behind a 10 m/s leader; with the soft
    minimum time headway of 1.5 s the gap stays near 1.5·v = 15 m instead."""
    theta = DrivingParams(N=9, Q=1.0, R=1.0, Q_h=2.0, v_d=10.0, h_d=0.5)
    free = _follow(MPCConfig(backend="daqp"), theta, 30.0, 10.0, 10.0, steps=500)
    held = _follow(MPCConfig(backend="daqp", min_time_headway=1.5), theta, 30.0, 10.0, 10.0, steps=500)
    assert free["gap"] == pytest.approx(0.5 * 10 + 2.0, abs=0.5)
    assert held["gap"] > 1.5 * 10 - 0.5 and held["v"] == pytest.approx(10.0, abs=0.02)


def test_new_variants_are_validated():
    with pytest.raises(ValueError, match="gap_cost"):
        MPCConfig(gap_cost="both")
    with pytest.raises(ValueError, match="min_time_headway"):
        MPCConfig(min_time_headway=-1.0)
    with pytest.raises(ValueError, match="rho_headway .* below mpc.rho"):
        MPCConfig(min_time_headway=1.0, rho_headway=1e4, rho=1e4)
    assert not MPCConfig(min_time_headway=0.0).headway_on and not MPCConfig().headway_on
    MPCConfig(min_time_headway=None, rho_headway=1e9)  # off: its weight does not matter


class _FakeSolver:
    def __init__(self, status: str = "", error: str = ""):
        self.status, self.error = status, error

    def __call__(self, **kwargs):
        if self.error:
            raise RuntimeError(self.error)
        return {"x": np.zeros(20), "lam_g": np.zeros(60)}

    def stats(self):
        return {"return_status": self.status, "success": False}


@pytest.mark.parametrize("status,error", [
    ("User_Requested_Stop", ""),
    ("NonIpopt_Exception_Thrown", ""),  # IPOPT after CasADi's KeyboardInterruptException
    ("interrupted", ""),  # OSQP
    ("", "Error in Function::call for 'mpc_osqp_N9' ... Problem in osqp_solve"),
])
def test_an_interrupted_solve_raises_keyboard_interrupt_and_is_not_a_failure(status, error):
    """Issue #12 item 1: a solver that caught Ctrl-C must stop the run, never count a failure."""
    bank = MPCBank(MPCConfig(backend="ipopt"))
    mpc = bank.get(TABLE2.N)
    mpc._warmed = True
    mpc._solver = _FakeSolver(status, error)
    with pytest.raises(KeyboardInterrupt):
        bank.control(np.array([0.0, 5.0, 0.0]), TABLE2, None)
    assert bank.failures == 0
    mpc._solver = _FakeSolver("Infeasible_Problem_Detected")  # an ordinary failure still falls back
    assert bank.control(np.array([0.0, 5.0, 0.0]), TABLE2, None).fallback == "coast" and bank.failures == 1


@pytest.mark.parametrize("backend", ["ipopt", "osqp"])
def test_ctrl_c_during_real_solves_stops_the_loop(backend):
    """A real SIGINT while IPOPT / OSQP solve in a loop (both catch it themselves) ends the
    process with KeyboardInterrupt instead of a stream of 'failed' steps — inside
    ``stop_on_signals`` (as every run, calibration and sweep is), which remembers the signal: on
    a loaded machine the signal can land where CasADi checks it and then carries on with a
    converged solve, and only the remembered signal brings it back (CI, 2026-12-18)."""
    code = textwrap.dedent(f"""
        import os, signal, threading, numpy as np
        from vlmmpc.control.mpc import MPCBank, MPCConfig
        from vlmmpc.interrupts import stop_on_signals
        from vlmmpc.types import DrivingParams
        th = DrivingParams(N=15, Q=1.0, R=1.68, Q_h=2.75, v_d=6.44, h_d=2.60)
        bank = MPCBank(MPCConfig(backend="{backend}"))
        bank.control(np.array([0.0, 10.0, 0.0]), th, np.full(15, 40.0))
        threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
        with stop_on_signals():
            for i in range(200000):
                bank.control(np.array([0.0, 10.0, 0.0]), th, np.full(15, 40.0 + (i % 7)))
        print("finished, failures:", bank.failures)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "finished" not in p.stdout
    assert p.returncode != 0 and "KeyboardInterrupt" in p.stderr, p.stderr[-2000:]


@pytest.mark.parametrize("variant", ["two_sided", "one_sided+headway+min_gap"])
def test_daqp_follows_theta_and_obstacle_changes(variant):
    """The upper layer changes θ mid-scene and obstacles come and go: DAQP swaps its cached H and
    constraint matrix (built once per θ) and still matches qpOASES at every step."""
    rng = np.random.default_rng(3)
    thetas = [TABLE2, DrivingParams(N=9, Q=1.0, R=0.3, Q_h=4.0, v_d=12.0, h_d=1.2),
              DrivingParams(N=9, Q=1.0, R=4.0, Q_h=0.5, v_d=3.0, h_d=3.5)]
    banks = {b: MPCBank(MPCConfig(backend=b, **VARIANTS[variant])) for b in ("daqp", "qpoases")}
    p = Plant(x=np.array([0.0, 8.0, 0.0]))
    lead, lead_v, worst = 40.0, 6.0, 0.0
    for k in range(400):
        theta = thetas[(k // 25) % 3]
        lead += lead_v * 0.1
        lim = None if (k // 60) % 3 == 2 else lead + lead_v * 0.1 * np.arange(1, 10) + rng.normal(0, 0.05)
        u = {b: bank.control(p.x, theta, lim).u for b, bank in banks.items()}
        worst = max(worst, abs(u["daqp"] - u["qpoases"]))
        p.step(u["qpoases"])
        if lead - p.x[0] < 8.0:  # keep the scene going: the leader jumps ahead
            lead += 30.0
    assert all(b.failures == 0 for b in banks.values())
    assert len(banks["daqp"].get(9)._direct._cache) == 6  # 3 θ × with/without an obstacle
    assert worst < 1e-8


@pytest.mark.parametrize("N", [5, 12, 15])
def test_daqp_matches_qpoases_at_other_horizons(N):
    """Calibration fits N ∈ [5, 15]: the condensed matrices are right for every horizon."""
    rng = np.random.default_rng(N)
    for variant in ("two_sided", "one_sided+headway+min_gap"):
        mpcs = {b: LongitudinalMPC(N, MPCConfig(backend=b, **VARIANTS[variant])) for b in ("daqp", "qpoases")}
        for _ in range(40):
            theta = DrivingParams(N=N, Q=1.0, R=float(rng.uniform(0.1, 5)), Q_h=float(rng.uniform(0.1, 5)),
                                  v_d=float(rng.uniform(0.5, 15)), h_d=float(rng.uniform(0.5, 4)))
            x0 = np.array([0.0, rng.uniform(0, 18), rng.uniform(-3, 2)])
            lim = None if rng.random() < 0.25 else rng.uniform(3, 60) + rng.uniform(0, 1.5) * np.arange(1, N + 1)
            r = {b: m.solve(x0, theta, lim) for b, m in mpcs.items()}
            assert r["daqp"].success and r["qpoases"].success
            assert np.max(np.abs(r["daqp"].plan - r["qpoases"].plan)) < 1e-7, (variant, theta, x0)


@pytest.mark.parametrize("gap_cost", ["two_sided", "one_sided"])
def test_a_large_valid_q_keeps_the_inputs_inside_their_bounds_on_every_backend(gap_cost):
    """SPEC §4 puts no upper bound on Q, while ρ (the input-bound slack weight) is fixed: Q = 10⁶
    made the slack cheap against the speed term and the MPC commanded ≈ −39 m/s² (2·10⁸: −434 /
    +308). The solvers take θ's cost scaled by max(1, Q/10) (the same minimum, the slack weights
    ≥ 10³ × every tracking weight): u₀ stays within [u_min, u_max] up to the slack's small
    overshoot, and every backend finds the same u₀. Q ≤ 10 is solved exactly as before."""
    from vlmmpc.control.mpc import solver_weights

    assert solver_weights(TABLE2) == (1.0, 1.68, 2.75)
    assert solver_weights(DrivingParams(N=9, Q=10.0, R=1.0, Q_h=2.0, v_d=6.0, h_d=2.0)) == (10.0, 1.0, 2.0)
    cases = [(np.array([0.0, 15.0, 0.0]), None, 2.0), (np.array([0.0, 2.0, 0.0]), None, 18.0),
             (np.array([0.0, 12.0, 0.0]), np.full(30, 40.0), 12.0)]
    for q in (1e6, 2e8):
        for x0, lim, v_d in cases:
            theta = DrivingParams(N=15, Q=q, R=1.0, Q_h=2.0, v_d=v_d, h_d=2.0)
            u = {b: MPCBank(MPCConfig(backend=b, gap_cost=gap_cost)).control(x0, theta, lim).u for b in BACKENDS}
            for b, ub in u.items():
                assert -3.5 - 0.1 <= ub <= 3.0 + 0.1, (q, b, x0, ub)  # was −39 / −434 … +308
                assert abs(ub - u["ipopt"]) < 1e-3, (q, b, u)

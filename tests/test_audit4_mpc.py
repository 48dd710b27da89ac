"""Fourth audit (2026-12-21): the lower layer against an independent reference.

Each test failed on the code before its fix:
- IPOPT failed (Restoration_Failed, …) on the one-sided gap cost with Q_h = 0, a valid θ (SPEC §4
  "Q_h in [0, 10]"): the slacks σ had no curvature and no upper bound;
- OSQP stopped at its iteration limit on a valid θ with a small R and the soft headway, every
  step of a closed loop: the fallbacks drove the ego into its leader, the other backends did not;
- ``vlmmpc.simulate(scene, mpc=MPCConfig(...))`` kept the 3.8 m default front offset on a scene of
  another ego: the MPC kept another gap than the one simulated and scored.
"""

from __future__ import annotations

import numpy as np
import pytest

import vlmmpc as vm
from vlmmpc.control.mpc import BACKENDS, LongitudinalMPC, MPCConfig
from vlmmpc.types import DrivingParams

SPEC_AGREEMENT = 1e-3  # SPEC §3: backends agree on u0 to 1e-3 m/s²

ONE_SIDED = {
    "one_sided": {"gap_cost": "one_sided"},
    "one_sided+headway": {"gap_cost": "one_sided", "min_time_headway": 1.0},
    "one_sided+gap+headway": {"gap_cost": "one_sided", "soft_min_gap": True, "d_min": 3.0, "min_time_headway": 1.0},
}


def test_one_sided_gap_cost_at_q_h_zero_is_solved_by_every_backend():
    # the audit's case: a held stop line 0.53 m behind the front bumper, Q_h = 0
    N = 11
    x0 = np.array([270.3018862372183, 4.78527295910183, 0.7258650069248516])
    limit = np.full(N, x0[0] + 3.8 - 0.5320475400286182)
    theta = DrivingParams(N=N, Q=1.0, R=0.13623534911744534, Q_h=0.0, v_d=15.568578241177695, h_d=3.0052146548825123)
    u0 = {}
    for b in BACKENDS:
        r = LongitudinalMPC(N, MPCConfig(backend=b, gap_cost="one_sided", min_time_headway=1.0)).solve(x0, theta, limit)
        assert r.success, (b, r.status)
        u0[b] = r.u0
    assert max(u0.values()) - min(u0.values()) < SPEC_AGREEMENT, u0
    assert u0["ipopt"] == pytest.approx(-3.982901, abs=1e-5)


@pytest.mark.parametrize("variant", sorted(ONE_SIDED))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_q_h_zero_sweep_ipopt_agrees_with_daqp(variant, seed):
    """Cold solves of random states with an obstacle ahead (stopped or moving leaders, stop lines,
    from touching to far) and random θ with Q_h = 0: IPOPT, the reference, must solve every one."""
    rng = np.random.default_rng(seed)
    kw = ONE_SIDED[variant]
    bank: dict[tuple[str, int], LongitudinalMPC] = {}
    failures, worst = [], 0.0
    for _ in range(40):
        N = int(rng.integers(5, 31))
        theta = DrivingParams(N=N, Q=float(rng.choice([1.0, rng.uniform(0.1, 10)])), R=float(rng.uniform(0.05, 10)),
                              Q_h=0.0, v_d=float(rng.uniform(0, 20)), h_d=float(rng.uniform(0.5, 5)))
        v0 = float(rng.uniform(0, 20))
        x0 = np.array([float(rng.uniform(0, 300)), v0, float(rng.uniform(-3.5, 3))])
        gap = float(rng.choice([rng.uniform(-0.5, 3), rng.uniform(3, 30), rng.uniform(30, 150)]))
        v_lead = float(rng.choice([0.0, rng.uniform(0, 25)]))
        limit = x0[0] + 3.8 + gap + v_lead * 0.1 * np.arange(1, N + 1)
        got = {}
        for b in ("ipopt", "daqp"):
            m = bank.get((b, N)) or bank.setdefault((b, N), LongitudinalMPC(N, MPCConfig(backend=b, **kw)))
            m.reset()
            got[b] = m.solve(x0, theta, limit)
        if not got["ipopt"].success:
            failures.append((theta, x0.tolist(), gap, v_lead, got["ipopt"].status))
            continue
        assert got["daqp"].success
        worst = max(worst, abs(got["ipopt"].u0 - got["daqp"].u0))
    assert not failures, failures[:3]
    assert worst < SPEC_AGREEMENT


def test_sigma_floor_leaves_u_unchanged_for_a_positive_q_h():
    # the floor on the slacks' weight only matters at Q_h ≈ 0: Q_h = 1e-3 gives the same u as before
    N = 15
    x0 = np.array([0.0, 12.0, 0.0])
    limit = 40.0 + 8.0 * 0.1 * np.arange(1, N + 1)
    for qh in (1e-3, 1.0, 10.0):
        theta = DrivingParams(N=N, Q=1.0, R=1.0, Q_h=qh, v_d=10.0, h_d=1.5)
        u = [LongitudinalMPC(N, MPCConfig(backend=b, gap_cost="one_sided")).solve(x0, theta, limit).u0
             for b in ("ipopt", "qpoases", "daqp")]
        assert max(u) - min(u) < 1e-5


def test_osqp_iteration_limit_is_solved_exactly_not_a_failure():
    # the audit's first failing step of scene-0061 with θ = [30, 1, 1e-4, 10, 20, 0.5] and the soft
    # headway: OSQP never converges at its 1e-9 tolerances (100 000 iterations)
    theta = DrivingParams(N=30, Q=1.0, R=1e-4, Q_h=10.0, v_d=20.0, h_d=0.5)
    x0 = np.array([0.0, 10.4544, 0.0472])
    limit = 22.559 + 1.0461 * np.arange(30)
    ref = LongitudinalMPC(30, MPCConfig(backend="daqp", min_time_headway=1.0)).solve(x0, theta, limit)
    r = LongitudinalMPC(30, MPCConfig(backend="osqp", min_time_headway=1.0)).solve(x0, theta, limit)
    assert r.success, r.status
    assert "maximum iterations" in r.status and "qpoases" in r.status  # the status says what happened
    assert r.u0 == pytest.approx(ref.u0, abs=1e-6)
    assert np.allclose(r.plan, ref.plan, atol=1e-5)


def test_simulate_with_an_mpc_config_object_takes_the_scenes_ego_geometry(small_synth):
    scenes = vm.load_scenes(dataroot=small_synth, names="scene-0061",
                            overrides=["ego.rear_axle_to_front=4.6", "ego.length=5.6"])
    scene = scenes[0]
    assert scene.ego.rear_axle_to_front == 4.6
    as_dict = vm.simulate(scene, mpc={"backend": "daqp"})
    as_object = vm.simulate(scene, mpc=vm.MPCConfig(backend="daqp"))
    assert np.array_equal(as_dict.trajectory.u.to_numpy(), as_object.trajectory.u.to_numpy())
    with pytest.raises(ValueError, match="front_offset"):
        vm.simulate(scene, mpc=vm.MPCConfig(backend="daqp", front_offset=4.0))
    with pytest.raises(ValueError, match="front_offset"):
        vm.simulate(scene, mpc={"backend": "daqp", "front_offset": 4.0})


def test_the_simulator_refuses_an_mpc_of_another_ego(small_synth):
    from vlmmpc.sim import SimConfig, simulate

    scene = vm.load_scenes(dataroot=small_synth, names="scene-0061")[0]
    with pytest.raises(ValueError, match="rear_axle_to_front"):
        simulate(scene, DrivingParams(N=9, Q=1, R=1.68, Q_h=2.75, v_d=6.44, h_d=2.6),
                 mpc=MPCConfig(backend="daqp", front_offset=scene.ego.rear_axle_to_front + 0.8), cfg=SimConfig())

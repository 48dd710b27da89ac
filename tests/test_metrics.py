"""Scene metrics (SPEC §7): known answers for PET, headway, TTC, DRAC, RMS, jerk, comfort,
collisions, progress, latency and completion, and the scalar-metric registry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlmmpc import metrics as M
from vlmmpc.metrics import (
    METRICS, comfort, completion_summary, drac, first_collision, jerk, jerk_rms,
    latency_summary, max_abs, min_headway, min_pet, pet_profile, progress_ratio, register, rms,
    rms_acc_logged, scalar_metrics, time_headway, ttc,
)

DT = 0.1


def _grid(t_end: float, dt: float = DT) -> np.ndarray:
    return np.round(np.arange(0.0, t_end + dt / 2, dt), 10)


# --- PET --------------------------------------------------------------------------------------


@pytest.mark.parametrize("gap, v", [(20.0, 10.0), (15.0, 5.0), (7.5, 2.5)])
def test_pet_constant_speed_follower_is_gap_over_speed(gap, v):
    t = _grid(20.0)
    front = v * t
    rear = gap + v * t
    p, pet = pet_profile(t, front, t, rear)
    assert p[0] == pytest.approx(gap) and p[-1] == pytest.approx(v * 20.0)
    np.testing.assert_allclose(np.diff(p), 0.25, atol=1e-9)
    np.testing.assert_allclose(pet, gap / v, atol=1e-9)
    assert min_pet(t, front, [(t, rear)]) == pytest.approx(gap / v, abs=0.01)


def test_pet_leader_on_its_own_sparser_clock():
    # the leader sampled at irregular ~2 Hz keyframes: linear motion, still exactly g/v
    t = _grid(20.0)
    tl = np.cumsum(np.r_[0.0, np.tile([0.4, 0.6, 0.5], 13)])
    assert min_pet(t, 10.0 * t, [(tl, 20.0 + 10.0 * tl)]) == pytest.approx(2.0, abs=1e-9)


def _stopping_pair():
    """Leader rear at 20 m, 10 m/s, braking at 2 m/s² -> stops at 45 m at t = 5 s. Ego front at
    0 m, 10 m/s until t = 3.2 s, then 5 m/s² -> stops at 42 m (3 m behind) at t = 5.2 s."""
    t = _grid(12.0)
    tr = np.minimum(t, 5.0)
    rear = 20.0 + 10.0 * tr - tr**2
    tb = np.clip(t - 3.2, 0.0, 2.0)
    front = 10.0 * np.minimum(t, 3.2) + 10.0 * tb - 2.5 * tb**2
    return t, front, rear


def _stopping_pet_by_hand(p: np.ndarray) -> np.ndarray:
    te = np.where(p <= 32.0, p / 10.0, 3.2 + (10.0 - np.sqrt(np.maximum(100.0 - 10.0 * (p - 32.0),
                                                                        0.0))) / 5.0)
    tl = 5.0 - np.sqrt(45.0 - p)
    return te - tl


def test_pet_leader_stops_and_ego_stops_3m_behind():
    t, front, rear = _stopping_pair()
    p, pet = pet_profile(t, front, t, rear)
    assert p[0] == pytest.approx(20.0) and p[-1] == pytest.approx(42.0, abs=1e-6)
    # away from the stop (where time-of-reach is ill-conditioned) the profile is the hand value
    near = p <= 41.0
    np.testing.assert_allclose(pet[near], _stopping_pet_by_hand(p[near]), atol=0.01)
    # the last point: ego arrives at 42 m at 5.2 s, the leader's rear left it at 5 - sqrt(3) s
    assert pet[-1] == pytest.approx(5.2 - (5.0 - math.sqrt(3.0)), abs=0.15)
    # by hand: the minimum is where both speeds are equal (p = 40 m): 0.2 + 0.6 sqrt(5) s
    hand = 0.2 + 0.6 * math.sqrt(5.0)
    got = min_pet(t, front, [(t, rear)])
    assert got >= hand - 0.005
    assert got == pytest.approx(hand, abs=0.01)
    assert p[np.argmin(pet)] == pytest.approx(40.0, abs=0.5)


def test_pet_collision_with_stopped_leader_is_zero_even_without_flag():
    # the ego drives through a stopped car: the car never left 30 m, so the profile has no point
    # (it read 3 s, "ego arrives − car first seen", before the audit of 2026-12-25); the overlap
    # check catches the drive-through
    t = _grid(6.0)
    front = 10.0 * t
    rear = np.full_like(t, 30.0)
    p, pet = pet_profile(t, front, t, rear)
    assert p.size == 0 and pet.size == 0
    assert min_pet(t, front, [(t, rear)]) == 0.0
    assert min_pet(t, front, [(t, rear)], collided=True) == 0.0


def test_pet_negative_when_ego_reaches_point_first_and_clamped():
    # leader rear 10 + 2t, ego front 10t: the ego runs through it; at p = 20: 2 s - 5 s = -3 s
    # (the leader's last sample, reached while moving: it leaves it then)
    t = _grid(5.0)
    p, pet = pet_profile(t, 10.0 * t, t, 10.0 + 2.0 * t)
    assert p[-1] == pytest.approx(20.0)
    assert pet.min() == pytest.approx(-3.0, abs=1e-9)
    assert min_pet(t, 10.0 * t, [(t, 10.0 + 2.0 * t)]) == 0.0


def test_collided_flag_gives_zero_for_a_safe_follower():
    t = _grid(10.0)
    assert min_pet(t, 10.0 * t, [(t, 20.0 + 10.0 * t)], collided=True) == 0.0
    assert min_pet(t, 10.0 * t, [], collided=True) == 0.0


def test_pet_no_car_following_is_nan():
    t = _grid(10.0)
    assert math.isnan(min_pet(t, 10.0 * t, []))
    # a leader far ahead whose rear the ego never reaches
    assert math.isnan(min_pet(t, 10.0 * t, [(t, 500.0 + 10.0 * t)]))
    p, pet = pet_profile(t, 10.0 * t, t, 500.0 + 10.0 * t)
    assert p.size == 0 and pet.size == 0


def test_pet_minimum_over_segments():
    t = _grid(20.0)
    front = 10.0 * t
    seg1 = (t[t <= 8.0], 30.0 + 10.0 * t[t <= 8.0])   # PET 3 s
    seg2 = (t[t >= 10.0], 15.0 + 10.0 * t[t >= 10.0])  # a cut-in at 15 m: PET 1.5 s
    assert min_pet(t, front, [seg1]) == pytest.approx(3.0)
    assert min_pet(t, front, [seg1, seg2]) == pytest.approx(1.5)


def test_pet_robust_to_nan_and_backward_jitter():
    t = _grid(20.0)
    rear = 20.0 + 10.0 * t
    rear[50] = np.nan
    rear[80] -= 0.3  # the track jitters backwards once: an error of at most jitter / v
    got = min_pet(t, 10.0 * t, [(t, rear)])
    assert got == pytest.approx(2.0, abs=0.3 / 10.0 + 1e-9)
    assert got < 2.0  # the jitter is seen (conservatively), not hidden
    # a 5 m positioning glitch backwards at t = 8.0 s: the monotone track holds 99 m from 7.9
    # to 8.0 s, then reaches 101 m at 8.1 s; just past p = 99 m the leader left at
    # 8.0 + (p − 99)/20 s and the ego arrives at p/10 s: PET → 1.9 s (the 0.25 m grid alone gave
    # 1.9125 at p = 99.25; the refinement every 1 cm finds 1.9005)
    rear = 20.0 + 10.0 * t
    rear[80] -= 5.0
    assert min_pet(t, 10.0 * t, [(t, rear)]) == pytest.approx(1.9, abs=1e-3)


def test_pet_rejects_unordered_time():
    t = np.array([0.0, 1.0, 1.0, 2.0])
    with pytest.raises(ValueError):
        pet_profile(t, t, t, t + 5.0)
    with pytest.raises(ValueError):
        pet_profile(t[:3], t, t, t)


# --- headway, TTC, DRAC ---------------------------------------------------------------------


def test_time_headway_known_values():
    h = time_headway([20.0, 20.0, np.nan, 5.0, 3.0], [10.0, 0.0, 10.0, 0.05, 1.5])
    assert h[0] == pytest.approx(2.0)
    assert np.isinf(h[1]) and np.isinf(h[3])  # v below v_min: standing still
    assert np.isnan(h[2])                     # no obstacle
    assert h[4] == pytest.approx(2.0)
    assert min_headway([20.0, 20.0, np.nan, 5.0, 3.0], [10.0, 0.0, 10.0, 0.05, 1.5]) == 2.0
    assert math.isnan(min_headway([np.nan, np.nan], [1.0, 2.0]))
    assert np.isinf(min_headway([5.0], [0.0]))
    assert min_headway([5.0, -0.4, 2.0], [5.0, 5.0, 5.0]) == 0.0  # reached: 0, never negative


def test_ttc_closed_form():
    out = ttc([30.0, 30.0, 30.0, np.nan, -1.0], [15.0, 5.0, 4.0, 10.0, 10.0],
              [5.0, 5.0, 6.0, 0.0, 0.0])
    assert out[0] == pytest.approx(3.0)     # 30 / (15 - 5)
    assert np.isinf(out[1]) and np.isinf(out[2])  # not closing
    assert np.isnan(out[3])
    assert out[4] == 0.0                    # already in contact


def test_drac_closed_form():
    out = drac([25.0, 25.0, 0.0, np.nan, 8.0], [15.0, 5.0, 10.0, 10.0, 6.0],
               [5.0, 5.0, 0.0, 0.0, 2.0])
    assert out[0] == pytest.approx(10.0**2 / 50.0)  # 2 m/s²
    assert out[1] == 0.0 and out[2] == 0.0
    assert np.isnan(out[3])
    assert out[4] == pytest.approx(1.0)
    # braking at exactly DRAC closes the relative speed when the gap is used up
    g, c = 25.0, 10.0
    d = float(drac(g, 15.0, 5.0))
    assert c**2 / (2 * d) == pytest.approx(g)


# --- smoothness and comfort -------------------------------------------------------------------


def test_rms_of_sinusoid_over_whole_periods():
    amp, period = 1.7, 4.0
    t = np.arange(0.0, 3 * period, DT)  # three whole periods, end point excluded
    a = amp * np.sin(2 * np.pi * t / period)
    assert rms(a) == pytest.approx(amp / math.sqrt(2.0), rel=1e-12)
    assert rms([3.0, 4.0, np.nan]) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(rms([]))


def test_jerk_of_ramp_is_constant():
    t = np.cumsum(np.r_[0.0, np.tile([0.1, 0.15, 0.05], 10)])
    a = 0.5 + 1.7 * t
    j = jerk(t, a)
    assert j.shape == (len(t) - 1,)
    np.testing.assert_allclose(j, 1.7, rtol=1e-9)
    assert jerk_rms(t, a) == pytest.approx(1.7)
    assert math.isnan(jerk_rms([0.0], [1.0]))
    with pytest.raises(ValueError):
        jerk([0.0, 0.0], [1.0, 2.0])


def test_max_abs():
    assert max_abs([-3.0, 2.0, np.nan]) == 3.0
    assert math.isnan(max_abs([]))


def test_rms_acc_logged_true_value_and_authors_half():
    rng = np.random.default_rng(0)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.4, 0.6, 39)])  # keyframe spacing
    assert rms_acc_logged(t, 3.0 + 0.8 * t) == pytest.approx(0.8, abs=1e-9)
    # a smooth speed profile: close to the analytic RMS of its derivative
    period = 10.0
    tt = np.linspace(0.0, 2 * period, 41)
    v = 5.0 + np.sin(2 * np.pi * tt / period)
    assert rms_acc_logged(tt, v) == pytest.approx((2 * np.pi / period) / math.sqrt(2), rel=0.05)
    # the authors' formula (second difference of position / dt, dt = 0.5) gives half
    t5 = np.arange(0.0, 20.0, 0.5)
    x = 3.0 * t5 + 0.4 * t5**2
    theirs = np.diff(x, 2) / 0.5
    assert rms(theirs) == pytest.approx(0.5 * rms_acc_logged(t5, 3.0 + 0.8 * t5))


def test_comfort_flags_trip_at_nuplan_bounds():
    t = np.array([0.0, 10.0, 20.0])  # slow enough that jerk stays small
    ok = comfort(t, np.array([0.0, 2.40, -4.05]))
    assert ok["lon_acc_ok"] and ok["jerk_ok"] and ok["comfortable"]
    assert ok["max_lon_acc"] == 2.40 and ok["min_lon_acc"] == -4.05
    assert ok["max_abs_jerk"] == pytest.approx(0.645)
    assert not comfort(t, np.array([0.0, 2.41, 0.0]))["lon_acc_ok"]
    bad = comfort(t, np.array([0.0, -4.06, 0.0]))
    assert not bad["lon_acc_ok"] and not bad["comfortable"] and bad["jerk_ok"]
    tj = np.array([0.0, 0.1])
    assert comfort(tj, np.array([0.0, 0.4125]))["jerk_ok"]       # 4.125 m/s³
    jb = comfort(tj, np.array([0.0, 0.4135]))                    # 4.135 m/s³
    assert not jb["jerk_ok"] and jb["lon_acc_ok"] and not jb["comfortable"]
    custom = comfort(t, np.array([0.0, 2.40, 0.0]), lon_max=2.0)
    assert not custom["comfortable"]
    assert all(isinstance(ok[k], bool) for k in ("lon_acc_ok", "jerk_ok", "comfortable"))


# --- collisions, progress ---------------------------------------------------------------------


def test_first_collision():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    v = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    assert first_collision(t, np.array([5.0, 2.0, np.nan, 0.0, -1.0]), v) == (0.3, 2.0)
    assert first_collision(t, np.array([5.0, 2.0, np.nan, 0.5, 1.0]), v) is None
    assert first_collision(t, np.full(5, np.nan), v) is None


def test_progress_ratio():
    assert progress_ratio([10.0, 20.0, 60.0], [0.0, 100.0]) == pytest.approx(0.5)
    assert math.isnan(progress_ratio([0.0, 1.0], [5.0, 5.0]))
    assert math.isnan(progress_ratio([], [0.0, 10.0]))


# --- latency, completion ----------------------------------------------------------------------


def test_latency_summary_matches_numpy():
    x = np.arange(1, 101, dtype=float)
    s = latency_summary(list(x) + [np.nan])
    assert s["p95"] == pytest.approx(np.percentile(x, 95))
    assert s["p95"] == pytest.approx(95.05)
    assert s["mean"] == 50.5 and s["median"] == 50.5 and s["max"] == 100.0 and s["n"] == 100
    e = latency_summary([])
    assert e["n"] == 0 and all(math.isnan(e[k]) for k in ("mean", "median", "p95", "max"))


def test_completion_summary():
    s = completion_summary([True, False, True, False],
                           {"a": [True, True], "b": [True, False]})
    assert s == {"call_completion": 0.5, "scene_completion": 0.5, "n_calls": 4,
                 "n_scenes": 2, "fallbacks": 1, "clamped": 0, "all_failed": False}
    s2 = completion_summary([False, True, True], {"a": [True, True, True]})
    assert s2["call_completion"] == pytest.approx(2 / 3)
    assert s2["scene_completion"] == 1.0 and s2["fallbacks"] == 0
    with pytest.raises(ValueError):
        completion_summary([True], {"a": [True, True]})
    e = completion_summary([], {})
    assert math.isnan(e["call_completion"]) and math.isnan(e["scene_completion"])


# --- registry ---------------------------------------------------------------------------------

EXPECTED = ["min_pet", "min_headway", "min_ttc", "max_drac", "rms_acc", "rms_jerk",
            "max_abs_acc", "max_abs_jerk", "comfortable", "collision", "collision_time",
            "collision_speed", "progress"]


def _follow_run(gap0: float = 20.0, v: float = 10.0, t_end: float = 10.0) -> dict:
    t = _grid(t_end)
    front = v * t
    rear = gap0 + v * t
    return {"t": t, "s": front - 3.8, "front_s": front, "v": np.full_like(t, v),
            "a": np.zeros_like(t), "gap": rear - front, "lead_v": np.full_like(t, v),
            "leaders": [(t, rear)], "s_log": front - 3.8}


def test_scalar_metrics_following_run():
    m = scalar_metrics(_follow_run())
    assert list(m) == EXPECTED
    assert m["min_pet"] == pytest.approx(2.0, abs=0.01)
    assert m["min_headway"] == pytest.approx(2.0)
    assert np.isinf(m["min_ttc"]) and m["max_drac"] == 0.0
    assert m["rms_acc"] == 0.0 and m["rms_jerk"] == 0.0 and m["max_abs_acc"] == 0.0
    assert m["comfortable"] is True and m["collision"] is False
    assert math.isnan(m["collision_time"]) and math.isnan(m["collision_speed"])
    assert m["progress"] == pytest.approx(1.0)


def test_scalar_metrics_collision_run():
    d = _follow_run()
    t = d["t"]
    rear = np.full_like(t, 30.0)  # a stopped car at 30 m, the ego does not brake
    d.update(gap=rear - d["front_s"], lead_v=np.zeros_like(t), leaders=[(t, rear)])
    m = scalar_metrics(d)
    assert m["collision"] is True
    assert m["collision_time"] == pytest.approx(3.0) and m["collision_speed"] == 10.0
    assert m["min_pet"] == 0.0
    assert m["min_ttc"] == 0.0
    # the simulator's own check (any obstacle) replaces the gap check when given
    d2 = _follow_run()
    d2["collision_at"] = (4.2, 3.3)
    m2 = scalar_metrics(d2)
    assert m2["collision"] is True and m2["collision_time"] == 4.2 and m2["min_pet"] == 0.0
    # with a collision the headway and TTC are 0 too, although the road user ahead at every step
    # was the leader 2 s away (a car cutting in between two steps is that at no step; the row
    # read min_ttc 7.04 s for a collision before the eighth audit); DRAC stays the leader's
    assert m2["min_headway"] == 0.0 and m2["min_ttc"] == 0.0 and m2["max_drac"] == 0.0
    d2["collision_at"] = None
    assert scalar_metrics(d2)["collision"] is False
    # a gap <= 0 to a stop line or crossing point is not a contact: with the simulator's
    # contact test saying "none", the row stays consistent (no collision, no time, PET defined)
    d3 = _follow_run()
    d3["gap"] = d3["gap"] - 25.0  # the nearest obstacle (a stop line) was passed
    d3["collision_at"] = None
    m3 = scalar_metrics(d3)
    assert m3["collision"] is False and math.isnan(m3["collision_time"]) and m3["min_pet"] > 0


def test_scalar_metrics_without_leader():
    d = _follow_run()
    nan = np.full_like(d["t"], np.nan)
    d.update(gap=nan, lead_v=nan, leaders=[])
    m = scalar_metrics(d)
    for k in ("min_pet", "min_headway", "min_ttc", "max_drac", "collision_time"):
        assert math.isnan(m[k]), k
    assert m["collision"] is False


def test_register_adds_a_metric():
    try:
        @register("mean_speed_test")
        def _mean_speed(d):
            return float(np.mean(d["v"]))

        assert scalar_metrics(_follow_run())["mean_speed_test"] == 10.0
        with pytest.raises(ValueError):
            register("mean_speed_test")(_mean_speed)
    finally:
        METRICS.pop("mean_speed_test", None)
    assert list(METRICS) == EXPECTED
    assert M.pet_paper is not None  # kept


def test_min_pet_finds_a_minimum_between_the_grid_points():
    """The leader speeds up from 8 to 12 m/s at p = 60.4 m, between two 0.25 m grid points: PET
    falls as 2.5 − p/40 before and rises as p/60 − 0.0567 after, minimum 0.99 s exactly there
    (the grid alone gives 0.99167)."""
    import numpy as np

    from vlmmpc.metrics import min_pet, pet_profile

    te = np.arange(0.0, 10.0001, 0.1)
    tl = np.arange(0.0, 10.0001, 0.05)
    rl = np.where(tl <= 5.05, 20.0 + 8.0 * tl, 60.4 + 12.0 * (tl - 5.05))
    _, grid = pet_profile(te, 10.0 * te, tl, rl)
    assert grid.min() > 0.9915
    for known in (False, True):
        assert abs(min_pet(te, 10.0 * te, [(tl, rl)], contacts_known=known) - 0.99) < 5e-4

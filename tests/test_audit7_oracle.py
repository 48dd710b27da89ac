"""Seventh audit (oracle): safety numbers recomputed by an independent oracle (own path
interpolation, exact ZOH ego motion between the steps, shapely boxes every 1 ms, PET over the
followed leader's own track) on hand-built scenes through the loaders' assembly code.

Each test states the defect, the expected value and why (SPEC §2, §7; docs/metrics.md,
docs/concepts.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlmmpc.data.scene_build import RawTrack, assemble_scene
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import SimConfig, replay_log
from vlmmpc.types import SceneTags

T = np.arange(0.0, 20.0 + 1e-9, 0.5)


def _scene(ego_x, tracks, name="audit7"):
    ts = (1_500_000_000_000_000 + np.round(T * 1e6)).astype(np.int64)
    ego_x = np.asarray(ego_x, float) + 0 * T
    return assemble_scene(token=name, name=name, location="singapore-onenorth", description=name,
                          tags=SceneTags(), timestamps_us=ts, ego_x=ego_x, ego_y=np.zeros_like(T),
                          ego_yaw=np.zeros_like(T), tracks=tracks, images=[None] * len(T),
                          can_speed=None, path_ahead=None)


def _car(token, t, x, y, yaw=0.0, length=4.5, width=1.8):
    t = np.asarray(t, dtype=float)
    return RawTrack(token, "vehicle.car", length, width, t, np.asarray(x, float) + 0 * t,
                    np.asarray(y, float) + 0 * t, np.full_like(t, yaw))


# --- PET of an object that never moved ------------------------------------------------------

@pytest.mark.parametrize("t_first", [0.0, 5.0, 6.5])
def test_pet_is_undefined_for_a_parked_car_the_ego_passes(t_first):
    """A parked car beside the lane (centre 2.2 m left: its edge 1.3 m from the path, inside the
    1.5 m corridor, 0.35 m clear of the ego's side, so no contact) is the "leader" until the
    ego's front bumper reaches its rear. It never moved, so there is no point its rear bumper
    *left*: PET is undefined (NaN; docs/concepts.md "NaN ... where the only obstacle never
    moved"). metrics.min_pet's range [max(front[0], rear[0]), min(front[-1], rear[-1])]
    collapses to the car's rear point and ``_first_reach`` returns the segment's first time
    for it, so min_pet = (time the ego reaches the car) − (time the car was first seen):
    7.395 s, 2.395 s, and 0.895 s — a "near miss" (< 1 s) — when the car is annotated from
    6.5 s (nuScenes objects appear when they come into range). Expected: NaN in every case."""
    ta = np.arange(t_first, 20.0 + 1e-9, 0.5)
    sc = _scene(10.0 * T, [_car("parked", ta, 80.0, 2.2)])
    res = replay_log(sc)
    assert res.contacts == []
    row = metrics_row(sc, "real_world", res)
    assert math.isnan(row["min_pet"]), row["min_pet"]


def test_pet_of_a_moving_leader_is_unchanged_by_the_parked_car_rule():
    """Property (passes now): a leader at 5 m/s 13.95 m ahead of a 5 m/s ego gives PET
    13.95/5 = 2.79 s (oracle and vlmmpc agree); it must stay so after any fix of the above."""
    tl = np.arange(0.0, 10.0 + 1e-9, 0.5)
    sc = _scene(5.0 * T, [_car("lead", tl, 20.0 + 5.0 * tl, 0.0)])
    row = metrics_row(sc, "real_world", replay_log(sc))
    assert row["min_pet"] == pytest.approx(2.79, abs=1e-6)


# --- headway / TTC blind to the car the ego crashes into -----------------------------------

def test_ttc_and_headway_see_an_overtaker_the_ego_runs_into():
    """A replayed follower (9 m/s) drives through the 5 m/s ego from behind (active_rear, not at
    fault), is wholly ahead by 6 s and slows to 2 m/s at 8 s; the ego runs into its rear at
    11.65 s (active_front, at fault: collision, PET 0 — both right). But ``lead_gap`` ("bumper
    gap to the nearest road user ahead", docs/metrics.md) stays NaN the whole time the car is
    ahead (the follower is excluded from the *followed* obstacle, SPEC §2, and the metrics reuse
    that selection), so the row says collision = True with min_headway = NaN and min_ttc = NaN
    ("none": no road user ahead) — a row that contradicts itself (SPEC §7). Expected: lead_gap
    finite once the car is ahead (4.95 m at t = 10 s: rear at 58.75 m, front bumper at 53.8 m),
    min_ttc 0 (gap ≤ 0 while closing), min_headway finite."""
    x = np.where(T < 8, -15 + 9 * T, -15 + 72 + 2 * (T - 8))
    sc = _scene(5.0 * T, [_car("overtaker", T, x, 0.0)])
    res = replay_log(sc)
    assert [c["cls"] for c in res.contacts] == ["active_rear", "active_front"]
    row = metrics_row(sc, "real_world", res)
    assert row["collision"] and row["min_pet"] == 0.0
    tr = res.trajectory
    k = int(np.argmin(np.abs(tr["t"].to_numpy() - 10.0)))
    assert tr["lead_gap"].iloc[k] == pytest.approx(4.95, abs=0.05)
    assert row["min_ttc"] == pytest.approx(0.0, abs=1e-6)
    assert np.isfinite(row["min_headway"])


# --- crossing overrun: entering the corridor between two steps -----------------------------

@pytest.mark.parametrize("x_c", [60.0, 60.1, 60.2, 60.3, 60.4])
def test_crossing_overrun_counted_wherever_the_grid_falls(x_c):
    """A car crossing from the right (yaw 90°, 6 m/s) enters the 1.5 m corridor 0.03 s before
    the ego's rear bumper leaves its along-path extent; it misses the ego (it would touch the
    ego's side 0.09 s after entering). By the documented rule (loop.find_overruns: "in the
    corridor at some moment while the ego box still overlapped its along-path extent";
    docs/status.md: a road user that enters the corridor while the ego is still alongside counts)
    this is a crossing overrun, and SPEC §7 / docs say the overruns do not depend on where the
    10 Hz grid falls. find_overruns tests "alongside and in the corridor" at the control steps
    only (the ``while j < m and alongside[j]`` loop), so the count is 1 or 0 depending on the
    grid phase (here moved by the crossing point x_c). Expected 1 for every x_c."""
    t_r = (x_c + 0.9 + 1.0) / 5.0  # ego rear (x - 1.0) passes the far edge x_c + 0.9
    t_e = t_r - 0.03               # the car's edge enters the corridor (|y| - 2.25 = 1.5)
    y = -3.75 + 6.0 * (T - t_e)
    sc = _scene(5.0 * T, [_car("crosser", T, x_c, y, yaw=math.pi / 2)])
    res = replay_log(sc)
    assert res.contacts == []
    assert len([o for o in res.overruns if o["kind"] == "crossing"]) == 1


# --- the re-check of the fixes above (a second helper, the same day): each failed on the first fix --

T_RC = np.arange(0.0, 20.0 + 1e-9, 0.5)


def _rc_scene(ego_x, tracks, name="rc"):
    ts = (1_500_000_000_000_000 + np.round(T_RC * 1e6)).astype(np.int64)
    return assemble_scene(token=name, name=name, location="singapore-onenorth", description=name,
                          tags=SceneTags(), timestamps_us=ts, ego_x=np.asarray(ego_x, float) + 0 * T_RC,
                          ego_y=np.zeros_like(T_RC), ego_yaw=np.zeros_like(T_RC), tracks=tracks,
                          images=[None] * len(T_RC), can_speed=None, path_ahead=None)


def _rc_car(token, x, y, length=4.5, width=1.8):
    return RawTrack(token, "vehicle.car", length, width, T_RC, np.asarray(x, float) + 0 * T_RC,
                    np.asarray(y, float) + 0 * T_RC, np.zeros_like(T_RC))


def test_pet_keeps_last_point_of_a_moving_leaders_segment():
    """A leader (8 m/s, braking to 2 m/s by t=8) steers out of the lane at t=8..9; the logged ego
    (8 m/s) later reaches the point where the leader's rear was when it left the corridor. PET
    decreases towards that point (ego faster than leader), so the minimum is at the segment's
    last point: te(p_end) - t_end = 2.2956 s (own oracle, 1 ms ego, 5 mm points; the pre-fix
    first-reach rule gives 2.2938). metrics.csv says 2.3687 (+73 ms): ``metrics._leaves`` makes
    p == rear_s[-1] NaN ("never left") although the leader was moving there, so the last 0.25 m
    PET_STEP interval is lost (2.4625 against 2.3706 at sim.dt 0.25)."""
    lead_x = np.where(T_RC < 4, 40 + 8 * T_RC, np.where(T_RC < 8, 72 + 8 * (T_RC - 4) - 0.75 * (T_RC - 4) ** 2, 92 + 2 * (T_RC - 8)))
    y = np.clip((T_RC - 8.0) * 4.0, 0, 4.0)
    sc = _rc_scene(8.0 * T_RC, [_rc_car("lead", lead_x, y)])
    # oracle values (the segment ends at the last step the leader is in the corridor: 8.6 s / 8.5 s)
    for dt, expected in ((0.1, 2.2956), (0.25, 2.3706)):
        res = replay_log(sc, SimConfig(dt=dt))
        assert res.contacts == []
        assert metrics_row(sc, "real_world", res)["min_pet"] == pytest.approx(expected, abs=0.005)


def test_parked_car_with_annotation_jitter_has_no_pet():
    """A parked car (beside the lane at d=2.2 m, in the 1.5 m corridor, never touched) that the
    logged ego passes at 10 m/s has no car-following PET: it never moved (fix #1 makes the exact
    annotation NaN). One keyframe 5 cm off (t=11 s, ordinary annotation noise on real data)
    gives min_pet = 0.895 s — a false near miss: the cumulative maximum of the rear bumper "leaves"
    the points of the 5 cm jitter band at the jitter's keyframe."""
    x = np.full(len(T_RC), 120.0)
    x[T_RC == 11.0] = 120.05
    sc = _rc_scene(10.0 * T_RC, [_rc_car("parked", x, 2.2)])
    res = replay_log(sc)
    assert res.contacts == []
    assert math.isnan(metrics_row(sc, "real_world", res)["min_pet"])


def test_overtaker_emerging_ahead_is_not_a_zero_headway():
    """A replayed car (9 m/s) comes from behind beside the ego (d=2.0 m: in the corridor, no
    contact) and drives away ahead of the logged ego (5 m/s) — it never slows, the ego never
    closes in (TTC = inf, DRAC = 0). Since fix #2 (overtakers_ahead in lead_gap) its first
    sample wholly ahead has a gap of (9-5)·(phase of the grid) ≤ 0.4 m, so min_headway is
    0.03 s here (0.004–0.09 s on seed-5 scenes, varying with sim.dt): a number set by where the
    grid falls, for a car pulling away. Expected: the scene's headway is not driven by it (NaN:
    no other road user ahead) — count an overtaker's headway only while the ego closes in on it."""
    sc = _rc_scene(5.0 * T_RC, [_rc_car("ovt", -15 + 9.0 * T_RC, 2.0)])
    res = replay_log(sc)
    row = metrics_row(sc, "real_world", res)
    assert res.contacts == [] and not (row["min_ttc"] < math.inf)  # inf or NaN: never closing in on anything
    assert not (row["min_headway"] < 0.5)

"""Contacts, fault, overruns and the yield look-ahead (SPEC §2, §7; issue: trustworthy safety
numbers). Scenes are built by hand through the loaders' own assembly code so each rule is
exercised in isolation, over sweeps rather than one example."""

from __future__ import annotations

import math

import numpy as np
import pytest

import vlmmpc.sim.loop as loop
import vlmmpc.sim.obstacles as obstacles
from vlmmpc.control.mpc import MPCConfig
from vlmmpc.data.scene_build import RawTrack, assemble_scene
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import (SceneTracks, SimConfig, _grid, boxes_overlap, classify, find_overruns, replay_log,
                        simulate, yield_look_ahead)
from vlmmpc.sim.contacts import box_corners
from vlmmpc.types import DrivingParams, EgoGeometry, SceneTags, StopLine

QP = MPCConfig(backend="qpoases")
EGO = EgoGeometry()


def straight_scene(v_ego: float, tracks: list[RawTrack], *, duration: float = 20.0, stop_lines=(),
                   name: str = "hand"):
    """A straight road along +x; the logged ego drives at ``v_ego`` m/s from x = 0 (rear axle)."""
    t = np.arange(0.0, duration + 1e-9, 0.5)
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    sc = assemble_scene(token=name, name=name, location="singapore-onenorth", description=name,
                        tags=SceneTags(), timestamps_us=ts, ego_x=v_ego * t, ego_y=np.zeros_like(t),
                        ego_yaw=np.zeros_like(t), tracks=tracks, images=[None] * len(t),
                        can_speed=(t, np.full_like(t, v_ego)), path_ahead=None)
    if stop_lines:
        from dataclasses import replace
        sc = replace(sc, stop_lines=tuple(stop_lines))
    return sc


def car(token: str, t, x, y, yaw=0.0, length=4.5, width=1.8, category="vehicle.car") -> RawTrack:
    t = np.asarray(t, dtype=float)
    return RawTrack(token, category, length, width, t, np.asarray(x, dtype=float) + 0 * t,
                    np.asarray(y, dtype=float) + 0 * t, np.full_like(t, yaw))


SLOW = DrivingParams(N=10, Q=1.0, R=1.0, Q_h=1.0, v_d=4.0, h_d=1.5)


# --- geometry ---------------------------------------------------------------------------------

def test_a_car_passing_035_m_to_the_side_is_no_contact():
    """A slanted car beside the ego: its Frenet band overlaps the ego's (the old test said
    "collision"), its oriented box is 0.35 m away."""
    from shapely.geometry import Polygon

    ego = (0.0, 0.0, 0.0, EGO.length, EGO.width)
    yaw, x = math.radians(-25), 3.0  # turning in, level with the ego's front
    # place the car so the gap between the boxes is 0.35 m
    for y in np.linspace(0.5, 5.0, 4501):
        if Polygon(box_corners(x, y, yaw, 4.5, 1.8)).distance(Polygon(box_corners(*ego))) >= 0.35:
            break
    half_par = 0.5 * (4.5 * abs(math.cos(yaw)) + 1.8 * abs(math.sin(yaw)))
    half_perp = 0.5 * (4.5 * abs(math.sin(yaw)) + 1.8 * abs(math.cos(yaw)))
    # the old Frenet-band test would have flagged it
    assert abs(x) - half_par < EGO.length / 2 and abs(y) - half_perp < EGO.width / 2
    args = (np.array([x]), np.array([yaw]), np.array([4.5]), np.array([1.8]))
    assert not boxes_overlap(ego, args[0], np.array([y]), *args[1:])[0]
    assert boxes_overlap(ego, args[0], np.array([y - 0.4]), *args[1:])[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_overlap_agrees_with_shapely(seed):
    from shapely.geometry import Polygon

    rng = np.random.default_rng(seed)
    m = 400
    x, y = rng.uniform(-6, 6, m), rng.uniform(-4, 4, m)
    yaw, ln, wd = rng.uniform(-np.pi, np.pi, m), rng.uniform(0.5, 12, m), rng.uniform(0.5, 3, m)
    ego = (0.3, -0.2, 0.4, 4.8, 1.9)
    got = boxes_overlap(ego, x, y, yaw, ln, wd)
    e = Polygon(box_corners(*ego))
    want = np.array([Polygon(box_corners(x[i], y[i], yaw[i], ln[i], wd[i])).intersection(e).area > 1e-9
                     for i in range(m)])
    assert (got == want).all()
    assert 20 < want.sum() < m - 20  # the sweep has both cases


# --- fault classes ----------------------------------------------------------------------------

def test_classes_follow_nuplan():
    sc = straight_scene(10.0, [])
    s = 20.0  # rear axle at x = 20: the ego box spans x = 19 .. 23.8
    assert classify(sc, s, 0.0, (18.0, 0.0), 0.0, (4.5, 1.8), 5.0) == "stopped_ego"
    assert classify(sc, s, 5.0, (26.0, 0.0), 0.0, (4.5, 1.8), 0.0) == "stopped_track"
    assert classify(sc, s, 5.0, (17.0, 0.0), 0.0, (4.5, 1.8), 8.0) == "active_rear"
    assert classify(sc, s, 5.0, (26.0, 0.2), 0.0, (4.5, 1.8), 2.0) == "active_front"
    assert classify(sc, s, 5.0, (21.0, 1.5), 0.3, (4.5, 1.8), 6.0) == "active_lateral"


# --- item 1: a replayed follower -----------------------------------------------------------------

@pytest.mark.parametrize("gap_behind", [5.0, 6.5, 8.0])
def test_a_follower_that_drives_into_a_slower_ego_is_not_the_egos_collision(gap_behind):
    """The logged follower keeps 10 m/s; the simulated ego slows to v_d = 4 m/s. The follower
    drives into it from behind: a not-at-fault contact; it is never followed; no −3.5 m/s²
    braking on the empty road ahead (the run equals the one without the follower)."""
    t = np.arange(0.0, 20.01, 0.5)
    rear_of_ego = -(EGO.length - EGO.rear_axle_to_front)
    fol = car("follower", t, 10.0 * t + rear_of_ego - gap_behind - 2.25, 0.0)
    sc = straight_scene(10.0, [fol])
    res = simulate(sc, SLOW, mpc=QP)
    tr = res.trajectory
    assert res.collisions == []
    assert [c["cls"] for c in res.contacts] == ["active_rear"]
    assert not res.contacts[0]["at_fault"]
    assert "follower" not in set(tr["obstacle_id"])
    # the follower has no influence on the ego: the same run on an empty road
    alone = simulate(straight_scene(10.0, []), SLOW, mpc=QP).trajectory
    np.testing.assert_allclose(tr["u"], alone["u"], atol=1e-9)
    row = metrics_row(sc, "mpc", res)
    assert row["collision"] is False and math.isnan(row["collision_time"])
    assert row["contacts_not_at_fault"] == 1 and row["contact_not_at_fault_class"] == "active_rear"
    assert math.isnan(row["min_pet"])  # nothing was followed


def _truck_and_follower():
    t = np.arange(0.0, 20.01, 0.5)
    truck = car("truck", t, 60.0, 0.0)  # a stopped truck ahead, 54 m from the ego front
    fol = car("follower", t, np.minimum(-8.0 + 6.0 * t, 120.0), 0.0)  # drives on regardless
    return straight_scene(6.0, [truck, fol], duration=20.0)


THETA6 = DrivingParams(N=10, Q=1, R=1, Q_h=2, v_d=6.0, h_d=1.5)  # rest point 0 m behind a stopped car


def test_a_stopped_ego_hit_from_behind_is_not_at_fault():
    sc = _truck_and_follower()
    # rest point d0 − Q v_d / (Q_h h_d) = 1.4 m behind the truck (SPEC §2)
    theta = DrivingParams(N=10, Q=1, R=1, Q_h=5, v_d=6.0, h_d=2.0)
    res = simulate(sc, theta, mpc=MPCConfig(backend="qpoases", gap_cost="one_sided"))
    hits = {c["object"]: c for c in res.contacts}
    assert "truck" not in hits and res.collisions == []
    assert res.trajectory["v"].iloc[-1] < 0.05  # stopped behind the truck
    assert hits["follower"]["cls"] in ("stopped_ego", "active_rear")
    assert not hits["follower"]["at_fault"]


@pytest.mark.parametrize("v_slow", [1.0, 3.0, 4.5])
def test_a_car_that_came_through_from_behind_and_slows_ahead_is_the_egos_collision(v_slow):
    """A replayed follower at 9 m/s drives through the 6 m/s ego (``active_rear``, not at fault),
    comes out ahead and slows to ``v_slow``; the MPC never follows it (SPEC §2) and runs into its
    rear seconds later: the ego's front into a slower car ahead, ``active_front``, at fault, PET 0
    (audit of 2026-12-22: it was ``active_rear`` — the from-behind record was never cleared)."""
    t = np.arange(0.0, 20.01, 0.5)
    xf = np.where(t <= 9.0, -10.0 + 9.0 * t, 71.0 + v_slow * (t - 9.0))
    sc = straight_scene(6.0, [car("overtaker", t, xf, 0.0)])
    theta = DrivingParams(N=10, Q=1, R=1, Q_h=2, v_d=6.0, h_d=1.5)
    res = simulate(sc, theta, mpc=MPCConfig(backend="qpoases", gap_cost="one_sided"))
    classes = [c["cls"] for c in res.contacts]
    assert classes[0] == "active_rear" and not res.contacts[0]["at_fault"]  # coming through
    assert [c["cls"] for c in res.collisions] == ["active_front"]             # hit once it was ahead
    hit = res.collisions[0]
    assert hit["t"] > 9.0 and hit["speed"] > hit["object_speed"]
    row = metrics_row(sc, "mpc", res)
    assert row["collision"] is True and row["min_pet"] == 0.0 and row["contacts_not_at_fault"] == 1
    # sim.follow_overtakers: the MPC follows it once it is wholly ahead, and stops short of it
    follow = simulate(sc, theta, mpc=MPCConfig(backend="qpoases", gap_cost="one_sided"),
                      cfg=SimConfig(follow_overtakers=True))
    assert follow.collisions == [] and [c["cls"] for c in follow.contacts] == ["active_rear"]
    tr = follow.trajectory
    late = tr[tr.t > 9.0]
    assert (late.obstacle_id == "overtaker").all() and late.gap.min() > 0.5


def test_the_two_sided_gap_cost_drives_into_a_far_stopped_truck():
    """SPEC §3, issue item 8: eq. 15 as written pulls the ego towards a far stationary obstacle
    (+3 m/s², 12.5 m/s against v_d = 6) until it cannot stop — a real at-fault collision of the
    paper's formulation, named here; the one-sided variant stops."""
    sc = _truck_and_follower()
    two = simulate(sc, THETA6, mpc=QP)
    assert two.trajectory["v"].max() > 2 * THETA6.v_d
    assert [c["object"] for c in two.collisions] == ["truck"] and two.collisions[0]["cls"] == "stopped_track"
    one = simulate(sc, THETA6, mpc=MPCConfig(backend="qpoases", gap_cost="one_sided"))
    assert one.collisions == [] and one.trajectory["v"].max() <= THETA6.v_d + 0.05


def test_driving_into_a_stopped_car_is_an_at_fault_collision_with_pet_zero():
    t = np.arange(0.0, 20.01, 0.5)
    sc = straight_scene(10.0, [car("parked", t, 60.0, 0.0)])
    res = replay_log(sc)  # the log drives through it at 10 m/s
    assert [c["cls"] for c in res.collisions] == ["stopped_track"]
    row = metrics_row(sc, "real_world", res)
    assert row["collision"] is True and row["collision_object"] == "parked"
    assert row["collision_time"] == pytest.approx((60.0 - 2.25 - EGO.rear_axle_to_front) / 10.0, abs=0.11)
    assert row["min_pet"] == 0.0


# --- item 3 / 4: overruns ------------------------------------------------------------------------

def test_running_a_red_light_is_an_overrun_not_a_collision():
    """Q_h = 0 makes the MPC blind to the line; the row must not contradict itself."""
    sl = StopLine("light", 80.0, "TRAFFIC_LIGHT", bind_start=0.0, bind_end=30.0)
    t = np.arange(0.0, 20.01, 0.5)
    lead = car("lead", t, 90.0 + 5.0 * t, 0.0)
    sc = straight_scene(8.0, [lead], stop_lines=[sl])
    res = simulate(sc, DrivingParams(N=10, Q=1, R=1, Q_h=0.0, v_d=8.0, h_d=1.5), mpc=QP)
    row = metrics_row(sc, "mpc", res)
    assert row["stop_line_overrun"] is True and row["stop_line_overruns"] == 1
    assert row["collision"] is False and math.isnan(row["collision_time"]) and row["collision_object"] == ""
    assert row["min_pet"] > 0  # the car ahead was followed, never reached
    assert (res.trajectory["gap"].dropna() > 0).all()  # no negative gap is ever recorded
    # with the gap term (one-sided: the two-sided one speeds towards the far line) it stops
    ok = simulate(sc, DrivingParams(N=10, Q=1, R=1, Q_h=5.0, v_d=8.0, h_d=2.0),
                  mpc=MPCConfig(backend="qpoases", gap_cost="one_sided"))
    assert metrics_row(sc, "mpc", ok)["stop_line_overrun"] is False


def _line_scene(s_line: float):
    sl = StopLine("sl", s_line, "TRAFFIC_LIGHT", bind_start=0.0, bind_end=100.0)
    return straight_scene(5.0, [], stop_lines=[sl])


@pytest.mark.parametrize("v", [2.0, 3.0, 5.0, 7.0, 10.0, 13.0, 15.0])
def test_overrun_detection_does_not_depend_on_speed_or_grid_phase(v):
    sc = _line_scene(50.0)
    grid = _grid(sc, 0.1)
    tracks = SceneTracks(sc, grid)
    cfg = SimConfig()
    found = 0
    for phase in np.arange(10) / 10:
        front = 50.0 - 10.0 + v * (grid + phase * 0.1)  # reaches the line at some t in the run
        ov = find_overruns(sc, tracks, grid, front, np.full_like(grid, v), cfg)
        found += len(ov)
        (o,) = ov
        assert o["kind"] == "stop_line" and o["t"] == pytest.approx(10.0 / v - phase * 0.1, abs=1e-9)
        # stopping 0.2 m before the line: no false alarm, whatever the phase
        stop = np.minimum(front, 50.0 - 0.2)
        assert find_overruns(sc, tracks, grid, stop, np.full_like(grid, v), cfg) == []
    assert found == 10


def test_a_line_released_before_the_ego_arrives_is_no_overrun():
    sc = straight_scene(5.0, [], stop_lines=[StopLine("sl", 50.0, "TRAFFIC_LIGHT", 0.0, 4.0)])
    grid = _grid(sc, 0.1)
    front = 40.0 + 2.0 * grid  # reaches 50 m at t = 5 s, after the release at 4 s
    assert find_overruns(sc, SceneTracks(sc, grid), grid, front, np.full_like(grid, 2.0), SimConfig()) == []


# --- item 5: yield look-ahead ------------------------------------------------------------------

def test_look_ahead_covers_the_stopping_time():
    assert yield_look_ahead(7.4, 2.0, -3.5, 0.5) == pytest.approx(7.4 / 3.5 + 1.0)
    assert yield_look_ahead(1.0, 2.0, -3.5, 0.5) == 2.0
    for v in np.linspace(0, 20, 41):
        assert yield_look_ahead(v, 2.0, -3.5, 0.5) >= v / 3.5 + 0.5 + 0.5 - 1e-12


def _late_crossing(v: float, lead_time: float):
    """A car crossing from the right at 5 m/s (yaw 90°) that enters the corridor ``lead_time`` s
    after the moment the unbraked ego front (at ``v`` m/s) would reach its near edge."""
    t = np.arange(0.0, 20.01, 0.5)
    s_cross = 60.0  # crossing point centre, m along the path
    t_reach = (s_cross - 0.9 - EGO.rear_axle_to_front) / v
    t_enter = t_reach + lead_time
    y = -(1.5 + 2.25) + 5.0 * (t - t_enter)
    return straight_scene(v, [car("crosser", t, s_cross, y, yaw=math.pi / 2)])


def test_a_late_crossing_car_is_yielded_to(monkeypatch):
    """Issue item 5 over a sweep of speeds and arrival phases: with the look-ahead tied to the
    stopping time there is never a contact or overrun; with the old fixed 2 s it is seen 7–15 m
    ahead at 7.5–10 m/s and the ego cannot stop in several cases."""
    failures_old = 0
    for v in (6.5, 7.5, 8.5, 10.0):
        for lead_time in (-0.4, 0.0, 0.4, 1.0):
            sc = _late_crossing(v, lead_time)
            theta = DrivingParams(N=9, Q=1, R=1.68, Q_h=2.75, v_d=v, h_d=2.6)  # TABLE 2, cell 000
            res = simulate(sc, theta, mpc=QP)
            assert res.contacts == [] and res.overruns == [], (v, lead_time, res.contacts, res.overruns)
            with monkeypatch.context() as m:  # the look-ahead is then max(2 s, −∞) = 2 s
                for mod in (loop, obstacles):
                    m.setattr(mod, "LOOK_AHEAD_MARGIN", -1e9)
                assert obstacles.yield_look_ahead(v, 2.0, -3.5, 0.5) == 2.0
                old = simulate(sc, theta, mpc=QP, cfg=SimConfig(look_ahead=2.0))
            failures_old += bool(old.contacts or old.overruns)
    assert failures_old >= 3


# --- regressions found by the 2026-12-21 audit on hand-built scenes ---------------------------


@pytest.mark.parametrize("y", [2.2, 2.35])
def test_passing_a_car_beside_the_body_gives_no_zero_pet_headway_or_ttc(y):
    """A parked car inside the 1.5 m corridor but clear of the ego's own width (0.35–0.5 m of
    side clearance): the logged drive passes it without contact. It is no obstacle once reached,
    so no gap ≤ 0, and PET, headway and TTC are not 0 (SPEC §7: PET 0 only on an at-fault contact)."""
    t = np.arange(0.0, 20.01, 0.5)
    sc = straight_scene(8.0, [car("parked", t, 80.0, y)])
    res = replay_log(sc)
    row = metrics_row(sc, "real_world", res)
    assert res.contacts == [] and not row["collision"]
    assert not (res.trajectory["gap"] <= 0).any()
    for k in ("min_pet", "min_headway", "min_ttc"):
        assert math.isnan(row[k]) or row[k] > 0, (k, row[k])
    # the MPC ego passing a slower car in the next lane does not brake for it once beside it
    slow = straight_scene(10.0, [car("slow", t, 30.0 + 5.0 * t, y)])
    res = loop.simulate(slow, DrivingParams(N=10, Q=1, R=1, Q_h=1, v_d=10.0, h_d=1.0),
                        mpc=MPCConfig(backend="daqp", gap_cost="one_sided"))
    assert res.contacts == [] and not (res.trajectory["gap"] <= 0).any()


def test_a_car_level_with_the_ego_that_cuts_in_is_followed_and_running_into_it_is_at_fault():
    """The car enters the corridor with its rear 0.2 m behind the ego's front bumper (level with
    it, not a follower: its centre is ahead of the ego's), then brakes to a stop ahead. It is
    followed; the logged ego that drives on into it is at fault."""
    t = np.arange(0.0, 20.01, 0.5)
    ego_front = 8.0 * t + EGO.rear_axle_to_front
    x = np.where(t < 3.3, ego_front - 0.2 + 2.25 + 1.0 * (t - 3.3), np.nan)
    x = np.where(t >= 3.3, np.minimum(ego_front[t >= 3.3][0] + 2.05 + 9.0 * (t - 3.3), 80.0), x)
    y = np.clip(3.5 - 0.8 * t, 0.0, 3.5)
    sc = straight_scene(8.0, [car("cutin", t, x, y)])
    res = replay_log(sc)
    row = metrics_row(sc, "real_world", res)
    assert res.contacts and res.contacts[0]["cls"] == "active_front" and all(c["at_fault"] for c in res.contacts)
    assert row["collision"] and row["min_pet"] == 0.0 and row["contacts_not_at_fault"] == 0
    assert "cutin" in set(res.trajectory["obstacle_id"])


def test_a_contact_the_ego_is_not_at_fault_for_is_not_a_pet_of_zero():
    """The stopped ego; the car ahead rolls back into it (``stopped_ego``, not at fault)."""
    t = np.arange(0.0, 20.01, 0.5)
    lead_rear = EGO.rear_axle_to_front + 3.0
    x = lead_rear + 2.25 - np.clip(t - 5.0, 0.0, 4.0) * 1.0
    sc = straight_scene(0.0, [car("lead", t, x, 0.0)])
    res = replay_log(sc)
    row = metrics_row(sc, "real_world", res)
    assert [c["cls"] for c in res.contacts] == ["stopped_ego"] and not row["collision"]
    assert row["contacts_not_at_fault"] == 1
    assert math.isnan(row["min_pet"]) or row["min_pet"] > 0


def test_an_ego_creeping_into_a_stopped_truck_is_at_fault():
    """Weights whose rest point is behind a stopped truck's rear (d0 − Q·v_d/(Q_h·h_d) < 0, SPEC
    §2): the MPC ego creeps into it below nuPlan's 0.05 m/s — still the ego's contact."""
    t = np.arange(0.0, 20.01, 0.5)
    sc = straight_scene(6.0, [car("truck", t, 50.0, 0.0, length=8.0, width=2.5)])
    res = loop.simulate(sc, DrivingParams(N=10, Q=1, R=1, Q_h=2, v_d=6.0, h_d=1.5),
                        mpc=MPCConfig(backend="daqp", gap_cost="one_sided"))
    if res.contacts:  # a contact below 0.05 m/s: the ego crept in
        assert [c["cls"] for c in res.contacts] == ["stopped_track"] and res.collisions
        row = metrics_row(sc, "mpc", res)
        assert row["collision"] and row["min_pet"] == 0.0
    assert classify(sc, 30.0, 0.04, (60.0, 0.0), 0.0, (8.0, 2.5), 0.0) == "stopped_track"
    assert classify(sc, 30.0, 0.0, (60.0, 0.0), 0.0, (8.0, 2.5), 0.0) == "stopped_ego"
    assert classify(sc, 30.0, 0.04, (60.0, 0.0), 0.0, (8.0, 2.5), 1.0) == "stopped_ego"


def test_the_logged_drive_has_a_progress_of_one():
    t = np.arange(0.0, 19.73, 0.47)  # the 10 Hz grid ends before the last keyframe
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    sc = assemble_scene(token="p", name="p", location="singapore-onenorth", description="p", tags=SceneTags(),
                        timestamps_us=ts, ego_x=7.0 * t, ego_y=np.zeros_like(t), ego_yaw=np.zeros_like(t),
                        tracks=[], images=[None] * len(t), can_speed=(t, np.full_like(t, 7.0)))
    assert metrics_row(sc, "real_world", replay_log(sc))["progress"] == pytest.approx(1.0, abs=1e-9)


def test_a_stop_line_binds_for_a_driver_waiting_inside_a_deep_polygon_and_the_log_never_overruns():
    """Map stop-line polygons are areas (SPEC §1): a driver who waits 3 m inside one stopped *at*
    it; the line binds, and the logged drive (which creeps on below stop_speed until it is
    released) is not an overrun; an MPC that runs it is."""
    from dataclasses import replace

    from vlmmpc.data.scene_build import RawStopLine, SceneBuildParams, stop_line_binding

    t = np.arange(0.0, 20.01, 0.5)
    front_stop = 38.0  # the driver's front bumper while it waits (3 m inside the 5 m polygon)
    x = np.minimum(8.0 * t, front_stop - EGO.rear_axle_to_front)
    x = np.where(t > 12.0, x + 0.1 * (t - 12.0) + 4.0 * np.clip(t - 13.0, 0, None) ** 2, x)
    sc = straight_scene(0.0, [])
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    v = np.gradient(x, t)
    sc = assemble_scene(token="sl", name="sl", location="singapore-onenorth", description="sl", tags=SceneTags(),
                        timestamps_us=ts, ego_x=x, ego_y=np.zeros_like(t), ego_yaw=np.zeros_like(t), tracks=[],
                        images=[None] * len(t), can_speed=(t, v))
    front = sc.ego_s + EGO.rear_axle_to_front
    deep = RawStopLine("line", "TRAFFIC_LIGHT", s=front_stop - 3.0, s_exit=front_stop + 2.0)
    sl = stop_line_binding(deep, sc.t, front, sc.ego_v, SceneBuildParams())
    assert sl.binds and sl.bind_end > 12.0 and sl.overrun_s >= front_stop
    thin = stop_line_binding(RawStopLine("line", "TRAFFIC_LIGHT", s=front_stop - 3.0), sc.t, front, sc.ego_v,
                             SceneBuildParams())
    assert not thin.binds  # the old rule (entry edge + 1.5 m only) missed this red light
    sc = replace(sc, stop_lines=(sl,))
    assert find_overruns(sc, SceneTracks(sc, sc.t), sc.t, front, sc.ego_v, SimConfig()) == []
    assert metrics_row(sc, "real_world", replay_log(sc))["stop_line_overrun"] is False
    theta = DrivingParams(N=12, Q=1, R=1.5, Q_h=2.0, v_d=8.0, h_d=2.0)
    res = loop.simulate(sc, theta, mpc=MPCConfig(backend="daqp"))
    assert metrics_row(sc, "mpc", res)["stop_line_overruns"] == 0
    assert res.trajectory["front_s"][res.trajectory["t"] < sl.bind_end].max() < sl.s  # stopped before the entry


@pytest.mark.parametrize("back", [0.5, 1.0, 2.0])
def test_a_leader_rolling_back_towards_a_stopped_ego_has_a_finite_ttc(back):
    """The leader reverses at ``back`` m/s from 8.95 m ahead of the stopped ego's bumper and stops
    3.95 m ahead: the MPC's prediction clamps its speed at ≥ 0, the TTC must not (it was inf,
    "never closing"). TTC = gap / back while it rolls; no braking helps, so DRAC stays 0."""
    t = np.arange(0.0, 20.01, 0.5)
    lead = car("lead", t, np.maximum(15.0 - back * t, 10.0), 0.0)
    sc = straight_scene(0.0, [lead])
    res = replay_log(sc)
    row = metrics_row(sc, "real_world", res)
    tr = res.trajectory
    rolling = tr["t"] < 5.0 / back - 0.6  # clear of the interpolated stop
    np.testing.assert_allclose(tr.loc[rolling, "lead_v"], -back, atol=1e-9)
    assert (tr["obstacle_v"] >= 0).all()  # what the MPC is given stays clamped
    want = float((tr.loc[rolling, "lead_gap"] / back).min())
    assert math.isfinite(row["min_ttc"]) and 3.9 / back < row["min_ttc"] <= want + 1e-9
    assert row["max_drac"] == 0.0 and not row["collision"]


@pytest.mark.parametrize("with_lead", [False, True])
def test_headway_ttc_and_drac_are_to_the_road_user_ahead_not_to_a_stop_line_run(with_lead):
    """Q_h = 0 runs the red light at 8 m/s. The line is an overrun: it gives no headway, TTC or
    DRAC (they were ≈ 0 s and large at the line). With a car 10 m beyond the line they are the
    car's, as computed here from its rear bumper and the ego's front."""
    sl = StopLine("light", 80.0, "TRAFFIC_LIGHT", bind_start=0.0, bind_end=30.0)
    t = np.arange(0.0, 20.01, 0.5)
    tracks = [car("lead", t, 90.0 + 5.0 * t, 0.0)] if with_lead else []
    sc = straight_scene(8.0, tracks, stop_lines=[sl])
    res = simulate(sc, DrivingParams(N=10, Q=1, R=1, Q_h=0.0, v_d=8.0, h_d=1.5), mpc=QP)
    row = metrics_row(sc, "mpc", res)
    tr = res.trajectory
    assert row["stop_line_overrun"] and not row["collision"]
    assert (tr["obstacle_kind"] == "stop_line").any()  # the MPC was given the line
    if not with_lead:
        assert tr["lead_gap"].isna().all()
        assert all(math.isnan(row[k]) for k in ("min_headway", "min_ttc", "max_drac"))
        return
    gap = 90.0 + 5.0 * tr["t"] - 2.25 - tr["front_s"]
    np.testing.assert_allclose(tr["lead_gap"], gap, atol=1e-6)
    v = tr["v"]
    assert row["min_headway"] == pytest.approx(float((gap / v)[v >= 0.1].min()), rel=1e-9)
    closing = v - 5.0
    assert row["min_ttc"] == pytest.approx(float((gap / closing)[closing > 0].min()), rel=1e-6)
    assert row["max_drac"] == pytest.approx(float((closing**2 / (2 * gap))[closing > 0].max()), rel=1e-6)
    assert row["min_headway"] > 2.0 and row["min_ttc"] > 5.0  # the line at 0 m no longer counts


# --- between the control steps: the object's motion bends at its keyframes, not at the steps ---

def _events(sc, dt: float, agents_moved: bool = False):
    from vlmmpc.sim.contacts import ContactMonitor

    g = _grid(sc, dt)
    tr = SceneTracks(sc, g)
    if agents_moved:  # as a reactive agent does: the object's motion is then the grid's
        for k in range(len(g)):
            tr.set_state(0, k, float(tr.s[0, k]), float(tr.v[0, k]))
    mon = ContactMonitor(sc, tr)
    out = []
    for k, t in enumerate(g.tolist()):
        out += mon.check(k, t, float(sc.ego_s[0]), 0.0)
    return out


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.2, 0.25])
@pytest.mark.parametrize("t_kf", [1.05, 1.13, 1.37])
def test_a_contact_onset_between_steps_follows_the_objects_keyframes(dt, t_kf):
    """A car reverses at 10 m/s towards the stopped ego and stops at a keyframe 0.2 m into its
    front: the overlap begins 0.02 s before that keyframe whatever ``sim.dt``. The onset used to be
    bisected with the car moved linearly between the two control steps around the keyframe, so
    it came 0.03 s (dt 0.1) to 0.1 s (dt 0.25) late — 1.06 / 1.12 / 1.15 s for a keyframe at 1.05 s."""
    x_kf = EGO.rear_axle_to_front - 0.2 + 2.25  # its rear bumper 0.2 m behind the ego's front
    sc = straight_scene(0.0, [car("c", [0.0, t_kf, 3.0], [x_kf + 10.0 * t_kf, x_kf, x_kf], 0.0)], duration=3.0)
    ev = _events(sc, dt)
    assert len(ev) == 1
    assert ev[0].t == pytest.approx(t_kf - 0.02, abs=1e-3)


@pytest.mark.parametrize("dt", [0.1, 0.2])
def test_a_contact_wholly_between_two_steps_at_a_keyframe_is_found(dt):
    """A pedestrian runs at the stopped ego's side, 0.5 m into its box at a keyframe between two
    steps, and back out: at both steps it is clear of the ego, so with its pose interpolated
    linearly between the steps (it used to be) the contact was not seen at all. Its onset is
    where the keyframes put it."""
    xc = EGO.rear_axle_to_front - EGO.length / 2
    lim = EGO.width / 2 + 0.25
    ped = car("p", [0.0, 1.05, 2.1], xc, [lim + 11.0, lim - 0.5, lim + 11.0], 0.0, 0.5, 0.5,
              "human.pedestrian.adult")
    sc = straight_scene(0.0, [ped], duration=3.0)
    ev = _events(sc, dt)
    assert len(ev) == 1 and ev[0].cls == "stopped_ego"
    speed = 11.5 / 1.05
    assert ev[0].t == pytest.approx(1.05 - 0.5 / speed, abs=1e-3)
    assert ev[0].t_end == pytest.approx(1.05 + 0.5 / speed, abs=0.05 / speed + 1e-3)
    # moved by a reactive agent, the object's motion between steps is the grid's: no bend there
    assert _events(sc, dt, agents_moved=True) == []


@pytest.mark.parametrize("dt", [0.1, 0.2, 0.25])
def test_a_track_beginning_or_ending_inside_a_step_is_tested_for_contacts(dt):
    """Where an object's track begins or ends strictly between two control steps, the steps see it
    at one of them only, and it was tested at the steps alone: a pedestrian crossing through the
    stopped ego's front whose annotation ends at 1.27 s, inside the ego, was no contact at all
    unless a step fell between 1.2 and 1.27 s; one whose track begins at 1.03 s inside the ego
    began its contact at the next step (1.1 or 1.25 s). Both are tested over the part of the step
    they are annotated in: the first touches the ego at 1.05 s, the second from 1.03 s."""
    xc = EGO.rear_axle_to_front - EGO.length / 2 + 1.0
    lim = EGO.width / 2 + 0.25  # the pedestrian's centre offset at which the boxes touch
    t_end = np.array([0.0, 1.27])  # 2 m/s towards the path: touches at 1.27 - 0.22 = 1.05 s
    ped = car("p", t_end, xc, lim - 2.0 * (t_end - 1.05), 0.0, 0.5, 0.5, "human.pedestrian.adult")
    ev = _events(straight_scene(0.0, [ped], duration=3.0), dt)
    assert len(ev) == 1 and ev[0].t == pytest.approx(1.05, abs=1e-3)
    assert 1.2 - 1e-9 <= ev[0].t_end <= 1.27 + 1e-9  # the last step (or sub-step) in overlap
    t_begin = np.array([1.03, 3.0])  # annotated from 1.03 s already inside the ego's box
    ped2 = car("q", t_begin, xc, lim - 0.3 - 0.1 * (t_begin - 1.03), 0.0, 0.5, 0.5, "human.pedestrian.adult")
    ev2 = _events(straight_scene(0.0, [ped2], duration=3.0), dt)
    assert len(ev2) == 1 and ev2[0].t == pytest.approx(1.03, abs=1e-6)

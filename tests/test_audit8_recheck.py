"""Re-check of the eighth audit's contact fixes (2e0309e: an object moves between its keyframes
between two control steps; 5446aac: a step where a track begins or ends is tested over its
annotated part, an object's speed one-sided at its track's ends, headway/TTC 0 with a collision).

Hand-built scenes; an independent brute-force reference (boxes every 0.1 ms, the object's pose
interpolated between its own keyframes, alive only inside its track) where onsets are compared.
Each failing test states the defect, the expected value and why.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_audit7_oracle import T as T20  # the seventh audit's hand-built 20 s road
from test_audit7_oracle import _scene as _scene20

import vlmmpc as vm
from vlmmpc.data.scene_build import RawTrack, assemble_scene
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import SceneTracks, _grid
from vlmmpc.sim.contacts import ContactMonitor, boxes_overlap_pairs
from vlmmpc.types import DrivingParams, EgoGeometry, SceneTags

EGO = EgoGeometry()
PED = "human.pedestrian.adult"
LIM = EGO.width / 2 + 0.25  # a 0.5 m pedestrian's centre offset at which it touches the ego's side
XC = EGO.rear_axle_to_front - EGO.length / 2  # the ego's box centre for the rear axle at x = 0


def _scene(v_ego: float, tracks, duration: float = 3.0, name: str = "recheck8"):
    t = np.arange(0.0, duration + 1e-9, 0.5)
    ts = (1_500_000_000_000_000 + np.round(t * 1e6)).astype(np.int64)
    return assemble_scene(token=name, name=name, location="singapore-onenorth", description=name,
                          tags=SceneTags(), timestamps_us=ts, ego_x=v_ego * t, ego_y=np.zeros_like(t),
                          ego_yaw=np.zeros_like(t), tracks=tracks, images=[None] * len(t),
                          can_speed=(t, np.full_like(t, v_ego)), path_ahead=None)


def _obj(token, t, x, y, yaw=0.0, length=4.5, width=1.8, category="vehicle.car") -> RawTrack:
    t = np.asarray(t, dtype=float)
    return RawTrack(token, category, length, width, t, np.asarray(x, float) + 0 * t,
                    np.asarray(y, float) + 0 * t, np.full_like(t, yaw))


def _events(sc, dt: float, v: float = 0.0):
    """The contact monitor over the grid with the ego at constant speed ``v`` from x = 0 (its
    position is then exactly linear between the steps, as the monitor assumes)."""
    g = _grid(sc, dt)
    mon = ContactMonitor(sc, SceneTracks(sc, g))
    out = []
    for k, t in enumerate(g.tolist()):
        out += mon.check(k, t, v * t, v)
    return out


def _brute(sc, v: float = 0.0, res: float = 1e-4):
    """(object, onset, end) of every overlap, boxes every ``res`` s (independent of the grid)."""
    tt = np.arange(0.0, float(sc.t[-1]) + 1e-12, res)
    g = sc.ego
    sc_ = v * tt + g.rear_axle_to_front - g.length / 2
    xy = sc.path.point_at(sc_)
    ego = (xy[:, 0], xy[:, 1], sc.path.heading_at(sc_), np.full_like(tt, g.length), np.full_like(tt, g.width))
    out = []
    for o in sc.obstacles:
        if not (o.is_vehicle or o.is_pedestrian):
            continue
        alive = (tt >= o.t[0] - 1e-12) & (tt <= o.t[-1] + 1e-12)
        x, y, yr, s = (np.interp(tt, o.t, a) for a in (o.x, o.y, np.unwrap(o.yaw_rel), o.s))
        ov = boxes_overlap_pairs(ego, (x, y, yr + sc.path.heading_at(s), np.full_like(tt, o.length),
                                       np.full_like(tt, o.width))) & alive
        d = np.diff(np.r_[0, ov.astype(int), 0])
        out += [(o.instance_token, tt[a], tt[b]) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1)]
    return sorted(out, key=lambda e: e[1])


HIT = DrivingParams(N=10, Q=1.0, R=1.0, Q_h=0.0, v_d=10.0, h_d=1.5)  # holds 10 m/s, ignores the gap


# --- findings (fail on the current code) ---------------------------------------------------------

@pytest.mark.parametrize("dt", [0.05, 0.1, 0.2, 0.25])
def test_with_idm_agents_a_contact_just_before_a_lane_cars_annotation_ends_is_counted(dt):
    """5446aac's own case with ``sim.agents: idm``: a 5 m/s car in the lane whose annotation ends at
    4.95 s; an MPC holding 10 m/s (Q_h = 0) runs into it from 4.92 s (0.15 m deep at 4.95 s). The
    car is an IDM agent (a lane vehicle; with nothing ahead of it it tracks its log exactly, so its
    pose is the log's). ``SceneTracks.breaks`` returns nothing for a moved object in a step where
    its track ends, so that part of the step is never tested: collision at sim.dt 0.05 (a step on
    4.95 s) but none at 0.1 / 0.2 / 0.25, where ``min_pet`` reads a near miss of 0.01 / 0.06 /
    0.085 s — exactly the grid-dependent count 5446aac fixed for replayed traffic.
    Expected: collision True, collision_time 4.92 s, min_pet 0, at every dt (as with
    ``agents: replay``)."""
    tc = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 4.95])
    sc = _scene20(10.0 * T20, [_obj("lead", tc, 30.65 + 5.0 * tc, 0.0)], name="recheck8")
    res = vm.simulate(sc, theta=HIT, mpc={"backend": "daqp"}, sim={"dt": dt, "agents": "idm"})
    row = metrics_row(sc, "mpc", res)
    assert row["collision"], (row["min_pet"], res.contacts)
    assert row["collision_time"] == pytest.approx(4.92, abs=5e-3)
    assert row["min_pet"] == 0.0


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.2, 0.25])
def test_with_idm_agents_a_contact_where_a_lane_cars_annotation_begins_is_counted(dt):
    """A car annotated from 2.03 s already 0.3 m into the ego's front (it comes out of occlusion)
    and pulling away at 20 m/s: overlap 2.03-2.055 s. With ``agents: replay`` vlmmpc finds it at
    every dt (onset 2.03 s, active_front). With ``agents: idm`` the car is an agent placed at its
    log from its first step; the part of the step before that step is not tested for a moved
    object (``SceneTracks.breaks``: empty), so the contact is lost at 0.1 / 0.2 / 0.25 (at 0.05 it
    is found at the step, 2.05 s, not 2.03). Expected: one at-fault contact at 2.03 s."""
    tb = np.array([2.03, 2.5, 3.0, 3.5, 4.0, 6.0])
    x0 = 10 * 2.03 + EGO.rear_axle_to_front + 2.25 - 0.3
    sc = _scene20(10.0 * T20, [_obj("cut", tb, x0 + 20.0 * (tb - 2.03), 0.0)], name="recheck8")
    res = vm.simulate(sc, theta=HIT, mpc={"backend": "daqp"}, sim={"dt": dt, "agents": "idm"})
    row = metrics_row(sc, "mpc", res)
    assert row["collision"], res.contacts
    assert row["collision_time"] == pytest.approx(2.03, abs=1e-3)


@pytest.mark.parametrize("dt", [0.1, 0.2, 0.25])
@pytest.mark.parametrize("times", [(1.03, 1.08), (1.02, 1.07, 1.12, 1.17)])
def test_a_short_tracks_speed_is_its_own_not_a_fraction_of_it(dt, times):
    """A pedestrian walking at 0.3 m/s into the side of the ego (3 m/s), annotated for 0.05 s (two
    keyframes inside one control step) or 0.15 s (four at 20 Hz). 5446aac tests such a track over
    its annotated part and finds the contact (onset right), but its speed is
    ``np.gradient`` of the grid positions, which ``np.interp`` holds beyond the track: the
    one-sided fix applies only to tracks seen at >= 2 grid steps, so a track seen at 0 or 1 step
    reads (x_end − x_0) / (2 dt): 0.075 / 0.037 / 0.030 m/s for the 0.05 s track at dt 0.1 / 0.2 /
    0.25 (0.225 / 0.112 / 0.09 for the 0.15 s one). Below 0.05 m/s the contact becomes
    ``stopped_track`` — an at-fault collision — instead of ``active_lateral`` (not at fault) at
    dt 0.1: the fault moves with sim.dt. Expected: object_speed 0.3 m/s (the track's own, as the
    oracle's np.gradient over the keyframes gives), class active_lateral, not at fault."""
    t = np.asarray(times)
    ped = _obj("p", t, XC + 3.1, LIM + 0.005 - 0.3 * (t - t[0]), 0.0, 0.5, 0.5, PED)
    sc = _scene(3.0, [ped])
    ev = _events(sc, dt, v=3.0)
    assert len(ev) == 1
    assert ev[0].object_speed == pytest.approx(0.3, rel=0.05), ev[0]
    assert ev[0].cls == "active_lateral" and not ev[0].at_fault


# --- property checks of the new code (pass) --------------------------------------------------------

@pytest.mark.parametrize("dt", [0.1, 0.2, 0.25])
@pytest.mark.parametrize("t_in", [1.10, 1.15])
def test_several_keyframes_inside_one_step_are_all_followed(dt, t_in):
    """A 20 Hz pedestrian beside the stopped ego steps 0.3 m into its side at one keyframe only
    (up to 4 keyframes inside one control step): one stopped_ego contact, onset where the
    keyframes put it (brute force)."""
    tb = np.round(np.arange(0.0, 3.0001, 0.05), 6)
    y = np.where(np.isclose(tb, t_in), LIM - 0.3, LIM + 0.3)
    sc = _scene(0.0, [_obj("b", tb, XC, y, 0.0, 0.5, 0.5, PED)])
    (ref,) = _brute(sc)
    ev = _events(sc, dt)
    assert len(ev) == 1 and ev[0].cls == "stopped_ego"
    assert ev[0].t == pytest.approx(ref[1], abs=2e-4)


@pytest.mark.parametrize("t_end", [1.2, 1.2 + 5e-10, 1.2 - 5e-10, 1.2 + 2e-9, 1.2 - 2e-9, 1.2 + 1e-6, 1.2 - 1e-6])
@pytest.mark.parametrize("dt", [0.1, 0.2])
def test_a_track_ending_on_or_next_to_a_grid_step_is_one_contact(dt, t_end):
    """A pedestrian walking into the stopped ego's front area whose track ends on a grid step, or
    within 1e-9 / 1e-6 s of it, inside the ego: one contact from 1.1 s, no crash."""
    t = np.array([0.0, t_end])
    sc = _scene(0.0, [_obj("c", t, XC + 1.0, LIM - 2.0 * (t - 1.1), 0.0, 0.5, 0.5, PED)])
    ev = _events(sc, dt)
    assert len(ev) == 1 and ev[0].t == pytest.approx(1.1, abs=1e-3)


@pytest.mark.parametrize("dt", [0.1, 0.2, 0.25])
@pytest.mark.parametrize("tk", [1.05, 1.13, 1.27])
def test_a_crossing_pedestrian_in_and_out_between_steps_of_a_moving_ego(dt, tk):
    """A pedestrian running across ahead of the ego (8 m/s), into its front area at a keyframe and
    out again: onset as the brute force (the ego is exactly linear here)."""
    ped = _obj("e", [0.0, tk, 2 * tk], XC + 8.0 * tk + 1.0, [LIM + 11.0, LIM - 0.5, LIM + 11.0], 0.0, 0.5, 0.5, PED)
    sc = _scene(8.0, [ped])
    (ref,) = _brute(sc, v=8.0)
    ev = _events(sc, dt, v=8.0)
    assert len(ev) == 1 and ev[0].t == pytest.approx(ref[1], abs=2e-4)


@pytest.mark.parametrize("category", ["movable_object.barrier", "static_object.bicycle_rack", "animal"])
def test_objects_that_are_no_road_users_are_never_contacts(category):
    """Tracks of kind 'other' that begin, bend and end inside steps, through the ego's box."""
    obj = _obj("g", [1.03, 1.08, 1.5, 1.73], XC + 1.0, [LIM - 0.3, LIM - 0.5, LIM - 0.5, LIM - 0.3], 0.0, 0.5,
               0.5, category)
    assert _events(_scene(0.0, [obj]), 0.2) == []
    assert _events(_scene(2.0, [obj]), 0.1, v=2.0) == []

"""Reactive IDM agents (``sim.agents: idm``) move objects with ``SceneTracks.set_state``: the
global ``speed`` the contact classifier reads (its stopped test, ``object_speed``) must follow
the agent's own speed, not stay at the log's (audit: a stopped agent was classified as moving)."""

from __future__ import annotations

import numpy as np
from test_contacts import EGO, car, straight_scene

from vlmmpc.sim import SimConfig, _grid
from vlmmpc.sim.agents import IDMAgents
from vlmmpc.sim.contacts import STOPPED_SPEED, ContactMonitor
from vlmmpc.sim.obstacles import SceneTracks


def _lead_scene():
    t = np.arange(0.0, 20.01, 0.5)
    return straight_scene(8.0, [car("c", t, 30 + 8 * t, 0.0)])


def test_set_state_sets_the_speed_to_the_agents_own():
    sc = _lead_scene()
    tr = SceneTracks(sc, _grid(sc, 0.1))
    assert abs(tr.speed[0, 50] - 8.0) < 1e-6
    tr.set_state(0, 50, float(tr.s[0, 49]), 0.0)  # brought to a stop
    assert tr.v[0, 50] == 0.0 and tr.speed[0, 50] == 0.0
    tr.set_state(0, 51, float(tr.s[0, 49]) + 0.3, 3.0)
    assert tr.speed[0, 51] == 3.0
    assert abs(tr.speed[0, 52] - 8.0) < 1e-6  # other steps keep the log's


def test_a_contact_with_an_agent_stopped_by_set_state_is_stopped_track():
    sc = _lead_scene()
    tr = SceneTracks(sc, _grid(sc, 0.1))
    k, s_ego, v_ego = 50, 10.0, 8.0
    # the agent stopped with its rear bumper 0.5 m behind the ego's front bumper
    s_obj = s_ego + EGO.rear_axle_to_front + 0.5 * tr.length[0] - 0.5
    tr.set_state(0, k, s_obj, 0.0)
    ev = ContactMonitor(sc, tr).check(k, float(tr.t[k]), s_ego, v_ego)
    assert len(ev) == 1
    assert ev[0].object_speed == 0.0 and ev[0].cls == "stopped_track", ev[0]
    # the same overlap with the agent moving at its logged speed is the ego's front contact
    tr2 = SceneTracks(sc, _grid(sc, 0.1))
    tr2.set_state(0, k, s_obj, 4.0)
    ev2 = ContactMonitor(sc, tr2).check(k, float(tr2.t[k]), s_ego, v_ego)
    assert ev2[0].object_speed == 4.0 and ev2[0].cls == "active_front", ev2[0]


def test_idm_agents_keep_speed_equal_to_their_v():
    # a fast ego closing on a slow leader that brakes in its log: the IDM agent's speed differs
    # from the log, and tracks.speed must follow it at every step it drove
    t = np.arange(0.0, 20.01, 0.5)
    v_lead = np.clip(8.0 - 0.8 * t, 0.0, None)
    x = 40.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v_lead[1:] + v_lead[:-1]) * 0.5)])
    sc = straight_scene(8.0, [car("lead", t, x, 0.0)])
    grid = _grid(sc, 0.1)
    tr = SceneTracks(sc, grid)
    cfg = SimConfig(agents="idm")
    agents = IDMAgents(sc, tr, cfg.idm, corridor_half_width=cfg.corridor_half_width,
                       crossing_angle_deg=cfg.crossing_angle_deg)
    assert list(agents.idx) == [0]
    for k in range(len(grid) - 1):
        agents.step(k, ego_front=float(8.0 * grid[k] + EGO.rear_axle_to_front), ego_v=8.0, dt=0.1)
    driven = tr.seen[0, 1:]
    np.testing.assert_array_equal(tr.speed[0, 1:][driven], np.abs(tr.v[0, 1:][driven]))
    assert (tr.speed[0, 1:][driven] < STOPPED_SPEED).any()  # it did come to a stop


"""Reactive IDM agents (``sim.agents: idm``): the follower that a log replay drives into the
ego brakes instead; on a free road agents reproduce their log; ``replay`` is unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from test_contacts import EGO, QP, car, straight_scene
from vlmmpc.sim import SimConfig, simulate
from vlmmpc.sim.agents import lane_vehicles
from vlmmpc.sim.obstacles import SceneTracks
from vlmmpc.sim import _grid
from vlmmpc.types import DrivingParams

IDM = SimConfig(agents="idm")


@pytest.mark.parametrize("gap_behind", [5.0, 6.5, 8.0])
@pytest.mark.parametrize("v_d", [2.0, 4.0, 7.0])
def test_a_follower_never_hits_a_slower_ego_under_idm(gap_behind, v_d):
    t = np.arange(0.0, 20.01, 0.5)
    rear_of_ego = -(EGO.length - EGO.rear_axle_to_front)
    fol = car("follower", t, 10.0 * t + rear_of_ego - gap_behind - 2.25, 0.0)
    sc = straight_scene(10.0, [fol])
    theta = DrivingParams(N=10, Q=1.0, R=1.0, Q_h=1.0, v_d=v_d, h_d=1.5)
    replay = simulate(sc, theta, mpc=QP)
    assert [c["cls"] for c in replay.contacts] == ["active_rear"]  # the log replay drives into it
    res = simulate(sc, theta, mpc=QP, cfg=IDM)
    assert res.contacts == [], res.contacts
    fs = res.agents["follower"]["s"]
    ego_rear = res.trajectory["front_s"].to_numpy() - EGO.length
    assert np.all(ego_rear - (fs + 2.25) > 0.5)  # keeps a gap to the ego's rear bumper
    # the ego itself drives exactly as with replayed traffic (nothing ahead changed)
    np.testing.assert_allclose(res.trajectory["u"], replay.trajectory["u"], atol=1e-9)


def test_free_road_agents_reproduce_their_logged_speed():
    """A leader far ahead of a slow ego, accelerating and braking in its log."""
    t = np.arange(0.0, 20.01, 0.5)
    v_lead = 8.0 + 3.0 * np.sin(t / 3.0)
    x = 80.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v_lead[1:] + v_lead[:-1]) * 0.5)])
    sc = straight_scene(5.0, [car("lead", t, x, 0.0)])
    res = simulate(sc, DrivingParams(N=10, Q=1.0, R=1.0, Q_h=1.0, v_d=3.0, h_d=1.5), mpc=QP, cfg=IDM)
    sim_v = res.agents["lead"]["v"]
    tracks = SceneTracks(sc, _grid(sc, 0.1))
    assert np.max(np.abs(sim_v - tracks.v[0])) < 0.3
    assert np.max(np.abs(res.agents["lead"]["s"] - tracks.s[0])) < 0.5


def test_agents_are_lane_vehicles_only():
    t = np.arange(0.0, 20.01, 0.5)
    sc = straight_scene(5.0, [car("lane", t, 50.0 + 5 * t, 0.3), car("adjacent", t, 40.0 + 6 * t, 3.8),
                              car("crossing", t, 70.0, -20 + 3 * t, yaw=np.pi / 2),
                              car("ped", t, 30.0, 0.0, length=0.6, width=0.6, category="human.pedestrian.adult")])
    tracks = SceneTracks(sc, _grid(sc, 0.1))
    assert [tracks.ids[i] for i in lane_vehicles(tracks, 1.5, 45.0)] == ["lane"]


def _same(a, b) -> bool:
    drop = ["solve_time_ms"]  # wall-clock
    return a.trajectory.drop(columns=drop).equals(b.trajectory.drop(columns=drop))


def test_replay_mode_is_unchanged_and_idm_is_deterministic():
    t = np.arange(0.0, 20.01, 0.5)
    sc = straight_scene(9.0, [car("lead", t, 40.0 + 7.0 * t, 0.0),
                              car("follower", t, 9.0 * t - 12.0, 0.0)])
    theta = DrivingParams(N=10, Q=1.0, R=1.0, Q_h=2.0, v_d=9.0, h_d=2.0)
    a = simulate(sc, theta, mpc=QP)
    b = simulate(sc, theta, mpc=QP, cfg=SimConfig(agents="replay"))
    assert a.agents == {} and _same(a, b)
    c1 = simulate(sc, theta, mpc=QP, cfg=IDM)
    c2 = simulate(sc, theta, mpc=QP, cfg=IDM)
    assert _same(c1, c2) and c1.contacts == [] and a.contacts  # the follower reacts
    np.testing.assert_array_equal(c1.agents["follower"]["s"], c2.agents["follower"]["s"])
    # the scene's own tracks are never written to (runs of the same scene stay independent)
    assert _same(simulate(sc, theta, mpc=QP), a)


def test_vlmmpc_run_with_idm_agents_says_so(small_synth, tmp_path):
    """The config switch reaches the simulator and the report states which mode ran."""
    import json

    from typer.testing import CliRunner

    from vlmmpc.cli import app

    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(out),
                                   "--set", f"scenes.dataroot={small_synth}", "--set", "mpc.backend=qpoases",
                                   "--set", "sim.agents=idm"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "manifest.json").read_text())["config"]["sim"]["agents"] == "idm"
    assert "reactive IDM agents" in (out / "report.md").read_text()
    bad = CliRunner().invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(tmp_path / "b"),
                                   "--set", f"scenes.dataroot={small_synth}", "--set", "sim.agents=reactive"])
    assert bad.exit_code == 2 and "sim.agents" in bad.output

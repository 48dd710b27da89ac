"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). A binding stop line stops being an obstacle as soon as the front bumper is past its *entry* edge
(sim/obstacles.py select_obstacle_tuples: `sl.binding_at(t) and sl.s > front`), although the
overrun is judged at `overrun_s` (the exit edge of a deep polygon). With weights whose rest point is
past the line (SPEC §2: d0 − Q·v_d/(Q_h·h_d) < 0; here −0.67 m) the MPC creeps over the entry edge
at ≈ 0.06 m/s and then, the line gone, accelerates through the red light to v_d: an overrun of a
line it had stopped at (inside the polygon, 4.3 m before its exit edge)."""
import pytest
from test_contacts import straight_scene, SLOW
from vlmmpc.control.mpc import MPCConfig
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import simulate
from vlmmpc.types import DrivingParams, StopLine


@pytest.mark.parametrize("theta", [SLOW, DrivingParams(N=10, Q=1, R=1, Q_h=1.0, v_d=6.0, h_d=1.5)])  # rest -0.67 / -2 m
@pytest.mark.parametrize("gap_cost", ["two_sided", "one_sided"])
def test_a_red_light_stays_an_obstacle_until_its_overrun_edge(gap_cost, theta):
    sl = StopLine("light", 40.0, "TRAFFIC_LIGHT", bind_start=0.0, bind_end=100.0, s_overrun=45.0)
    sc = straight_scene(6.0, [], stop_lines=[sl])
    res = simulate(sc, theta, mpc=MPCConfig(backend="qpoases", gap_cost=gap_cost))
    tr = res.trajectory
    assert tr.front_s.max() > 40.0  # it does creep over the entry edge (the cost's rest point)
    row = metrics_row(sc, "mpc", res)
    assert row["stop_line_overrun"] is False, res.overruns
    assert tr.front_s.iloc[-1] < 45.0 and tr.v.iloc[-1] < 0.1  # still waiting at the red light

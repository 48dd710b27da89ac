"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). The ego starts at rest touching a stopped car (gap 0, boxes not overlapping) and then drives
into it: the contact is classified once, at its first step, when the ego speed is still below
CREEP_SPEED (6e-4 m/s) -> 'stopped_ego', not at fault, although the ego then pushes on into the
stopped car (the same weights from a 5 cm gap give an at-fault 'stopped_track')."""
import numpy as np
import pytest
from test_contacts import straight_scene, car, EGO, QP
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import simulate
from vlmmpc.types import DrivingParams

THETA = DrivingParams(N=10, Q=1, R=1, Q_h=1.0, v_d=4.0, h_d=1.5)  # rest point 2 - 4/1.5 = -0.67 m (SPEC §2)


@pytest.mark.parametrize("gap", [0.0, 0.05])
def test_ego_pushing_into_a_stopped_car_from_a_touching_start_is_at_fault(gap):
    t = np.arange(0.0, 20.01, 0.5)
    rear = EGO.rear_axle_to_front + gap
    sc = straight_scene(0.0, [car("lead", t, rear + 2.25, 0.0)])
    res = simulate(sc, THETA, mpc=QP)
    tr = res.trajectory
    penetration = float(tr.front_s.max() - rear)
    assert penetration > 0.05  # the ego drove into the stopped car by its own propulsion
    row = metrics_row(sc, "mpc", res)
    assert row["collision"] is True, (penetration, res.contacts)
    assert row["collision_class"] == "stopped_track"

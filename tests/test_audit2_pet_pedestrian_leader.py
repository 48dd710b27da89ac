"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). PET of a road user followed along the lane: a pedestrian walking ahead in the lane at 1.4 m/s,
the logged ego following at 1.4 m/s with a 2 m bumper gap. Headway and TTC count it (SPEC: to
road users), an at-fault contact with it gives PET 0 (SPEC §7), but PET itself is NaN ("no
car-following") because sim/loop.py _leader_segments keeps only kind == "vehicle". The same
geometry with a bicycle (vehicle.bicycle) gives gap/v = 1.4286 s."""
import numpy as np
import pytest
from test_contacts import straight_scene, car, EGO
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import replay_log


@pytest.mark.parametrize("cat,L,W", [("human.pedestrian.adult", 0.7, 0.7), ("vehicle.bicycle", 1.8, 0.6)])
def test_pet_to_a_road_user_walking_along_the_lane(cat, L, W):
    t = np.arange(0.0, 20.01, 0.5)
    v, gap = 1.4, 2.0
    sc = straight_scene(v, [car("lead", t, EGO.rear_axle_to_front + gap + L / 2 + v * t, 0.0,
                                length=L, width=W, category=cat)])
    row = metrics_row(sc, "real_world", replay_log(sc))
    assert row["min_headway"] == pytest.approx(gap / v, rel=1e-6)
    assert row["min_pet"] == pytest.approx(gap / v, rel=1e-3)

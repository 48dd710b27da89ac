"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). TTC of two *stationary* road users (the ego stopped behind a stopped car) must be inf (never
closing). The leader's fitted speed is ~ -1e-15 m/s (local_poly_derivatives of a constant s), so
metrics.ttc sees a closing speed > 0 and returns gap/1e-15: 4.3 s for a touching pair (gap ~6e-15 m,
no contact), ~1e14 s at 0.05–0.5 m. A closing-speed tolerance is missing."""
import math
import numpy as np
import pytest
from test_contacts import straight_scene, car, EGO
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import replay_log


@pytest.mark.parametrize("gap", [0.0, 0.05, 0.5])
def test_stationary_pair_never_closes(gap):
    t = np.arange(0.0, 20.01, 0.5)
    sc = straight_scene(0.0, [car("lead", t, EGO.rear_axle_to_front + gap + 2.25, 0.0)])
    res = replay_log(sc)
    assert res.contacts == []
    row = metrics_row(sc, "real_world", res)
    assert row["min_ttc"] == math.inf, row["min_ttc"]

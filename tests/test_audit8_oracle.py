"""Eighth audit (oracle): safety numbers recomputed by an independent oracle (own path
interpolation, exact ZOH ego between the steps, shapely boxes every 1 ms) on new seeds (3, 17,
47, 83), other ``sim.dt``, ego geometries, MPC bounds and aggressive θ; hand-built scenes here.

Each test states the defect, the expected value and why (SPEC §2, §7; docs/metrics.md).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_audit7_oracle import (  # the hand-built straight road of the seventh audit's oracle
    _car,
    _scene,
)

from vlmmpc.experiment import metrics_row
from vlmmpc.sim import SimConfig, replay_log

T = np.arange(0.0, 20.0 + 1e-9, 0.5)


# --- a contact in the last moments of an object's annotation --------------------------------

#: a 5 m/s car whose annotation ends at 4.95 s (nuScenes tracks end anywhere: the object leaves
#: the annotated range of the *logged* ego, which the simulated ego may be far ahead of)
_TC = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 4.95])


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.2])
def test_contact_just_before_an_annotation_ends_is_counted_at_any_dt(dt):
    """The logged ego at 10 m/s (front bumper at 10 t + 3.8 m) closes on a 5 m/s car in its lane
    (rear bumper at 28.4 + 5 t m) whose annotation ends at 4.95 s: the boxes overlap from
    t = (28.4 − 3.8)/5 = 4.92 s to 4.95 s (0.15 m deep) — a rear-end collision, active_front,
    at fault (oracle: onset 4.9200 s). ``vlmmpc`` tests contacts at the steps and between two
    steps only where the object is ``seen`` at both (``ContactMonitor._between``: ``both =
    seen[:, 1:] & seen[:, :-1]``), so with the last step inside the annotation at 4.9 s and the
    next at 5.0 s (past its end) the contact is never tested: at ``sim.dt`` 0.1 and 0.2
    ``collision`` is False and ``min_pet`` a "near miss" of 0.01 / 0.06 s, at 0.05 (a step on
    4.95) it is a collision at 4.92 s — the count moves with the grid (SPEC §2/§7; docs: contacts
    are tested between the steps "so none is missed at a coarse sim.dt"). Seen in a closed loop:
    seed-47 scene-0001 (``vlmmpc synth --seed 47``), an aggressive one-sided MPC at ``sim.dt``
    0.2 runs into the car ahead at 15.513 s (overlap growing to 5 m² by 15.57 s, when its
    annotation ends at 15.567 s) — metrics.csv: collision False, min_pet 0.027 s.
    Expected: collision True, collision_time 4.92 s, min_pet 0 for every dt."""
    sc = _scene(10.0 * T, [_car("lead", _TC, 30.65 + 5.0 * _TC, 0.0)])
    res = replay_log(sc, SimConfig(dt=dt))
    row = metrics_row(sc, "real_world", res)
    assert row["collision"], (row["collision"], row["min_pet"], res.contacts)
    assert row["collision_time"] == pytest.approx(4.92, abs=5e-3)
    assert row["min_pet"] == 0.0


def test_object_speed_at_the_end_of_an_annotation_is_not_halved():
    """The same 5 m/s car; at ``sim.dt`` 0.05 the contact (onset 4.92 s, the step at 4.95 s — the
    car's last annotation) is found, but its ``object_speed`` (results JSON, and the speed the
    classifier's stopped test reads) is 2.5 m/s: ``SceneTracks.speed`` is ``np.gradient`` of the
    positions interpolated on the grid, and ``np.interp`` holds the last position past the
    track's end, so the central difference at the last seen step averages 5 m/s with 0 m/s.
    Expected 5.0 m/s (the track's own speed; the contact's ego speed, 10 m/s, is right)."""
    sc = _scene(10.0 * T, [_car("lead", _TC, 30.65 + 5.0 * _TC, 0.0)])
    res = replay_log(sc, SimConfig(dt=0.05))
    assert len(res.contacts) == 1
    assert res.contacts[0]["object_speed"] == pytest.approx(5.0, abs=0.1), res.contacts[0]

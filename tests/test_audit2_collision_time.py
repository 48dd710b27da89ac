"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). collision_time / collision_speed are those of the first 10 Hz step with an overlap, not of the
contact instant (overruns are interpolated, contacts are not). The logged ego brakes at 2.5 m/s²
from 12 m/s into a parked car: up to 0.083 s late and 0.21 m/s low, depending on where the grid falls."""
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator
from test_contacts import car, EGO
from vlmmpc.data.scene_build import assemble_scene
from vlmmpc.experiment import metrics_row
from vlmmpc.sim import replay_log
from vlmmpc.types import SceneTags


@pytest.mark.parametrize("xc", [40.0, 40.33, 40.66, 41.0])
def test_collision_time_and_speed_are_the_contact_instants(xc):
    t = np.arange(0.0, 20.01, 0.5)
    v_can = np.clip(12.0 - 2.5 * np.clip(t - 2.0, 0, None), 0, None)
    x = np.r_[0, np.cumsum(0.5 * (v_can[1:] + v_can[:-1]) * 0.5)]
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    sc = assemble_scene(token="b", name="b", location="singapore-onenorth", description="b", tags=SceneTags(),
                        timestamps_us=ts, ego_x=x, ego_y=np.zeros_like(t), ego_yaw=np.zeros_like(t),
                        tracks=[car("parked", t, xc, 0.0)], images=[None] * len(t), can_speed=(t, v_can))
    row = metrics_row(sc, "real_world", replay_log(sc))
    tt = np.linspace(0, 20, 200001)
    i = int(np.argmax(PchipInterpolator(sc.t, sc.ego_s)(tt) + EGO.rear_axle_to_front > xc - 2.25))
    assert row["collision_time"] == pytest.approx(tt[i], abs=0.01)
    assert row["collision_speed"] == pytest.approx(np.interp(tt[i], sc.t, sc.ego_v), abs=0.03)

"""Regression test (second audit of 2026-12-21; the behaviour described was the bug, now fixed). RMS^a of the logged drive. metrics_row overrides rms_acc with rms_acc_logged(scene.t, scene.ego_v),
which fits ego_v again with a 2.5 s quadratic; max_abs_acc, rms_jerk and comfortable of the same row
come from scene.ego_a (the trajectory's `a`). Without CAN, ego_v is already the derivative of a 2.5 s
quadratic fit of s, so rms_acc is smoothed twice. Speed 8 + 2 sin(2πt/6) m/s (true RMS^a 1.467):
rms_acc = 1.080 while the row's own acceleration trace has RMS 1.281 (CAN: 1.289 vs 1.361)."""
import numpy as np
import pytest
from vlmmpc.data.scene_build import assemble_scene
from vlmmpc.experiment import metrics_row
from vlmmpc.metrics import rms
from vlmmpc.sim import replay_log
from vlmmpc.types import SceneTags


@pytest.mark.parametrize("can", [False, True])
def test_logged_rms_acc_uses_the_rows_own_acceleration(can):
    t = np.arange(0.0, 20.01, 0.5)
    w = 2 * np.pi / 6.0
    x = 8 * t - 2 / w * np.cos(w * t) + 2 / w
    v = 8 + 2 * np.sin(w * t)
    ts = (1_500_000_000_000_000 + t * 1e6).astype(np.int64)
    sc = assemble_scene(token="s", name="s", location="singapore-onenorth", description="s", tags=SceneTags(),
                        timestamps_us=ts, ego_x=x, ego_y=np.zeros_like(t), ego_yaw=np.zeros_like(t), tracks=[],
                        images=[None] * len(t), can_speed=(t, v) if can else None)
    res = replay_log(sc)
    row = metrics_row(sc, "real_world", res)
    assert row["rms_acc"] == pytest.approx(rms(res.trajectory["a"]), rel=0.02)

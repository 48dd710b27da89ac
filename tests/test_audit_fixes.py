"""Regressions of the 2026-12-21 audit outside the closed loop: TABLE 6 without a model name,
and the scene cache noticing camera frames added after it was built."""

from __future__ import annotations

import io

import pandas as pd


def test_calls_logged_without_a_model_name_stay_in_table_6():
    from vlmmpc.report import completion_table

    csv = ("controller,model,backend,scene_name,valid,valid_first,latency,cached,clamped,skipped\n"
           "vlm_mpc,,openai,a,True,True,1.0,False,,\n"
           "vlm_mpc,,openai,a,True,False,2.0,False,,\n"
           "vlm_mpc,,openai,b,False,False,3.0,False,,\n")
    calls = pd.read_csv(io.StringIO(csv))  # "" reads back as NaN, which groupby used to drop
    assert calls["model"].isna().all()
    t = completion_table(calls, ["vlm_mpc"])
    assert list(t.index) == ["vlm_mpc"] and int(t.loc["vlm_mpc", "calls"]) == 3
    assert t.loc["vlm_mpc", "model"] == "openai:"
    assert abs(t.loc["vlm_mpc", "valid first attempt (%)"] - 100 / 3) < 1e-9


def test_the_scene_cache_key_sees_camera_frames_added_later(tmp_path):
    import os
    import time

    from vlmmpc.data.cache import dataset_key

    root = tmp_path / "ds"
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "v1.0-mini" / "scene.json").write_text("[]")
    cam = root / "samples" / "CAM_FRONT"
    cam.mkdir(parents=True)
    before = dataset_key(root, "v1.0-mini", {})
    assert dataset_key(root, "v1.0-mini", {}) == before
    time.sleep(0.01)
    (cam / "frame.jpg").write_bytes(b"\xff\xd8")
    os.utime(cam, ns=(time.time_ns(), time.time_ns() + 10_000_000))  # coarse-mtime file systems
    assert dataset_key(root, "v1.0-mini", {}) != before

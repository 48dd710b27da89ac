"""Sixth audit (2026-12-25): nuScenes-format datasets that differ from the 2 Hz / 20 s synthetic set
the way real and converted exports do (other keyframe rates, timestamp units, box sizes re-fitted
in every sample, ...). Each dataset is written here by a small writer of its own (the 13 tables,
an empty map expansion) and loaded through the real devkit; the expected numbers are computed from
the motion it was written from.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from vlmmpc.data.nuscenes import load_scenes

X0, Y0 = 400.0, 1000.0
T0_US = 1532402927647951
MAP_TOKEN = "53992ee3023e5494b90c316c183be829"  # singapore-onenorth


def _tok(*parts) -> str:
    return hashlib.md5("|".join(map(str, parts)).encode()).hexdigest()


def _quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def write_scene(root: Path, t: np.ndarray, ego_s: np.ndarray, *, lead_x: np.ndarray | None = None,
                lead_size: np.ndarray | None = None, name: str = "scene-0201",
                stamp=lambda us: us, description: str = "Audit six",
                can_kmh: np.ndarray | None = None, lead_annotated: np.ndarray | None = None) -> Path:
    """One scene driving east from (X0, Y0): ego rear axle at ``X0 + ego_s``, an optional car at
    centre ``lead_x`` with per-sample ``lead_size`` rows [w, l, h]. ``stamp`` maps the true µs
    timestamp to the one written (to write other units)."""
    v = root / "v1.0-mini"
    v.mkdir(parents=True)
    n = len(t)
    ts = [stamp(T0_US + int(round(x * 1e6))) for x in t]
    samples = [_tok("sample", i) for i in range(n)]
    sds = [_tok("sd", i) for i in range(n)]
    tables = {
        "attribute": [], "visibility": [{"token": "4", "level": "v80-100", "description": ""}],
        "category": [{"token": _tok("car"), "name": "vehicle.car", "description": ""}],
        "sensor": [{"token": _tok("lidar"), "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [{"token": _tok("cs"), "sensor_token": _tok("lidar"), "translation": [0.9, 0, 1.8],
                               "rotation": [1, 0, 0, 0], "camera_intrinsic": []}],
        "log": [{"token": _tok("log"), "logfile": "n015-audit6", "vehicle": "n015", "date_captured": "2018-07-24",
                 "location": "singapore-onenorth"}],
        "map": [{"token": MAP_TOKEN, "log_tokens": [_tok("log")], "category": "semantic_prior",
                 "filename": f"maps/{MAP_TOKEN}.png"}],
        "scene": [{"token": _tok("scene", name), "name": name, "description": description, "log_token": _tok("log"),
                   "nbr_samples": n, "first_sample_token": samples[0], "last_sample_token": samples[-1]}],
        "sample": [{"token": samples[i], "timestamp": ts[i], "scene_token": _tok("scene", name),
                    "prev": samples[i - 1] if i else "", "next": samples[i + 1] if i < n - 1 else ""}
                   for i in range(n)],
        "sample_data": [{"token": sds[i], "sample_token": samples[i], "ego_pose_token": sds[i],
                         "calibrated_sensor_token": _tok("cs"), "filename": f"samples/LIDAR_TOP/{i}.pcd.bin",
                         "fileformat": "pcd", "width": 0, "height": 0, "timestamp": ts[i], "is_key_frame": True,
                         "prev": sds[i - 1] if i else "", "next": sds[i + 1] if i < n - 1 else ""}
                        for i in range(n)],
        "ego_pose": [{"token": sds[i], "translation": [X0 + float(ego_s[i]), Y0, 0.0], "rotation": _quat(0.0),
                      "timestamp": ts[i]} for i in range(n)],
        "instance": [], "sample_annotation": [],
    }
    if lead_x is not None:
        if lead_size is None:
            lead_size = np.tile([1.9, 4.5, 1.6], (n, 1))
        keep = np.flatnonzero(np.ones(n, bool) if lead_annotated is None else lead_annotated)
        anns = [_tok("ann", i) for i in keep]
        tables["instance"].append({"token": _tok("lead"), "category_token": _tok("car"), "nbr_annotations": len(keep),
                                   "first_annotation_token": anns[0], "last_annotation_token": anns[-1]})
        tables["sample_annotation"] = [
            {"token": anns[j], "sample_token": samples[i], "instance_token": _tok("lead"), "attribute_tokens": [],
             "visibility_token": "4", "translation": [float(lead_x[i]), Y0, 0.8],
             "size": [float(z) for z in lead_size[i]], "rotation": _quat(0.0), "num_lidar_pts": 9,
             "num_radar_pts": 0, "prev": anns[j - 1] if j else "", "next": anns[j + 1] if j < len(keep) - 1 else ""}
            for j, i in enumerate(keep)]
    for k, rows in tables.items():
        (v / f"{k}.json").write_text(json.dumps(rows))
    (root / "can_bus").mkdir()
    if can_kmh is not None:  # vehicle_monitor at the keyframes
        (root / "can_bus" / f"{name}_vehicle_monitor.json").write_text(json.dumps(
            [{"utime": T0_US + int(round(x * 1e6)), "vehicle_speed": float(k)} for x, k in zip(t, can_kmh)]))
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / f"{MAP_TOKEN}.png").write_bytes(b"png")
    layers = ["node", "polygon", "line", "drivable_area", "road_segment", "road_block", "lane", "lane_connector",
              "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light"]
    (root / "maps" / "expansion" / "singapore-onenorth.json").write_text(json.dumps(
        {"version": "1.3", "canvas_edge": [1585.6, 2025.0], "arcline_path_3": {}, "connectivity": {},
         **{k: [] for k in layers}}))
    return root


def load(root: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenes(root, "v1.0-mini", use_cache=False)


def test_a_box_whose_size_changes_over_the_track_is_its_median_size_with_a_note(tmp_path):
    # a converted export re-fits the box in every sample: the car is 4.5 m long at first (seen from
    # afar), 6.5 m at the end; its centre drives 8 m/s like the ego, 20 m ahead of the front bumper
    t = np.arange(0.0, 20.001, 0.5)
    length = 4.5 + 0.1 * t
    lead_x = X0 + 3.8 + 20.0 + 4.5 / 2 + 8.0 * t
    size = np.column_stack([np.full(len(t), 1.9), length, np.full(len(t), 1.6)])
    (scene,) = load(write_scene(tmp_path, t, 8.0 * t, lead_x=lead_x, lead_size=size))
    true_gap = (lead_x - length / 2) - (X0 + 8.0 * t + 3.8)  # bumper to bumper, each sample's own box
    (ob,) = scene.obstacles
    assert ob.length == pytest.approx(5.5)  # the median (was the first annotation's 4.5 m)
    assert np.max(np.abs(scene.leader_gap - true_gap)) <= 0.5 + 1e-9  # was 1.0 m
    assert any("change their box size" in n and "4.50–6.50 m" in n for n in scene.data_notes)


def test_a_box_of_constant_size_gets_no_note(tmp_path):
    t = np.arange(0.0, 10.001, 0.5)
    size = np.tile([1.9, 4.5, 1.6], (len(t), 1))
    size[3, 1] = 4.6  # 10 cm of re-fit jitter is no news
    (scene,) = load(write_scene(tmp_path, t, 8.0 * t, lead_x=X0 + 30 + 8.0 * t, lead_size=size))
    assert scene.obstacles[0].length == pytest.approx(4.5)
    assert not any("box size" in n for n in scene.data_notes)


@pytest.mark.parametrize("unit, stamp", [("milliseconds", lambda us: us // 1000),
                                         ("nanoseconds", lambda us: us * 1000)])
def test_keyframe_timestamps_that_are_not_microseconds_are_refused(tmp_path, unit, stamp):
    # a converter that wrote ms gave a 20 s drive at 8 m/s a duration of 0.02 s and 8427 m/s,
    # one that wrote ns 20 000 s and 0.01 m/s, without a word
    t = np.arange(0.0, 20.001, 0.5)
    scenes = load(write_scene(tmp_path, t, 8.0 * t, stamp=stamp))
    assert not list(scenes)
    assert unit in scenes.skipped["scene-0201"] and "microseconds" in scenes.skipped["scene-0201"]


@pytest.mark.parametrize("dt", [0.1, 0.2, 1.0])
def test_other_keyframe_rates_give_the_ego_speed_of_the_motion(tmp_path, dt):
    # 10 Hz / 5 Hz (converted exports) and 1 Hz (subsampled) keyframes: the Savitzky–Golay window is
    # in seconds, so the fit of a sinusoidal speed has the same small bias at every rate. At 1 Hz the
    # 2.5 s window holds 3 keyframes; the fit took the 4 nearest, one side's by the tie-break, and
    # its acceleration was 0.39 m/s² off (31 % of the amplitude; 0.04 now), its speed 0.16 m/s
    w = 2 * np.pi / 10.0
    t = np.arange(0.0, 20.001, dt)
    s = 8.0 * t + 2.0 / w * (1 - np.cos(w * t))
    (scene,) = load(write_scene(tmp_path, t, s))
    assert scene.duration == pytest.approx(20.0)
    inner = slice(3, -3)
    assert np.max(np.abs(scene.ego_v - (8.0 + 2.0 * np.sin(w * t)))[inner]) < 0.17
    assert np.max(np.abs(scene.ego_a - 2.0 * w * np.cos(w * t))[inner]) < 0.2


def test_an_empty_description_makes_the_scene_untagged(tmp_path):
    # Lyft Level 5 and other exports leave scene.description empty: rain/night are unknown, not
    # "clear day" (the memory cell and build-memory's factor tests would count it as one)
    from vlmmpc.data.authors_csv import is_untagged

    t = np.arange(0.0, 5.001, 0.5)
    (scene,) = load(write_scene(tmp_path / "empty", t, 8.0 * t, description=" "))
    assert is_untagged(scene) and any("empty description" in n for n in scene.data_notes)
    # build-memory leaves it out saying how to fix it for a nuScenes-format scene (the hint named
    # the authors' tags table)
    from vlmmpc.calibrate import BuildMemoryConfig, calibrate

    cfg = BuildMemoryConfig(calibration={"popsize": 2, "maxiter": 1, "max_rmse": 100.0}, executor={"kind": "serial"})
    (reason,) = calibrate(cfg, [scene], tmp_path / "cal").drop_reason
    assert reason.startswith("untagged") and "scene.description" in reason and "tags_table" not in reason
    (scene,) = load(write_scene(tmp_path / "given", t, 8.0 * t, description="Night, rain"))
    assert not is_untagged(scene) and scene.tags.night and scene.tags.rain


def test_vehicle_sizes_written_length_first_are_noted(tmp_path):
    # an export that wrote size as [l, w, h]: every car is 4.5 m "wide" and 1.9 m "long", so one in
    # the next lane (3.5 m to the side: |d| − w/2 = 1.25 < 1.5 m) is in the corridor and every bumper
    # gap 1.3 m too long — loaded without a word
    t = np.arange(0.0, 10.001, 0.5)
    size = np.tile([4.5, 1.9, 1.6], (len(t), 1))
    (scene,) = load(write_scene(tmp_path, t, 8.0 * t, lead_x=X0 + 30 + 8.0 * t, lead_size=size))
    assert any("wider than long" in n and "[width, length, height]" in n for n in scene.data_notes)


@pytest.mark.parametrize("factor, used", [(1.0, True), (1.05, True), (0.8, True), (1.3, True),
                                          (1 / 3.6, False), (1 / 1.609, False), (3.6, False)])
def test_a_can_bus_speed_in_another_unit_is_not_used(tmp_path, factor, used):
    # a converted export that wrote vehicle_speed in m/s (or mph) instead of km/h: the ego drove
    # 8 m/s and was given 2.2 m/s (5.0), silently — the MPC then started 5.8 m/s too slow
    t = np.arange(0.0, 20.001, 0.5)
    (scene,) = load(write_scene(tmp_path, t, 8.0 * t, can_kmh=np.full(len(t), 8.0 * 3.6 * factor)))
    assert (scene.speed_source == "can_bus") is used
    np.testing.assert_allclose(scene.ego_v, 8.0 * factor if used else 8.0, atol=1e-6)
    assert any("CAN-bus speed not used" in n for n in scene.data_notes) is not used


def test_an_annotation_gap_over_1_5_s_is_noted():
    # a leader unannotated for 5 s inside its track was interpolated linearly without a word (it may
    # have braked meanwhile: the gap read up to 5 m low in the fifth audit)
    import tempfile

    t = np.arange(0.0, 20.001, 0.5)
    for hole, noted in ((slice(10, 20), True), (slice(10, 12), False)):  # 5.5 s and 1.5 s unannotated
        mask = np.ones(len(t), bool)
        mask[hole] = False
        with tempfile.TemporaryDirectory() as d:
            (scene,) = load(write_scene(Path(d), t, 8.0 * t, lead_x=X0 + 30 + 8.0 * t, lead_annotated=mask))
        notes = [n for n in scene.data_notes if "not annotated for a while" in n]
        assert bool(notes) is noted, scene.data_notes
        if noted:
            assert "5.5 s from t = 4.5 s" in notes[0] and "interpolated linearly" in notes[0]

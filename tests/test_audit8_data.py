"""Eighth audit (data8): nuScenes-format datasets nobody here has seen, loaded through the real
devkit. Each dataset is written here by a small writer of its own (the 13 tables, an empty map
expansion 1.3, optional CAN bus) from a known motion, so the expected values come from that
motion, not from vlmmpc code. Tests that fail on the audited code state the defect and the
expected value in their docstring; the others are property checks that passed.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from pathlib import Path

import numpy as np

from vlmmpc.data.errors import SceneDataError, TableError
from vlmmpc.data.nuscenes import load_scenes

T0_US = 1532402927647951
MAP_TOKENS = {"singapore-onenorth": "53992ee3023e5494b90c316c183be829",
              "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
              "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
              "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3"}
LAYERS = ["node", "polygon", "line", "drivable_area", "road_segment", "road_block", "lane", "lane_connector",
          "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light"]


def _tok(*parts) -> str:
    return hashlib.md5("|".join(map(str, parts)).encode()).hexdigest()


def quat(yaw: float, scale: float = 1.0) -> list[float]:
    """nuScenes [w, x, y, z] of a heading, times ``scale`` (1: a unit quaternion)."""
    return [scale * math.cos(yaw / 2), 0.0, 0.0, scale * math.sin(yaw / 2)]


def heading_of(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    return yaw


def write_set(root: Path, scenes: list[dict], *, version: str = "v1.0-mini", q_scale: float = 1.0) -> Path:
    """A nuScenes-format set. Each scene: ``name``, ``t`` (s), ego rear axle ``x``, ``y`` (m) and
    optional ``yaw``, ``description``, ``location``, ``can`` ((times s, km/h) of
    vehicle_monitor messages), ``objects``: dicts of ``inst``, ``cat``, ``x``, ``y``, ``yaw`` (per keyframe),
    ``size`` [w, l, h] and optional ``mask`` (keyframes annotated). ``q_scale`` scales every
    rotation quaternion (1: unit quaternions, as nuScenes writes them)."""
    v = root / version
    v.mkdir(parents=True)
    cats = sorted({o["cat"] for sc in scenes for o in sc.get("objects", [])} | {"vehicle.car"})
    tables: dict[str, list] = {
        "attribute": [], "visibility": [{"token": "4", "level": "v80-100", "description": ""}],
        "category": [{"token": _tok("cat", c), "name": c, "description": ""} for c in cats],
        "sensor": [{"token": _tok("lidar"), "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [{"token": _tok("cs"), "sensor_token": _tok("lidar"), "translation": [0.9, 0, 1.8],
                               "rotation": [1, 0, 0, 0], "camera_intrinsic": []}],
        "log": [], "map": [], "scene": [], "sample": [], "sample_data": [], "ego_pose": [],
        "instance": [], "sample_annotation": [],
    }
    locations = sorted({sc.get("location", "singapore-onenorth") for sc in scenes})
    for loc in locations:
        tables["log"].append({"token": _tok("log", loc), "logfile": f"audit8-{loc}", "vehicle": "n015",
                              "date_captured": "2018-07-24", "location": loc})
        tables["map"].append({"token": MAP_TOKENS[loc], "log_tokens": [_tok("log", loc)],
                              "category": "semantic_prior", "filename": f"maps/{MAP_TOKENS[loc]}.png"})
    (root / "can_bus").mkdir()
    for k, sc in enumerate(scenes):
        name, t = sc["name"], np.asarray(sc["t"], float)
        n = len(t)
        t0 = T0_US + k * 10**9
        ts = [t0 + int(round(x * 1e6)) for x in t]
        stok = sc.get("token", _tok("scene", k, name))
        samples = [_tok("sample", k, i) for i in range(n)]
        sds = [_tok("sd", k, i) for i in range(n)]
        x, y = np.asarray(sc["x"], float), np.asarray(sc["y"], float)
        yaw = np.asarray(sc["yaw"], float) if "yaw" in sc else heading_of(x, y)
        tables["scene"].append({"token": stok, "name": name, "description": sc.get("description", "Audit eight"),
                                "log_token": _tok("log", sc.get("location", "singapore-onenorth")),
                                "nbr_samples": n, "first_sample_token": samples[0], "last_sample_token": samples[-1]})
        tables["sample"] += [{"token": samples[i], "timestamp": ts[i], "scene_token": stok,
                              "prev": samples[i - 1] if i else "", "next": samples[i + 1] if i < n - 1 else ""}
                             for i in range(n)]
        tables["sample_data"] += [{"token": sds[i], "sample_token": samples[i], "ego_pose_token": sds[i],
                                   "calibrated_sensor_token": _tok("cs"),
                                   "filename": f"samples/LIDAR_TOP/{k}_{i}.pcd.bin", "fileformat": "pcd",
                                   "width": 0, "height": 0, "timestamp": ts[i], "is_key_frame": True,
                                   "prev": sds[i - 1] if i else "", "next": sds[i + 1] if i < n - 1 else ""}
                                  for i in range(n)]
        tables["ego_pose"] += [{"token": sds[i], "translation": [float(x[i]), float(y[i]), 0.0],
                                "rotation": quat(float(yaw[i]), q_scale), "timestamp": ts[i]} for i in range(n)]
        for o in sc.get("objects", []):
            mask = np.asarray(o.get("mask", np.ones(n, bool)), bool)
            keep = np.flatnonzero(mask)
            inst = o.get("inst_token", _tok("inst", k, o["inst"]))
            anns = [_tok("ann", k, o["inst"], i) for i in keep]
            tables["instance"].append({"token": inst, "category_token": _tok("cat", o["cat"]),
                                       "nbr_annotations": len(keep), "first_annotation_token": anns[0],
                                       "last_annotation_token": anns[-1]})
            ox, oy = np.broadcast_to(o["x"], (n,)), np.broadcast_to(o["y"], (n,))
            oyaw = np.broadcast_to(o.get("yaw", 0.0), (n,))
            tables["sample_annotation"] += [
                {"token": anns[j], "sample_token": samples[i], "instance_token": inst, "attribute_tokens": [],
                 "visibility_token": "4", "translation": [float(ox[i]), float(oy[i]), 0.8],
                 "size": [float(z) for z in o.get("size", [1.9, 4.5, 1.6])], "rotation": quat(float(oyaw[i]), q_scale),
                 "num_lidar_pts": 9, "num_radar_pts": 0, "prev": anns[j - 1] if j else "",
                 "next": anns[j + 1] if j < len(keep) - 1 else ""} for j, i in enumerate(keep)]
        if sc.get("can") is not None:  # (times s, km/h): vehicle_monitor messages
            ct, kmh = sc["can"]
            (root / "can_bus" / f"{name}_vehicle_monitor.json").write_text(json.dumps(
                [{"utime": t0 + int(round(float(a) * 1e6)), "vehicle_speed": float(b)} for a, b in zip(ct, kmh)]))
    for k, rows in tables.items():
        (v / f"{k}.json").write_text(json.dumps(rows))
    (root / "maps" / "expansion").mkdir(parents=True)
    for loc in locations:
        (root / "maps" / f"{MAP_TOKENS[loc]}.png").write_bytes(b"png")
        (root / "maps" / "expansion" / f"{loc}.json").write_text(json.dumps(
            {"version": "1.3", "canvas_edge": [3000.0, 3000.0], "arcline_path_3": {}, "connectivity": {},
             **{k: [] for k in LAYERS}}))
    return root


def load(root: Path, version: str = "v1.0-mini"):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sc = load_scenes(root, version, use_cache=False)
    return {s.name: s for s in sc}, [str(x.message) for x in w], sc


def straight(n: int = 41, dt: float = 0.5, v: float = 8.0, x0: float = 400.0, y0: float = 1000.0,
             heading: float = 0.0):
    t = np.arange(n) * dt
    return t, x0 + v * t * math.cos(heading), y0 + v * t * math.sin(heading)


def _other_notes(scene) -> list[str]:
    """Data notes other than the camera one (this writer writes no CAM_FRONT)."""
    return [n for n in scene.data_notes if "camera image" not in n]


def north_with_leader(n: int = 41, gap: float = 15.0, v: float = 8.0):
    """Ego driving north at ``v`` from (500, 1000); a car ``gap`` m ahead (centre), same speed."""
    t = np.arange(n) * 0.5
    y = 1000.0 + v * t
    x = np.full(n, 500.0)
    lead = dict(inst="lead", cat="vehicle.car", x=np.full(n, 500.0), y=y + gap, yaw=np.full(n, math.pi / 2))
    return t, x, y, lead


# --- 1. box rotations in another convention: every car becomes crossing traffic ------------------------

def test_box_rotations_in_another_quaternion_order_are_not_taken_silently(tmp_path):
    """The annotation boxes' rotations written [x, y, z, w] (scipy's order; the ego poses kept in
    nuScenes' [w, x, y, z]): every car driving along the road is read 90° off the path when the
    road runs north–south (yaw 180° for every box). Audit 5 refuses such ego rotations, but boxes
    are not checked: on the synthetic set (edited the same way) every leader became crossing
    traffic — `vlmmpc run --config configs/mpc.yaml`: min PET and headway NaN in all 4 scenes, the
    *logged* drive counted as a crossing overrun in 2, the MPC's progress 0.98 → 0.40 (it waits
    for leaders that drive away), no word. Expected: a box heading that contradicts its own
    motion on the moving tracks (here the leader drives north at 8 m/s, its box says west or
    east) is noted (or refused, or the heading taken from the motion) — the leader's yaw_rel is
    0 (it drives along the path), not ±90°."""
    t, x, y, lead = north_with_leader()
    w_, x_, y_, z_ = quat(math.pi / 2)
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y, objects=[lead])])
    anns = json.loads((root / "v1.0-mini" / "sample_annotation.json").read_text())
    for a in anns:
        a["rotation"] = [x_, y_, z_, w_]  # [x, y, z, w]
    (root / "v1.0-mini" / "sample_annotation.json").write_text(json.dumps(anns))
    by, warned, sc = load(root)
    if "scene-0201" not in by:  # refused, saying why
        assert "rotation" in sc.skipped["scene-0201"]
        return
    s = by["scene-0201"]
    ob = s.obstacles[0]
    noted = any("rotation" in n or "heading" in n for n in _other_notes(s))
    assert noted or abs(float(np.median(ob.yaw_rel))) < math.radians(10), (
        f"leader yaw_rel {np.degrees(np.median(ob.yaw_rel)):.0f}° (it drives along the path), notes {_other_notes(s)}")


# --- 2. duplicate scene names: one scene's results overwrite another's -----------------------------------

def test_two_scenes_with_one_name_are_refused(tmp_path):
    """Two scenes of scene.json with one name (a converted set numbering each log's scenes from
    scene-0001, or two exports merged): both load, and everything downstream is keyed by the name —
    `vlmmpc run` writes both to trajectories/<name>__<controller>.parquet and results/<name>__…json,
    so the second overwrites the first; on the synthetic set (scene-0553 renamed scene-0061) the
    first run's metrics.csv had 4 rows but 2 trajectory files, and after a re-run metrics.csv held
    the second scene twice (PET NaN) and the first (min PET 1.46 s) not at all; the CAN-bus file
    (`can_bus/<name>_vehicle_monitor.json`) and `scenes.names` are by name too. Expected: refused
    like duplicate tokens (audit 5), naming scene.json, the name and both tokens."""
    t, x, y, lead = north_with_leader()
    t2, x2, y2, _ = north_with_leader()
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y, objects=[lead]),
                                       dict(name="scene-0201", t=t2, x=x2 + 100, y=y2)])
    try:
        _, _, sc = load(root)
    except (TableError, SceneDataError) as exc:
        assert "scene-0201" in str(exc) and "scene.json" in str(exc)
        return
    names = [s.name for s in sc] + list(sc.skipped)
    assert len(names) == len(set(names)), f"two scenes named alike were both loaded: {names}"


# --- 3. a version without annotations (nuScenes' v1.0-test) ------------------------------------------------

def test_a_version_without_any_annotation_says_so(tmp_path):
    """nuScenes' v1.0-test ships an empty sample_annotation.json (the test labels are withheld).
    `--set scenes.version=v1.0-test` loaded every scene with no road user at all and no word:
    `vlmmpc run --config configs/mpc.yaml` printed min PET —, headway/TTC empty, 0 collisions for
    both controllers, as if every scene were a free road (the synthetic scene-0061 follows a
    leader, min PET 1.46 s). Expected: a warning or data note that the version has no
    annotations, so no leader, obstacle or contact can come from it (or a refusal)."""
    t, x, y, _ = north_with_leader()
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y),
                                       dict(name="scene-0202", t=t, x=x + 100, y=y)], version="v1.0-test")
    try:
        by, warned, _ = load(root, "v1.0-test")
    except (TableError, SceneDataError) as exc:
        assert "annotation" in str(exc)
        return
    said = [m for m in warned + [n for s in by.values() for n in _other_notes(s)] if "annotation" in m]
    assert said, f"no word that sample_annotation.json is empty; warnings {warned}"


# --- 4. the CAN-bus speed at the first keyframe ---------------------------------------------------------

def test_the_first_keyframes_speed_is_not_the_can_speed_half_a_second_later(tmp_path):
    """In nuScenes the first vehicle_monitor message comes ≈ 0.48 s after the first sample
    (scene-0061: /work/shared/notes/nuscenes-format.md §2.7). The loader holds the nearest message
    within CAN_MAX_EDGE = 0.6 s, so the simulation's initial speed (SPEC §2: the logged state at
    t0) is the speed 0.5 s later: an ego braking at 2 m/s² from 15 m/s starts at 14.0 m/s. On the
    synthetic set with its messages before t0 removed, v0 was 2.4× further from the truth (RMS
    0.13 m/s, max 0.27) than the Savitzky–Golay fit of the poses (0.055) or the CAN speed
    extrapolated with its own slope (0.052). Expected: v0 = 15.0 m/s (the poses are exact
    quadratics here and the CAN speeds exact), within 0.3 m/s."""
    t = np.arange(0.0, 6.01, 0.5)
    s = 15.0 * t - 1.0 * t**2
    ct = np.arange(0.5, 6.01, 0.5)  # 2 Hz, the first 0.5 s after the first keyframe
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=400.0 + s, y=np.full(len(t), 1000.0),
                                            yaw=np.zeros(len(t)), can=(ct, (15.0 - 2.0 * ct) * 3.6))])
    by, _, _ = load(root)
    sc = by["scene-0201"]
    assert sc.speed_source == "can_bus"
    np.testing.assert_allclose(sc.ego_v[1:], 15.0 - 2.0 * t[1:], atol=1e-6)  # bracketed keyframes: exact
    assert abs(sc.ego_v[0] - 15.0) < 0.3, f"v0 {sc.ego_v[0]:.2f} m/s, the ego was at 15.00 m/s"


# --- 5. quaternions that are not unit quaternions ---------------------------------------------------------

def test_quaternions_that_are_not_normalised_give_the_same_headings(tmp_path):
    """`yaw_of` computes atan2(2(wz + xy), 1 − 2(y² + z²)), right only for a unit quaternion; the
    devkit (pyquaternion) normalises. Every rotation written ×2 (norm 2): a heading of 90° reads
    126.9°. On the synthetic set so edited every box's yaw_rel and the ego yaw moved by 37–45°
    (contact boxes and the 45° crossing rule use them). Here a standing ego facing north, a car
    stopped 12 m ahead: with norm-2 quaternions the ego's straight path points 37° off, the car is
    7 m to its side and is no leader. Expected: the same headings, leader and gap as with unit
    quaternions (use w² + x² − y² − z² in the denominator, or normalise; refuse a zero norm)."""
    n = 21
    t = np.arange(n) * 0.5
    car = dict(inst="stopped", cat="vehicle.car", x=np.full(n, 500.0), y=np.full(n, 1012.0),
               yaw=np.full(n, math.pi / 2))
    scene = dict(name="scene-0201", t=t, x=np.full(n, 500.0), y=np.full(n, 1000.0), yaw=np.full(n, math.pi / 2),
                 objects=[car])
    unit, _, _ = load(write_set(tmp_path / "unit", [scene]))
    scaled, _, _ = load(write_set(tmp_path / "scaled", [scene], q_scale=2.0))
    a, b = unit["scene-0201"], scaled["scene-0201"]
    assert a.leader_tokens[0] is not None  # the car ahead is the leader with unit quaternions
    np.testing.assert_allclose(b.ego_yaw, a.ego_yaw, atol=1e-9)
    np.testing.assert_allclose(b.obstacles[0].yaw_rel, a.obstacles[0].yaw_rel, atol=1e-9)
    assert b.leader_tokens == a.leader_tokens
    np.testing.assert_allclose(b.leader_gap, a.leader_gap, atol=1e-6)


# --- 6. implausible box sizes --------------------------------------------------------------------------

def test_box_sizes_in_another_unit_are_noted(tmp_path):
    """Box sizes written in cm ([190, 450, 160] for a car): a 450 m long 'car' whose rear bumper
    is 225 m behind its centre — the leader 20 m ahead is lost (leader_gap NaN at every keyframe),
    and every such box overlaps the ego in a run; sizes ≤ 0 are refused (audit 3) and a box wider
    than long is noted (audit 6), but any size above 0 is taken. Expected: a vehicle box longer
    than any road vehicle (nuScenes' longest, bendy buses and trailers, are under ~25 m) is noted
    (or left out with a note) naming its size."""
    t, x, y, lead = north_with_leader(gap=20.0)
    lead["size"] = [190.0, 450.0, 160.0]
    by, warned, _ = load(write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y, objects=[lead])]))
    sc = by["scene-0201"]
    assert any("size" in n or "450" in n for n in _other_notes(sc)), (
        f"no note; leader gaps {sc.leader_gap[:3]}, notes {_other_notes(sc)}")


# --- 7. a hole in the keyframes ----------------------------------------------------------------------------

def test_a_hole_in_the_keyframes_is_noted(tmp_path):
    """A sample chain with 6 s missing (keyframes 0–5 s, then 11–20 s; a converted set that
    dropped frames): the scene loads without a word about it (only an object whose annotations
    span the hole gets the audit-6 'not annotated for a while' note, which blames the object).
    On the synthetic set, a 10.8 s hole over scene-0553's red-light stop lost the stop: the line
    no longer binds (bind_end 17.5 s → None), so the MPC may drive through a red light without
    an overrun being counted. Expected: a data note naming the span without keyframes."""
    t = np.r_[np.arange(0.0, 5.01, 0.5), np.arange(11.0, 20.01, 0.5)]
    by, _, _ = load(write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=400.0 + 8.0 * t,
                                                     y=np.full(len(t), 1000.0), yaw=np.zeros(len(t)))]))
    notes = _other_notes(by["scene-0201"])
    assert any("keyframe" in n for n in notes), f"no note on the 6 s without keyframes: {notes}"


# --- 8. a CAN-bus file that cannot be read --------------------------------------------------------------

def test_a_corrupt_can_bus_file_is_noted(tmp_path):
    """A zero-length (or truncated) can_bus/<scene>_vehicle_monitor.json: the speed silently
    became the Savitzky–Golay fit (log.info only; speed_source 'savgol'), while a file on another
    clock or in another unit gets a data note. Expected: a data note naming the file."""
    t, x, y, _ = north_with_leader()
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y, can=(t, np.full(len(t), 28.8)))])
    (root / "can_bus" / "scene-0201_vehicle_monitor.json").write_text("")
    by, _, _ = load(root)
    notes = _other_notes(by["scene-0201"])
    assert any("vehicle_monitor" in n for n in notes), f"no note on the unreadable CAN file: {notes}"


# --- 9. another lidar channel ------------------------------------------------------------------------------

def test_a_set_without_lidar_top_names_the_channels_it_has(tmp_path):
    """A nuScenes-format set whose lidar is not called LIDAR_TOP (MAN TruckScenes: LIDAR_TOP_FRONT,
    LIDAR_LEFT, ...): every scene is skipped with 'sample … has no LIDAR_TOP keyframe (ego poses
    come from it; sample_data.json is incomplete)' — the table is complete, the fix (which
    channel) is not named. Expected: the reason names the keyframe channels the sample has."""
    t, x, y, _ = north_with_leader()
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y)])
    sens = json.loads((root / "v1.0-mini" / "sensor.json").read_text())
    sens[0]["channel"] = "LIDAR_TOP_FRONT"
    (root / "v1.0-mini" / "sensor.json").write_text(json.dumps(sens))
    _, _, sc = load(root)
    assert "LIDAR_TOP_FRONT" in sc.skipped["scene-0201"], sc.skipped


# --- 10. boxes in the ego frame ---------------------------------------------------------------------------

def test_boxes_written_in_the_ego_frame_are_noted(tmp_path):
    """A converter that writes sample_annotation.translation in the ego (or lidar) frame instead of
    nuScenes' global frame: the leader 15 m ahead is at (15, 0), ≈ 1000 m from every ego pose at
    (500, 1000…1160). It is projected onto the path's first segment extended backwards (s ≈ −1000 m,
    d small), so no leader, obstacle or contact at any keyframe — no word (on the synthetic set so
    edited scene-0061's leader sat at s = −65 m). Expected: a note (or refusal) when a scene's
    annotations all lie far (here > 500 m) from every ego pose, naming the frame convention."""
    t, x, y, lead = north_with_leader()
    lead["x"], lead["y"], lead["yaw"] = np.full(len(t), 15.0), np.zeros(len(t)), np.zeros(len(t))
    by, warned, _ = load(write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y, objects=[lead])]))
    sc = by["scene-0201"]
    assert any("frame" in n or "far" in n for n in _other_notes(sc)), (
        f"no note; leader {sc.leader_tokens[:2]}, object s {sc.obstacles[0].s[:2]}, notes {_other_notes(sc)}")


# --- property checks that passed ------------------------------------------------------------------------------

def test_a_u_turn_keeps_objects_on_their_own_branch(tmp_path):
    """Ego: 60 m east, a U-turn of radius 4 m, back west 8 m north of the way out, at 8 m/s. A car
    drives 15 m ahead of the ego's rear axle along its way, through the turn; a car parked on the return lane at
    x = 380. Both must project on their own branch (nearest segment: the branches are 8 m apart):
    the leader 15 m ahead at every keyframe, the parked car at its arc length on the way back."""
    v, L1, r = 8.0, 60.0, 4.0
    t = np.arange(0, 20.01, 0.5)

    def pos(s):
        s = np.asarray(s, float)
        x, y = np.empty_like(s), np.empty_like(s)
        a, c = s <= L1, s > L1 + math.pi * r
        b = ~a & ~c
        x[a], y[a] = 400 + s[a], 1000.0
        th = (s[b] - L1) / r
        x[b], y[b] = 400 + L1 + r * np.sin(th), 1000 + r - r * np.cos(th)
        x[c], y[c] = 400 + L1 - (s[c] - L1 - math.pi * r), 1000 + 2 * r
        return x, y

    ex, ey = pos(v * t)
    lx, ly = pos(v * t + 15.0)
    objs = [dict(inst="lead", cat="vehicle.car", x=lx, y=ly, yaw=heading_of(lx, ly)),
            dict(inst="parked", cat="vehicle.car", x=np.full(len(t), 380.0), y=np.full(len(t), 1000 + 2 * r),
                 yaw=np.full(len(t), math.pi))]
    by, _, _ = load(write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=ex, y=ey, objects=objs)]))
    sc = by["scene-0201"]
    lead = next(o for o in sc.obstacles if np.ptp(o.x) > 1)
    parked = next(o for o in sc.obstacles if np.ptp(o.x) < 1)
    np.testing.assert_allclose(sc.ego_s, v * t, atol=0.3)
    np.testing.assert_allclose(lead.s - np.interp(lead.t, sc.t, sc.ego_s), 15.0, atol=0.3)
    np.testing.assert_allclose(np.abs(lead.d), 0.0, atol=0.3)  # the spline cuts the 4 m turn by ≤ 0.13 m
    np.testing.assert_allclose(parked.s, L1 + math.pi * r + (400 + L1 - 380.0), atol=0.3)
    assert all(tok == lead.instance_token for tok in sc.leader_tokens[:30])


def test_versions_side_by_side_and_all_four_locations_load_their_own_scenes(tmp_path):
    """v1.0-trainval and v1.0-test in one dataroot (different scenes, Singapore's left-hand and
    Boston's right-hand maps), loaded one after the other through one scene cache: each version
    gives its own scenes, with their own location, twice (the second time from the cache)."""
    t, x, y, lead = north_with_leader()
    locs = list(MAP_TOKENS)
    root = tmp_path / "ds"
    write_set(root, [dict(name=f"scene-{k + 301:04d}", t=t, x=x + 100 * k, y=y, location=loc, objects=[lead])
                     for k, loc in enumerate(locs)], version="v1.0-trainval")
    other = write_set(tmp_path / "other", [dict(name="scene-0900", t=t, x=x, y=y, location="boston-seaport")],
                      version="v1.0-test")
    (other / "v1.0-test").rename(root / "v1.0-test")
    for _ in range(2):
        for version, want in (("v1.0-trainval", {f"scene-{k + 301:04d}": loc for k, loc in enumerate(locs)}),
                              ("v1.0-test", {"scene-0900": "boston-seaport"})):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sc = load_scenes(root, version, cache_dir=tmp_path / "cache")
            assert {s.name: s.location for s in sc} == want


def test_ego_poses_off_the_keyframes_times_are_noted(tmp_path):
    """ego_pose.timestamp was never read: an export whose poses were taken 0.1 s after the
    keyframes (nuScenes': the LIDAR_TOP pose at the keyframe's own time) placed the ego v·Δt
    (here 0.8 m) off without a word. Noted now, with the offset; poses at the keyframes' times
    (every nuScenes and synthetic scene) give no note."""
    t, x, y, lead = north_with_leader()
    root = write_set(tmp_path / "ds", [dict(name="scene-0201", t=t, x=x, y=y, objects=[lead])])
    by, _, _ = load(root)
    assert not any("ego poses" in n for n in _other_notes(by["scene-0201"]))
    poses = json.loads((root / "v1.0-mini" / "ego_pose.json").read_text())
    for p in poses:
        p["timestamp"] += 100_000  # 0.1 s after the keyframe
    (root / "v1.0-mini" / "ego_pose.json").write_text(json.dumps(poses))
    by, _, _ = load(root)
    notes = [n for n in _other_notes(by["scene-0201"]) if "ego poses" in n]
    assert notes and "0.100 s" in notes[0], _other_notes(by["scene-0201"])

"""Loader audit of 2026-12-21 (second pass): nuScenes-format input the synthetic set does not
produce, each a wrong number before the fix — a CAN-bus file that starts late or has a hole, an
ego that reverses, a scene that starts with the ego waiting inside a stop-line polygon, and the
logged drive's progress where the 10 Hz grid ends before the last keyframe. Each test edits a
copy of a small synthetic set and compares with its ground truth."""

from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from vlmmpc.data.synthetic import generate

V = "v1.0-mini"


def copy(src: Path, tmp_path: Path, name: str) -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def T(root: Path, name: str) -> list:
    return json.loads((root / V / f"{name}.json").read_text())


def W(root: Path, name: str, rows) -> None:
    (root / V / f"{name}.json").write_text(json.dumps(rows))


def truth(root: Path) -> dict:
    d = json.loads((root / "synthetic_ground_truth.json").read_text())
    return {s["name"]: s for s in d["scenes"]}


def load(root: Path):
    from vlmmpc.data.nuscenes import load_scenes

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sc = load_scenes(root, V, use_cache=False)
    return sc, [str(x.message) for x in w]


def by_name(scenes):
    return {s.name: s for s in scenes}


def run_loop(scene, controllers=("real_world", "mpc")):
    from vlmmpc.control.mpc import MPCConfig
    from vlmmpc.experiment import metrics_row
    from vlmmpc.memory import ReferenceMemory
    from vlmmpc.sim import replay_log, simulate

    mem = ReferenceMemory.load()
    out = {}
    for c in controllers:
        res = replay_log(scene) if c == "real_world" else simulate(scene, mem.lookup(scene.tags),
                                                                   mpc=MPCConfig(backend="qpoases"))
        out[c] = (res, metrics_row(scene, c, res))
    return out


def scene_samples(root, scene):
    smp = {s["token"]: s for s in T(root, "sample")}
    out, tok = [], scene["first_sample_token"]
    while tok:
        out.append(smp[tok]); tok = smp[tok]["next"]
    return out


def ego_poses(root, scene_name):
    """[(sample, x, y, yaw)] of the LIDAR_TOP key frames of a scene."""
    sc = next(s for s in T(root, "scene") if s["name"] == scene_name)
    samples = scene_samples(root, sc)
    lid = {x["sample_token"]: x for x in T(root, "sample_data") if x["is_key_frame"] and "LIDAR_TOP" in x["filename"]}
    ep = {e["token"]: e for e in T(root, "ego_pose")}
    out = []
    for s in samples:
        e = ep[lid[s["token"]]["ego_pose_token"]]
        q = e["rotation"]
        out.append((s, e["translation"][0], e["translation"][1], 2 * math.atan2(q[3], q[0])))
    return out


RED = "scene-0553"  # straight road, stops at a red light (moves off at 17.84 s), two parked cars
LEAD = "scene-0061"  # follows a leader that brakes to ~1 m/s at t≈9 s and speeds up again


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    """A 4-scene synthetic set (seed 7: scene-0553 stops at a red light, scene-0061 follows a
    leader that brakes), no images; each test edits its own copy."""
    p = tmp_path_factory.mktemp("audit_base")
    generate(p, n_scenes=4, seed=7, images=False)
    return p


def _vm_keep(root: Path, name: str, keep) -> None:
    p = root / "can_bus" / f"{name}_vehicle_monitor.json"
    t0 = truth(root)[name]["keyframes"]["timestamp_us"][0]
    p.write_text(json.dumps([m for m in json.loads(p.read_text()) if keep((m["utime"] - t0) / 1e6)]))


# ---------------------------------------------------------------------------------------------
# F1: CAN-bus vehicle_monitor coverage (nuscenes._CanBus.speed + scene_build.assemble_scene)
# ---------------------------------------------------------------------------------------------

def test_can_speed_is_not_extrapolated_before_the_first_message(src, tmp_path):
    """vehicle_monitor starts 8 s into the scene: the first 8 s must not take the speed of the
    first message (np.interp clamps: 1.38 m/s at t=0 while the ego drives at 8.75 m/s)."""
    r = copy(src, tmp_path, "pt_can_late")
    _vm_keep(r, RED, lambda t: t >= 8.0)
    sc = by_name(load(r)[0])[RED]
    v_true = np.array(truth(r)[RED]["keyframes"]["ego_v"])
    assert abs(sc.ego_v[0] - v_true[0]) < 0.5, (sc.ego_v[0], v_true[0])
    assert np.max(np.abs(sc.ego_v - v_true)) < 0.5


def test_can_speed_is_not_bridged_across_a_gap(src, tmp_path):
    """A 4 s hole in vehicle_monitor while the ego brakes: linear interpolation over the hole is off
    by 1.19 m/s (7.71 vs 8.90 at t=5.54 s); the Savitzky-Golay fit of s(t) there is within 0.2."""
    r = copy(src, tmp_path, "pt_can_gap")
    _vm_keep(r, LEAD, lambda t: not (4.5 < t < 8.5))
    sc = by_name(load(r)[0])[LEAD]
    v_true = np.array(truth(r)[LEAD]["keyframes"]["ego_v"])
    assert np.max(np.abs(sc.ego_v - v_true)) < 0.5, np.max(np.abs(sc.ego_v - v_true))


# ---------------------------------------------------------------------------------------------
# F2: reversing ego (frenet.build_path)
# ---------------------------------------------------------------------------------------------

def _reversing_copy(src: Path, tmp_path: Path) -> tuple[Path, np.ndarray]:
    r = copy(src, tmp_path, "pt_reverse")
    tr = truth(r)[RED]
    k = tr["keyframes"]
    t = (np.array(k["timestamp_us"]) - k["timestamp_us"][0]) / 1e6
    rev = np.interp(t, [10.0, 12.0, 14.0, 16.0], [0.0, 3.0, 3.0, 0.0])  # backs up 3 m, then forward
    lid = {x["sample_token"]: x for x in T(r, "sample_data") if "LIDAR_TOP" in x["filename"]}
    eps = T(r, "ego_pose")
    epi = {e["token"]: e for e in eps}
    for i, (s, _, _, yaw) in enumerate(ego_poses(r, RED)):
        e = epi[lid[s["token"]]["ego_pose_token"]]
        e["translation"][0] -= rev[i] * np.cos(yaw)
        e["translation"][1] -= rev[i] * np.sin(yaw)
    W(r, "ego_pose", eps)
    return r, np.array(k["ego_s"]) - rev


def test_reversing_ego_keeps_arc_length_and_stop_line(src, tmp_path):
    """The path must not fold back on itself where the ego reversed: after the manoeuvre ego_s is
    1.53 m too large (44.87 vs 43.34 at the end), the stop line is at 48.30 instead of 46.77 and
    the path heading flips by 180° at s≈38 m."""
    r, s_true = _reversing_copy(src, tmp_path)
    sc = by_name(load(r)[0])[RED]
    assert abs(sc.ego_s[-1] - s_true[-1]) < 0.3, (sc.ego_s[-1], s_true[-1])
    sl_true = truth(r)[RED]["stop_lines"][0]["s"]
    assert abs(sc.stop_lines[0].s - sl_true) < 0.3, (sc.stop_lines[0].s, sl_true)
    ss = np.arange(0.0, 60.0, 0.5)
    h = sc.path.heading_at(ss)
    dh = np.abs((h - h[0] + np.pi) % (2 * np.pi) - np.pi)
    assert dh.max() < np.radians(30), np.degrees(dh.max())


# ---------------------------------------------------------------------------------------------
# F3: a scene that starts with the ego waiting inside the stop-line polygon
#     (sim.obstacles.select_obstacle_tuples vs loop.find_overruns / StopLine.overrun_s)
# ---------------------------------------------------------------------------------------------

def _start_at_line_copy(src: Path, tmp_path: Path) -> Path:
    r = copy(src, tmp_path, "pt_start_at_line")
    tr = truth(r)[RED]
    poses = ego_poses(r, RED)
    K = 28  # the logged ego is stopped here (v 0.07 m/s), 3.9 s before it moves off
    scenes = T(r, "scene")
    rec = next(s for s in scenes if s["name"] == RED)
    rec["first_sample_token"], rec["nbr_samples"] = poses[K][0]["token"], len(poses) - K
    W(r, "scene", scenes)
    smp = T(r, "sample")
    for s in smp:
        if s["token"] == poses[K][0]["token"]:
            s["prev"] = ""
    W(r, "sample", smp)
    mp = r / "maps" / "expansion" / f"{tr['location']}.json"
    m = json.loads(mp.read_text())
    sl = next(x for x in m["stop_line"] if x["token"] == tr["stop_lines"][0]["token"])
    nodes = set(next(p for p in m["polygon"] if p["token"] == sl["polygon_token"])["exterior_node_tokens"])
    yaw = poses[K][3]
    for n in m["node"]:  # the polygon 4.5 m back: the waiting ego's front bumper is inside it
        if n["token"] in nodes:
            n["x"] -= 4.5 * np.cos(yaw)
            n["y"] -= 4.5 * np.sin(yaw)
    mp.write_text(json.dumps(m))
    return r


def test_ego_starting_inside_a_binding_stop_line_is_held_there(src, tmp_path):
    """The logged driver waits with the front bumper (3.80 m) past the entry edge (2.36 m) but
    before the exit edge (4.09 m) of a red light that binds until 3.97 s. The MPC is not held
    (the line is dropped as soon as sl.s <= front) yet crossing 4.09 m counts as an overrun: it
    drives off and 'runs the red light' at t=0.86 s, 0.71 m/s, progress 4.6."""
    r = _start_at_line_copy(src, tmp_path)
    sc = by_name(load(r)[0])[RED]
    sl = sc.stop_lines[0]
    assert sl.binding_at(0.0) and sl.s < sc.ego_s[0] + sc.ego.rear_axle_to_front < sl.overrun_s
    rows = run_loop(sc, controllers=("mpc",))
    res, row = rows["mpc"]
    assert not row["stop_line_overrun"], res.overruns


# ---------------------------------------------------------------------------------------------
# F4: progress of the logged drive (experiment.metrics_row vs sim.replay_log)
# ---------------------------------------------------------------------------------------------

def test_logged_drive_progress_is_one(src, tmp_path):
    """replay_log interpolates s with PCHIP, metrics_row's s_log linearly; where the 10 Hz grid
    ends before the last keyframe they differ (3.180 vs 3.214 m): progress 0.9895, not 1."""
    r = _start_at_line_copy(src, tmp_path)
    sc = by_name(load(r)[0])[RED]
    row = run_loop(sc, controllers=("real_world",))["real_world"][1]
    assert abs(row["progress"] - 1.0) < 1e-3, row["progress"]


# ---------------------------------------------------------------------------------------------
# A broken annotation (a box of size 0) loses that object, not the whole scene
# ---------------------------------------------------------------------------------------------

def test_an_annotation_with_a_zero_size_box_drops_the_object_not_the_scene(src, tmp_path):
    r = copy(src, tmp_path, "zero_size")
    anns = T(r, "sample_annotation")
    inst = anns[0]["instance_token"]
    for a in anns:
        if a["instance_token"] == inst:
            a["size"] = [0.0, 0.0, 0.0]
    W(r, "sample_annotation", anns)
    base, _ = load(src)
    scenes, warned = load(r)
    assert scenes.skipped == {} and [s.name for s in scenes] == [s.name for s in base]
    hit = [s for s in scenes if any(inst in n for n in s.data_notes)]
    assert len(hit) == 1 and inst not in {o.instance_token for o in hit[0].obstacles}
    note = next(n for n in hit[0].data_notes if inst in n)
    assert "left out" in note and "size ≤ 0" in note
    assert any(inst in w for w in warned)
    ref = by_name(base)[hit[0].name]
    assert len(hit[0].obstacles) == len(ref.obstacles) - 1
    np.testing.assert_allclose(hit[0].ego_s, ref.ego_s)

"""Loader audit of 2026-12-22 (fifth audit, a helper that recomputed SPEC §1 from the raw tables
and edited copies of a synthetic set the way other nuScenes-format exports differ). Each test
failed on the code before: the loader gave wrong scene data without a word (duplicate tokens,
a sample chain running into the next scene, a heading that contradicts the motion, flat category
names, a CAN file edited in place, the lane followed past the last pose) or said nothing about a
reversing ego."""

from __future__ import annotations

import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from test_audit_loader_quirks import T, W  # the edited-copy helpers of the earlier loader audit
from test_audit_loader_quirks import copy as copy_as
from vlmmpc.data.errors import TableError
from vlmmpc.data.nuscenes import lane_extension, load_scenes
from vlmmpc.data.synthetic import generate

V = "v1.0-mini"
LEAD = "scene-0061"  # follows one leader (seed 7)
PARKED = "scene-0553"  # red light, two parked cars


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("audit5")
    generate(p, n_scenes=4, seed=7, images=False)
    return p


def copy(src: Path, tmp_path: Path) -> Path:
    return copy_as(src, tmp_path, "ds")


def load(root: Path, **kw):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sc = load_scenes(root, V, **({"use_cache": False} | kw))
    return {s.name: s for s in sc}, [str(x.message) for x in w], sc


def samples_of(root: Path, scene_name: str) -> list[dict]:
    sc = next(s for s in T(root, "scene") if s["name"] == scene_name)
    smp = {s["token"]: s for s in T(root, "sample")}
    out, tok = [], sc["first_sample_token"]
    while tok:
        out.append(smp[tok])
        tok = smp[tok]["next"]
    return out


# --- duplicate tokens: refused, naming the table and the records ---------------------------------

@pytest.mark.parametrize("table", ["scene", "ego_pose", "sample_annotation", "instance"])
def test_two_records_with_one_token_are_refused(src, tmp_path, table):
    """The devkit indexes a token to its last record: a scene token shared by two scenes gave
    both the same cached scene, an ego_pose token put another scene's pose at a keyframe."""
    root = copy(src, tmp_path)
    rows = T(root, table)
    rows[1]["token"] = rows[0]["token"]
    W(root, table, rows)
    with pytest.raises(TableError) as exc:
        load(root)
    msg = str(exc.value)
    assert f"{table}.json" in msg and "records #0 and #1" in msg and "same token" in msg and "unique" in msg


def test_one_instance_token_on_two_objects_leaves_both_out_with_a_note(src, tmp_path):
    """Two parked cars under one instance token: one track zig-zagging between them (speed and
    leader wrong, no word) before; now both are left out and the scene says why."""
    root = copy(src, tmp_path)
    by, _, _ = load(src)
    a, b = (o.instance_token for o in by[PARKED].obstacles)
    anns = T(root, "sample_annotation")
    for r in anns:
        if r["instance_token"] == b:
            r["instance_token"] = a
    W(root, "sample_annotation", anns)
    inst = [r for r in T(root, "instance") if r["token"] != b]
    W(root, "instance", inst)
    by2, warned, _ = load(root)
    sc = by2[PARKED]
    assert sc.obstacles == ()
    note = next(n for n in sc.data_notes if "two annotations of one instance" in n)
    assert a in note and any("two annotations of one instance" in w for w in warned)
    assert len(by2[LEAD].obstacles) == 1  # the other scenes are untouched


# --- the sample chain stays in its scene ---------------------------------------------------------

def test_a_chain_linked_into_the_next_scene_stops_at_the_scenes_last_sample(src, tmp_path):
    """An exporter that links consecutive scenes: scene-0061's last sample points at scene-0103's
    first. Before: 80 keyframes, a duration of −7.8e6 s, a 129 m jump; now its own 40 and a note."""
    root = copy(src, tmp_path)
    a, b = samples_of(root, LEAD), samples_of(root, "scene-0103")
    smp = T(root, "sample")
    for r in smp:
        if r["token"] == a[-1]["token"]:
            r["next"] = b[0]["token"]
        if r["token"] == b[0]["token"]:
            r["prev"] = a[-1]["token"]
    W(root, "sample", smp)
    by0, _, _ = load(src)
    by, warned, _ = load(root)
    sc = by[LEAD]
    assert sc.n_keyframes == 40 and sc.duration == pytest.approx(by0[LEAD].duration)
    np.testing.assert_allclose(sc.ego_s, by0[LEAD].ego_s)
    assert any("last_sample_token" in n for n in sc.data_notes)
    # without last_sample_token the scene_token of the next sample stops it
    scenes = T(root, "scene")
    for s in scenes:
        if s["name"] == LEAD:
            del s["last_sample_token"]
    W(root, "scene", scenes)
    by, _, _ = load(root)
    assert by[LEAD].n_keyframes == 40 and any("another scene" in n for n in by[LEAD].data_notes)


def test_timestamps_that_do_not_increase_along_the_chain_skip_the_scene(src, tmp_path):
    root = copy(src, tmp_path)
    chain = samples_of(root, LEAD)
    smp = T(root, "sample")
    for r in smp:
        if r["token"] == chain[10]["token"]:
            r["timestamp"] = chain[8]["timestamp"]
    W(root, "sample", smp)
    by, warned, sc = load(root)
    assert LEAD not in by and "do not increase" in sc.skipped[LEAD] and "keyframe 10" in sc.skipped[LEAD]


# --- the ego's heading and motion ------------------------------------------------------------------

def _ego_poses(root: Path, scene_name: str) -> list[str]:
    lid = {x["sample_token"]: x["ego_pose_token"] for x in T(root, "sample_data")
           if x["is_key_frame"] and "LIDAR_TOP" in x["filename"]}
    return [lid[s["token"]] for s in samples_of(root, scene_name)]


def test_rotations_that_contradict_the_motion_skip_the_scene_saying_why(src, tmp_path):
    """Identity quaternions while the ego drives north (or scipy's [x, y, z, w] order): every
    pose was taken for reversing, so ego_s = 0, v = 0, the leader lost — silently."""
    root = copy(src, tmp_path)
    by0, _, _ = load(src)
    heading = float(np.median(by0[LEAD].ego_yaw))
    toks = set(_ego_poses(root, LEAD))
    poses = T(root, "ego_pose")
    for e in poses:
        if e["token"] in toks:  # the heading turned by 180° whatever the log did
            e["rotation"] = [math.cos((heading + math.pi) / 2), 0.0, 0.0, math.sin((heading + math.pi) / 2)]
    W(root, "ego_pose", poses)
    by, warned, sc = load(root)
    assert LEAD not in by
    why = sc.skipped[LEAD]
    assert "against the ego's heading" in why and "[w, x, y, z]" in why


def test_an_ego_that_reverses_for_a_while_says_so(src, tmp_path):
    root = copy(src, tmp_path)
    toks = _ego_poses(root, LEAD)
    poses = {e["token"]: e for e in T(root, "ego_pose")}
    # keyframes 20-25 reversed: each pose goes back along the way it came
    xy = [poses[t]["translation"][:2] for t in toks]
    for k in range(20, 26):
        back = 2 * 19 - k  # mirror around keyframe 19
        poses[toks[k]]["translation"][:2] = xy[back]
    W(root, "ego_pose", list(poses.values()))
    shutil.rmtree(root / "can_bus")  # speed from the fit of s(t)
    by, warned, _ = load(root)
    sc = by[LEAD]
    note = next(n for n in sc.data_notes if n.startswith("the ego reverses"))
    assert "falls by" in note and any("the ego reverses" in w for w in warned)
    assert (sc.ego_v >= 0).all()


# --- categories --------------------------------------------------------------------------------------

def test_flat_category_names_are_read_as_nuscenes_classes(src, tmp_path):
    """Lyft Level 5 in nuScenes format names its categories car, truck, pedestrian: every object
    was dropped, no leader, no note. Now read as vehicle.car …; an unknown name is noted."""
    root = copy(src, tmp_path)
    by0, _, _ = load(src)
    cats = T(root, "category")
    for c in cats:
        if c["name"] == "vehicle.car":
            c["name"] = "car"
        if c["name"] == "vehicle.truck":
            c["name"] = "robotaxi"  # not a name anyone knows
    W(root, "category", cats)
    by, warned, _ = load(root)
    for name in (LEAD, PARKED):
        kept = [o for o in by0[name].obstacles if o.category == "vehicle.car"]
        got = {o.instance_token: o for o in by[name].obstacles}
        assert kept and all(got[o.instance_token].category == "vehicle.car" for o in kept)
    assert by[LEAD].leader_tokens == by0[LEAD].leader_tokens
    np.testing.assert_allclose(by[LEAD].leader_gap, by0[LEAD].leader_gap, equal_nan=True)
    trucks = [o for s in by0.values() for o in s.obstacles if o.category == "vehicle.truck"]
    noted = [n for s in by.values() for n in s.data_notes if "'robotaxi'" in n]
    assert bool(trucks) == bool(noted)


# --- the cache sees a CAN-bus file edited in place -----------------------------------------------------

def test_a_can_bus_file_edited_in_place_is_read_again(src, tmp_path):
    root = copy(src, tmp_path)
    cache = tmp_path / "cache"
    by, _, _ = load(root, use_cache=True, cache_dir=cache)
    v0 = by[LEAD].ego_v.copy()
    assert by[LEAD].speed_source == "can_bus"
    p = root / "can_bus" / f"{LEAD}_vehicle_monitor.json"
    msgs = json.loads(p.read_text())
    for m in msgs:  # 0.9×: a speed 0.5× the poses' is refused as another unit (test_audit6_datasets)
        m["vehicle_speed"] *= 0.9
    p.write_text(json.dumps(msgs))
    by, _, _ = load(root, use_cache=True, cache_dir=cache)
    np.testing.assert_allclose(by[LEAD].ego_v, 0.9 * v0, rtol=0.02, atol=0.02)


# --- the lane beyond the last pose -------------------------------------------------------------------

class _Map:
    """A map with one lane (x 0 → 20 along +x) and two connectors at its end, the left turn
    listed first (a map's order is arbitrary)."""

    def __init__(self, order):
        straight_lane = {"start_pose": [0.0, 0.0, 0.0], "end_pose": [20.0, 0.0, 0.0], "shape": "LSL",
                         "radius": 999.0, "segment_length": [0.0, 20.0, 0.0]}
        left = {"start_pose": [20.0, 0.0, 0.0], "end_pose": [32.0, 12.0, math.pi / 2], "shape": "LSL",
                "radius": 12.0, "segment_length": [12.0 * math.pi / 2, 0.0, 0.0]}
        ahead = {"start_pose": [20.0, 0.0, 0.0], "end_pose": [45.0, 0.0, 0.0], "shape": "LSL",
                 "radius": 999.0, "segment_length": [0.0, 25.0, 0.0]}
        self.arcline_path_3 = {"lane": [straight_lane], "left": [left], "ahead": [ahead]}
        self.order = order

    def get_closest_lane(self, x, y, radius=5.0):
        return "lane"

    def get_outgoing_lane_ids(self, lane):
        return list(self.order) if lane == "lane" else []


@pytest.mark.parametrize("order", [("left", "ahead"), ("ahead", "left")])
def test_the_path_beyond_the_last_pose_goes_straight_on_whatever_the_maps_order(order):
    """Every connector of a junction starts tangent to the lane: the first listed was taken (a
    left turn as often as straight on), and a leader driving straight was lost off the path."""
    pts = lane_extension(_Map(order), 5.0, 0.0, 0.0)
    assert pts[-1, 0] == pytest.approx(45.0, abs=1.0) and np.abs(pts[:, 1]).max() < 0.5

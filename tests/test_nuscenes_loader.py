"""The devkit loader on malformed input, the CAN-bus fallback and the scene cache."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

import vlmmpc.data.nuscenes as nus
from vlmmpc.data.errors import DatasetNotFoundError, SceneDataError, TableError
from vlmmpc.data.nuscenes import load_scenes, yaw_of

# the small set is generated without images on purpose
pytestmark = pytest.mark.filterwarnings("ignore:.*CAM_FRONT files are missing")


@pytest.fixture()
def copy3(small_synth, tmp_path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(small_synth, dst)
    return dst


def _table(root: Path, name: str) -> list:
    return json.loads((root / "v1.0-mini" / f"{name}.json").read_text())


def _write_table(root: Path, name: str, rows) -> None:
    (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))


def test_loads_three_scenes(copy3, cache_dir):
    scenes = load_scenes(copy3, cache_dir=cache_dir)
    assert [s.name for s in scenes] == [r["name"] for r in _table(copy3, "scene")]
    for s in scenes:
        assert s.speed_source == "can_bus" and s.n_keyframes >= 35
        assert all(im is None for im in s.images)  # generated without images: documented None


def test_missing_dataroot_version_and_table(copy3, tmp_path, cache_dir):
    with pytest.raises(DatasetNotFoundError, match="does not exist.*vlmmpc synth"):
        load_scenes(tmp_path / "nope", cache_dir=cache_dir)
    with pytest.raises(DatasetNotFoundError, match=r"no v1.0-trainval/ folder \(found: v1.0-mini\) — pass --version"):
        load_scenes(copy3, "v1.0-trainval", cache_dir=cache_dir)
    (copy3 / "v1.0-mini" / "visibility.json").unlink()
    with pytest.raises(DatasetNotFoundError, match="visibility.json"):
        load_scenes(copy3, cache_dir=cache_dir)


def test_truncated_json_names_the_file(copy3, cache_dir):
    p = copy3 / "v1.0-mini" / "sample.json"
    p.write_text(p.read_text()[: len(p.read_text()) // 2])
    with pytest.raises(TableError, match=r"sample\.json is not valid JSON.*truncated or corrupt"):
        load_scenes(copy3, cache_dir=cache_dir)


def test_empty_map_table_and_missing_map_png(copy3, cache_dir):
    maps = _table(copy3, "map")
    _write_table(copy3, "map", [])
    with pytest.raises(TableError, match=r"log\.json record .* is in no map's log_tokens in .*map\.json"):
        load_scenes(copy3, cache_dir=cache_dir)
    _write_table(copy3, "map", maps)
    (copy3 / maps[0]["filename"]).unlink()
    with pytest.raises(TableError, match="devkit rejected"):
        load_scenes(copy3, cache_dir=cache_dir)


def test_missing_map_expansion_names_the_file(copy3, cache_dir):
    """No map expansion at all (not downloaded) is a layout error, not a per-scene degradation."""
    for f in (copy3 / "maps" / "expansion").glob("*.json"):
        f.unlink()
    with pytest.raises(DatasetNotFoundError, match=r"maps/expansion/.*\.json is missing.*map-expansion-v1\.3"):
        load_scenes(copy3, cache_dir=cache_dir)


def test_nan_pose_skips_the_scene_with_a_warning(copy3, cache_dir):
    scene0 = _table(copy3, "scene")[0]
    sample = next(s for s in _table(copy3, "sample") if s["token"] == scene0["first_sample_token"])
    sd = next(d for d in _table(copy3, "sample_data")
              if d["sample_token"] == sample["token"] and "LIDAR_TOP" in d["filename"])
    poses = _table(copy3, "ego_pose")
    for p in poses:
        if p["token"] == sd["ego_pose_token"]:
            p["translation"][0] = float("nan")
    _write_table(copy3, "ego_pose", poses)
    with pytest.warns(UserWarning, match=f"skipping {scene0['name']}: ego_pose.json has NaN"):
        scenes = load_scenes(copy3, cache_dir=cache_dir)
    assert scene0["name"] not in [s.name for s in scenes] and len(scenes) == 2
    with pytest.raises(SceneDataError, match="NaN"):
        load_scenes(copy3, cache_dir=cache_dir, use_cache=False, strict=True)


def _drop_cam_front(root: Path, scene_rec: dict, every: int = 1) -> int:
    """Remove the CAM_FRONT sample_data of every ``every``-th keyframe of a scene (the devkit
    then gives those samples no ``data["CAM_FRONT"]``); returns how many were removed."""
    samples = sorted((s for s in _table(root, "sample") if s["scene_token"] == scene_rec["token"]),
                     key=lambda s: s["timestamp"])
    drop = {s["token"] for s in samples[::every]}
    sds = _table(root, "sample_data")
    kept = [d for d in sds if not (d["sample_token"] in drop and "CAM_FRONT" in d["filename"])]
    _write_table(root, "sample_data", kept)
    return len(sds) - len(kept)


def test_scene_without_cam_front_frames_loads_with_no_image(copy3, cache_dir, monkeypatch):
    """SPEC §1: a scene without a CAM_FRONT keyframe is kept (the MPC-only controllers need no
    image), with images None like a scene whose camera files are missing, and it is reported."""
    from vlmmpc.report import relevant_notes, scene_notes

    scene0 = _table(copy3, "scene")[0]
    assert _drop_cam_front(copy3, scene0) > 0
    with pytest.warns(UserWarning, match=f"{scene0['name']}: no camera image: .*no CAM_FRONT keyframe"):
        scenes = load_scenes(copy3, cache_dir=cache_dir)
    assert [s.name for s in scenes] == [r["name"] for r in _table(copy3, "scene")] and scenes.skipped == {}
    sc = scenes[0]
    assert sc.n_keyframes >= 35 and all(im is None for im in sc.images)
    assert len(sc.data_notes) == 1 and "no CAM_FRONT keyframe" in sc.data_notes[0]
    # the same kind of note as a scene whose CAM_FRONT files are missing (the other two here)
    for other in scenes[1:]:
        assert all(im is None for im in other.images)
        assert len(other.data_notes) == 1 and other.data_notes[0].startswith("no camera image")
        assert "download the camera blobs" in other.data_notes[0]
    # reported: manifest/report notes (scene_notes), and at the end of image-based runs only
    assert scene_notes(sc) == list(sc.data_notes)
    assert relevant_notes(scene_notes(sc), uses_images=True) and not relevant_notes(scene_notes(sc), uses_images=False)
    # the cache keeps the scene and its note, and warns again, without the devkit
    monkeypatch.setattr(nus, "open_devkit", lambda *a, **k: pytest.fail("devkit opened on a cached load"))
    with pytest.warns(UserWarning, match=f"{scene0['name']}: no camera image: .*no CAM_FRONT keyframe"):
        again = load_scenes(copy3, cache_dir=cache_dir)
    assert [s.name for s in again] == [s.name for s in scenes] and again[0].data_notes == sc.data_notes
    monkeypatch.undo()
    # strict mode is about scenes that cannot be built; this one can
    with pytest.warns(UserWarning, match="no CAM_FRONT keyframe"):
        assert len(load_scenes(copy3, use_cache=False, strict=True)) == 3


def test_scene_with_some_cam_front_keyframes_missing(copy3, tmp_path):
    """Keyframes without CAM_FRONT sample_data beside keyframes with a file: None only there,
    and a note counting both kinds."""
    scene0 = _table(copy3, "scene")[0]
    n_dropped = _drop_cam_front(copy3, scene0, every=2)
    cam_dir = copy3 / "samples" / "CAM_FRONT"
    cam_dir.mkdir(parents=True, exist_ok=True)
    samples = {s["token"] for s in _table(copy3, "sample") if s["scene_token"] == scene0["token"]}
    listed = [d for d in _table(copy3, "sample_data")
              if d["sample_token"] in samples and "CAM_FRONT" in d["filename"] and d["is_key_frame"]]
    for d in listed[:-1]:  # all but one of the listed files exist
        f = copy3 / d["filename"]
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"\xff\xd8\xff")
    with pytest.warns(UserWarning, match=rf"{scene0['name']}: camera image missing at {n_dropped + 1} of \d+ keyframes"):
        sc = load_scenes(copy3, scene_names=[scene0["name"]], use_cache=False)[0]
    assert sum(im is not None for im in sc.images) == len(listed) - 1
    assert sum(im is None for im in sc.images) == n_dropped + 1
    note = sc.data_notes[0]
    assert f"{n_dropped} not listed: sample_data.json has no CAM_FRONT keyframe" in note
    assert f"1 of the {len(listed)} listed files not under {cam_dir}" in note


def _neutral_descriptions(root: Path) -> None:
    """No tag keyword in any description: an intersection tag can then only come from the map."""
    scenes = _table(root, "scene")
    for r in scenes:
        r["description"] = "Following traffic"
    _write_table(root, "scene", scenes)


def _by_name(scenes) -> dict:
    return {s.name: s for s in scenes}


@pytest.mark.parametrize("how", ["unknown_location", "missing_file", "corrupt_file", "old_version", "no_layer"])
def test_scene_without_its_map_loads_without_map_layers(copy3, tmp_path, cache_dir, monkeypatch, how):
    """One scene whose map expansion cannot be had (a location the loader has no map for, or its
    maps/expansion/<location>.json missing, truncated, of version 1.0 or without a layer) no
    longer aborts the load: the others load as before,
    and it loads without stop lines and without the map's intersection flag, with a warning and a
    data note naming the scene, the location and the file."""
    from vlmmpc.report import relevant_notes, scene_notes

    with warnings.catch_warnings(action="ignore"):
        base = _by_name(load_scenes(copy3, use_cache=False))
    target = next(s for s in base.values() if s.stop_lines)  # the scene to lose its map
    scene_rec = next(r for r in _table(copy3, "scene") if r["name"] == target.name)
    logs = _table(copy3, "log")
    log_rec = next(r for r in logs if r["token"] == scene_rec["log_token"])
    assert sum(r["location"] == log_rec["location"] for r in logs) == 1  # no other scene shares it
    if how == "unknown_location":
        location = "las-vegas-strip"
        log_rec["location"] = location
        _write_table(copy3, "log", logs)
    else:
        location = log_rec["location"]
        f = copy3 / "maps" / "expansion" / f"{location}.json"
        shutil.copyfile(f, tmp_path / "map_backup.json")
        if how == "missing_file":
            f.unlink()
        elif how == "corrupt_file":
            f.write_bytes(f.read_bytes()[:5000])  # an interrupted download
        else:
            m = json.loads(f.read_text())
            if how == "old_version":
                m["version"] = "1.0"
            else:
                m.pop("stop_line")
            f.write_text(json.dumps(m))
    missing = copy3 / "maps" / "expansion" / f"{location}.json"
    why = {"corrupt_file": "is not valid JSON", "old_version": "cannot be read.*outdated map",
           "no_layer": "lacks layer 'stop_line'"}.get(how, "")
    pattern = (rf"{target.name}: no map: .*{location!r}.*{missing}.*{why}.*loaded without map layers — no stop lines"
               rf".*intersection tag from the description only")
    with pytest.warns(UserWarning, match=pattern):
        scenes = load_scenes(copy3, cache_dir=cache_dir)
    assert scenes.skipped == {} and [s.name for s in scenes] == list(base)
    got = _by_name(scenes)
    sc = got[target.name]
    assert sc.stop_lines == () and sc.location == location
    assert sc.tags == target.tags and sc.tags.intersection  # "... at intersection": from the description
    assert sc.n_keyframes == target.n_keyframes and len(sc.obstacles) == len(target.obstacles)
    np.testing.assert_allclose(sc.ego_s, target.ego_s, atol=1e-6)
    map_notes = [n for n in sc.data_notes if n.startswith("no map")]
    assert len(map_notes) == 1 and str(missing) in map_notes[0]
    # the degradation reaches the manifest/report notes and the end-of-run line of every run
    assert map_notes[0] in scene_notes(sc)
    assert map_notes[0] in relevant_notes(scene_notes(sc), uses_images=False)
    for name, s in got.items():  # the other scenes are untouched
        if name != target.name:
            assert s.stop_lines == base[name].stop_lines and s.tags == base[name].tags
            assert not any(n.startswith("no map") for n in s.data_notes)
            np.testing.assert_array_equal(s.path.xy, base[name].path.xy)
    # from the cache: same scenes, same note, warned again, no devkit
    monkeypatch.setattr(nus, "open_devkit", lambda *a, **k: pytest.fail("devkit opened on a cached load"))
    with pytest.warns(UserWarning, match=pattern):
        again = _by_name(load_scenes(copy3, cache_dir=cache_dir))
    assert again[target.name].data_notes == sc.data_notes and again[target.name].stop_lines == ()
    monkeypatch.undo()
    # a subset load that needs the devkit for some scenes keeps the cached notes too
    with pytest.warns(UserWarning, match=pattern):
        sub = load_scenes(copy3, scene_names=[target.name], cache_dir=tmp_path / "cache2")
    assert sub[0].data_notes == sc.data_notes
    if how in ("corrupt_file", "old_version", "no_layer"):
        # repaired in place (the folder's mtime unchanged): the cache must not keep it degraded
        f = copy3 / "maps" / "expansion" / f"{location}.json"
        broken, folder_mtime = f.read_bytes(), f.parent.stat().st_mtime_ns
        f.write_bytes((tmp_path / "map_backup.json").read_bytes())
        assert f.parent.stat().st_mtime_ns == folder_mtime
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            fixed = _by_name(load_scenes(copy3, cache_dir=cache_dir))
        assert not [w for w in seen if "no map" in str(w.message)]
        assert fixed[target.name].stop_lines == target.stop_lines
        assert not any(n.startswith("no map") for n in fixed[target.name].data_notes)
        f.write_bytes(broken)
    # the map's intersection flag is not used for it: with a neutral description and a map that
    # flags every scene an intersection, only the scenes with their map are tagged
    _neutral_descriptions(copy3)
    real = nus._map_layers
    monkeypatch.setattr(nus, "_map_layers", lambda *a, **k: (real(*a, **k)[0], True))
    with warnings.catch_warnings(action="ignore"):
        tagged = _by_name(load_scenes(copy3, use_cache=False))
    assert {n: s.tags.intersection for n, s in tagged.items()} == {n: n != target.name for n in base}


def test_missing_can_bus_falls_back_to_savgol(copy3, cache_dir):
    name = _table(copy3, "scene")[1]["name"]
    (copy3 / "can_bus" / f"{name}_vehicle_monitor.json").unlink()
    scenes = {s.name: s for s in load_scenes(copy3, cache_dir=cache_dir)}
    assert scenes[name].speed_source == "savgol"
    others = [s for n, s in scenes.items() if n != name]
    assert all(s.speed_source == "can_bus" for s in others)
    # the fallback speed is still close to the truth (smooth s(t), not 2-point differences)
    truth = json.loads((copy3 / "synthetic_ground_truth.json").read_text())
    kf = next(s for s in truth["scenes"] if s["name"] == name)["keyframes"]
    assert np.median(np.abs(scenes[name].ego_v - np.array(kf["ego_v"]))) < 0.3
    shutil.rmtree(copy3 / "can_bus")
    scenes = load_scenes(copy3, cache_dir=cache_dir)
    assert all(s.speed_source == "savgol" for s in scenes)


def test_unknown_scene_name(copy3, cache_dir):
    with pytest.raises(DatasetNotFoundError, match="no scene"):
        load_scenes(copy3, scene_names=["scene-9999"], cache_dir=cache_dir)


def test_second_load_comes_from_cache_without_the_devkit(copy3, cache_dir, monkeypatch):
    first = load_scenes(copy3, cache_dir=cache_dir)

    def boom(*a, **k):
        raise AssertionError("the devkit was opened although the cache holds every scene")

    monkeypatch.setattr(nus, "open_devkit", boom)
    second = load_scenes(copy3, cache_dir=cache_dir)
    assert [s.token for s in second] == [s.token for s in first]
    for a, b in zip(first, second):
        for f in ("t", "ego_s", "ego_v", "ego_a", "leader_gap"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert a.leader_tokens == b.leader_tokens and a.stop_lines == b.stop_lines
        assert a.tags == b.tags and len(a.obstacles) == len(b.obstacles)
        np.testing.assert_array_equal(a.path.xy, b.path.xy)
    subset = load_scenes(copy3, scene_names=[first[1].name], cache_dir=cache_dir)
    assert [s.name for s in subset] == [first[1].name]
    # changing a table invalidates the cache: the devkit is needed again
    p = copy3 / "v1.0-mini" / "scene.json"
    p.write_text(p.read_text() + " ")
    with pytest.raises(AssertionError, match="devkit was opened"):
        load_scenes(copy3, cache_dir=cache_dir)


def test_yaw_of_quaternion():
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.9):
        q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        assert yaw_of(q) == pytest.approx(yaw)

"""The devkit loader on malformed input, the CAN-bus fallback and the scene cache."""

from __future__ import annotations

import json
import shutil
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
    with pytest.raises(DatasetNotFoundError, match=r"no v1.0-trainval/ folder \(found: \['v1.0-mini'\]\)"):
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


def test_scene_without_cam_front_frames(copy3, cache_dir):
    scene0 = _table(copy3, "scene")[0]
    samples = {s["token"] for s in _table(copy3, "sample") if s["scene_token"] == scene0["token"]}
    sds = [d for d in _table(copy3, "sample_data")
           if not (d["sample_token"] in samples and "CAM_FRONT" in d["filename"])]
    _write_table(copy3, "sample_data", sds)
    with pytest.warns(UserWarning, match="no CAM_FRONT keyframe"):
        scenes = load_scenes(copy3, cache_dir=cache_dir)
    assert len(scenes) == 2
    # the skip is remembered by the cache and reported again, without the devkit
    with pytest.warns(UserWarning, match="no CAM_FRONT keyframe"):
        assert len(load_scenes(copy3, cache_dir=cache_dir)) == 2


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

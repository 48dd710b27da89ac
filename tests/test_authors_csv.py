"""The authors' CSV loader on their two real nuScenes scenes.

Data: ``shared/data/authors-example-scenes/`` — two nuScenes scenes (Caesar et al., "nuScenes: A
multimodal dataset for autonomous driving", CVPR 2020; CC BY-NC-SA 4.0) as prepared by the
VLM-MPC authors (Keke-Long/VLM-MPC). The data is read in place, never copied into the package.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vlmmpc.data.authors_csv import (
    CSV_NAME,
    AuthorsSceneError,
    authors_front_vehicle_flags,
    authors_stop_lines,
    load_authors_scene,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "authors-example-scenes"
NIGHT = "19640fe4b6894f97b16e0faad51432b4"  # Singapore, night: two leaders, a stop line passed
TRUCK = "28e4134bcd664522907277f1ceec2893"  # Boston, day: a stopped truck ahead
NIGHT_STOP_LINE = "ce48dcb2-f3f3-498f-b149-4a3eca60278a"
TRUCK_ID = "6b679f56d3a9412499fe3a3542629cf6"

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"authors' example scenes absent: {DATA}")


@pytest.fixture(scope="module")
def scenes():
    return {tok: load_authors_scene(DATA / tok) for tok in (NIGHT, TRUCK)}


def _csv(tok: str) -> pd.DataFrame:
    return pd.read_csv(DATA / tok / CSV_NAME, dtype={"vehicle_id": str})


# ------------------------------------------------------------------------------------------
# both scenes


@pytest.mark.parametrize("tok", [NIGHT, TRUCK])
def test_keyframes_and_times(scenes, tok):
    sc = scenes[tok]
    assert sc.token == tok and sc.name == tok and sc.source == "authors_csv"
    assert sc.n_keyframes == 39
    assert sc.t[0] == 0.0
    dt = np.diff(sc.t)
    assert dt.min() > 0.35 and dt.max() < 0.65
    # real timestamps, not the 0.5 s grid of the rounded ``t`` column
    assert np.abs(dt - 0.5).max() > 0.04
    ego_ts = np.sort(_csv(tok).query("vehicle_id == 'ego_vehicle'")["timestamp"].to_numpy())
    assert sc.timestamps_us.dtype == np.int64
    np.testing.assert_allclose(sc.timestamps_us / 1e6, ego_ts, atol=1e-6, rtol=0)


@pytest.mark.parametrize("tok", [NIGHT, TRUCK])
def test_ego_frenet_and_speed(scenes, tok):
    sc = scenes[tok]
    assert np.all(np.diff(sc.ego_s) > -0.05)
    assert sc.ego_s[-1] - sc.ego_s[0] > 20.0  # the ego does drive in both scenes
    assert np.abs(sc.ego_d).max() < 0.5
    assert sc.speed_source == "savgol"
    assert np.all(np.isfinite(sc.ego_v)) and sc.ego_v.min() >= 0.0 and sc.ego_v.max() < 25.0
    # the fitted speed follows the travelled distance over the real keyframe spacing
    raw = np.diff(sc.ego_s) / np.diff(sc.t)
    mid = 0.5 * (sc.ego_v[1:] + sc.ego_v[:-1])
    assert np.median(np.abs(raw - mid)) < 0.3
    # ego yaw comes from the path heading (not in the CSV)
    np.testing.assert_allclose(sc.ego_yaw, sc.path.heading_at(sc.ego_s))


@pytest.mark.parametrize("tok", [NIGHT, TRUCK])
def test_images(scenes, tok):
    sc = scenes[tok]
    assert len(sorted((DATA / tok / "cam_front").glob("frame_*.jpg"))) == 40
    assert len(sc.images) == sc.n_keyframes
    for i, img in enumerate(sc.images):
        assert img is not None and Path(img).is_file()
        assert Path(img).name == f"frame_{i:02d}.jpg"


@pytest.mark.parametrize("tok", [NIGHT, TRUCK])
def test_obstacles_are_the_csv_vehicles(scenes, tok):
    sc = scenes[tok]
    df = _csv(tok)
    ids = set(df["vehicle_id"]) - {"ego_vehicle"}
    assert {ob.instance_token for ob in sc.obstacles} == ids
    for ob in sc.obstacles:
        assert ob.category == "vehicle.car" and ob.length == 4.5 and ob.width == 1.9
        rows = df[df["vehicle_id"] == ob.instance_token].sort_values("timestamp")
        assert len(ob.t) == len(rows)
        # object times are the keyframe times of the ego rows with the same timestamp
        assert np.all(np.isin(np.round(ob.t, 6), np.round(sc.t, 6)))
        np.testing.assert_allclose(ob.t, rows["timestamp"].to_numpy() - sc.timestamps_us[0] / 1e6,
                                   atol=2e-6)
        np.testing.assert_allclose(ob.x, rows["x"].to_numpy())


# ------------------------------------------------------------------------------------------
# the stopped truck


def test_truck_scene_leader_is_the_stopped_truck(scenes):
    sc = scenes[TRUCK]
    ids = [tok for tok in sc.leader_tokens if tok is not None]
    most = max(set(ids), key=ids.count)
    assert ids.count(most) >= 0.8 * sc.n_keyframes
    assert most == TRUCK_ID
    truck = sc.obstacle(most)
    assert np.abs(truck.v).max() < 0.5
    gap = sc.leader_gap[[tok == most for tok in sc.leader_tokens]]
    assert np.all(np.isfinite(gap)) and np.all(gap > 0)
    # the ego closes in from ~40 m and then waits behind it (annotation jitter of a few cm)
    assert gap[0] > 30.0 and gap[-1] < 5.0
    assert np.all(np.diff(gap) < 0.1)
    # with the assumed 4.5 m box, the waiting gap is ~3 m
    assert 2.0 < gap[-1] < 4.0


def test_truck_scene_has_no_stop_line(scenes):
    assert scenes[TRUCK].stop_lines == ()
    assert authors_stop_lines(DATA / TRUCK).empty


# ------------------------------------------------------------------------------------------
# the night scene: leaders with identity, a stop line passed without stopping


def test_night_scene_leaders_have_identity(scenes):
    sc = scenes[NIGHT]
    ids = sc.leader_ids
    assert len(ids) >= 2
    csv_ids = set(_csv(NIGHT)["vehicle_id"]) - {"ego_vehicle"}
    assert set(ids) <= csv_ids
    for i, tok in enumerate(sc.leader_tokens):
        if tok is None:
            assert np.isnan(sc.leader_gap[i])
            continue
        ob = sc.obstacle(tok)
        assert ob.observed_at(sc.t[i]) and sc.leader_gap[i] > 0
        _, d, _, _ = ob.state_at(sc.t[i])
        assert abs(d) - ob.width / 2 < 1.5
    # both leaders are moving vehicles: their speed comes from their own tracks
    for tok in ids:
        assert np.median(sc.obstacle(tok).v) > 2.0


def test_night_scene_stop_line_not_stopped_at_does_not_bind(scenes):
    sc = scenes[NIGHT]
    by_tok = {sl.token: sl for sl in sc.stop_lines}
    assert set(by_tok) == {NIGHT_STOP_LINE}
    sl = by_tok[NIGHT_STOP_LINE]
    assert sl.stop_line_type == "UNKNOWN"
    assert not sl.binds and sl.bind_start is None and sl.bind_end is None
    # the entry edge is bracketed by the last rear-axle pose outside and the first inside
    authors = authors_stop_lines(DATA / NIGHT).set_index("token")
    k = int(authors.loc[NIGHT_STOP_LINE, "first_keyframe"])
    assert k == 22 and int(authors.loc[NIGHT_STOP_LINE, "last_keyframe"]) == 24
    assert sc.ego_s[k - 1] < sl.s <= sc.ego_s[k]
    assert sl.s == pytest.approx(0.5 * (sc.ego_s[k - 1] + sc.ego_s[k]))  # the documented choice
    # the authors' flag agrees here (but is not what decides binding)
    assert authors.loc[NIGHT_STOP_LINE, "need_stop"] == 0.0
    # the logged driver never slowed below the stop speed
    assert sc.ego_v.min() > 2.0


# ------------------------------------------------------------------------------------------
# along-path gap vs the authors' delta_x (ego frame, forward, from the rear axle)


@pytest.mark.parametrize("tok, n_same, tol", [(NIGHT, 5, 0.6), (TRUCK, 39, 1.05)])
def test_leader_gap_vs_authors_delta_x(scenes, tok, n_same, tol):
    """Where the authors flagged the same vehicle as our leader, our bumper gap converted back to
    a centre-to-rear-axle distance along the (curved) path agrees with their ego-frame delta_x.

    Observed: night scene (heading turns 71° → 123°), |diff| ≤ 0.39 m on the 7 common keyframes
    (≤ 0.49 m over all their flags); truck scene, ≤ 0.01 m except keyframe 13, 1.00 m: keyframes
    13 and 14 share the same rounded ``t`` and the authors' delta_x there used keyframe 14's ego
    pose (their 14.76 m equals keyframe 14's 14.77 m; ours is 15.76 m, between 17.14 and 14.77).
    """
    sc = scenes[tok]
    flags = authors_front_vehicle_flags(DATA / tok)
    same = []
    for row in flags.itertuples():
        k = int(row.keyframe)
        if sc.leader_tokens[k] == row.vehicle_id:
            ob = sc.obstacle(row.vehicle_id)
            centre = sc.leader_gap[k] + ob.length / 2 + sc.ego.rear_axle_to_front
            same.append((k, centre - row.delta_x))
    assert len(same) >= n_same
    diff = np.array([d for _, d in same])
    assert np.abs(diff).max() < tol
    assert np.median(np.abs(diff)) < 0.4


def test_truck_scene_authors_delta_x_quirk_at_duplicate_t(scenes):
    sc = scenes[TRUCK]
    ego = _csv(TRUCK).query("vehicle_id == 'ego_vehicle'").sort_values("timestamp")
    assert ego["t"].iloc[13] == ego["t"].iloc[14]  # the rounded t collides
    flags = authors_front_vehicle_flags(DATA / TRUCK).set_index("keyframe")
    ob = sc.obstacle(TRUCK_ID)
    ds = ob.s - sc.ego_s  # the truck is observed at every keyframe
    assert abs(flags.loc[13, "delta_x"] - ds[14]) < 0.05
    assert abs(ds[13] - flags.loc[13, "delta_x"]) > 0.9
    assert ds[12] > ds[13] > ds[14]


def test_authors_front_vehicle_flags(scenes):
    for tok in (NIGHT, TRUCK):
        flags = authors_front_vehicle_flags(DATA / tok)
        assert list(flags.columns[:2]) == ["timestamp", "vehicle_id"]
        raw = _csv(tok)
        assert len(flags) == int((raw["front_vehicle"] == 1).sum())
        assert np.all(np.diff(flags["timestamp"].to_numpy()) >= 0)
        np.testing.assert_allclose(flags["t"], scenes[tok].t[flags["keyframe"]])
    night = authors_front_vehicle_flags(DATA / NIGHT)
    assert set(night["vehicle_id"]) == {"af3ebbf6f2174ca7be9b4bca30047f4b",
                                        "86294702401f436fbe05cdf3709d2333"}


# ------------------------------------------------------------------------------------------
# a synthetic stop at a stop line: the bracketed entry edge makes it bind


def _write_csv(folder: Path, rows: list[dict]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    cols = ["vehicle_id", "timestamp", "t", "x", "y", "delta_x", "delta_y", "front_vehicle",
            "stop_line_token", "stop_line_need_stop"]
    pd.DataFrame(rows, columns=cols).to_csv(folder / CSV_NAME, index=False)
    return folder


def test_synthetic_stop_at_line_binds(tmp_path):
    """Drive, stop with the front bumper at the stop line's entry edge E for 6 s, move off; the
    rear axle (pose origin) enters the polygon 3.8 m later. The line must bind until move-off."""
    E = 60.0
    ts = 1.0e9 + np.arange(40) * 0.5
    tt = ts - ts[0]
    x_stop = E - 3.8
    x = np.empty(40)
    for i, t in enumerate(tt):
        if t <= 4.0:  # 8 m/s, then brake at 4 m/s² to stop at t = 6
            x[i] = (x_stop - 8.0) - 8.0 * (4.0 - t)
        elif t <= 6.0:
            tau = t - 4.0
            x[i] = (x_stop - 8.0) + 8.0 * tau - 2.0 * tau**2
        elif t <= 12.0:
            x[i] = x_stop
        else:
            x[i] = x_stop + 0.75 * (t - 12.0) ** 2  # 1.5 m/s²
    inside = (x >= E) & (x <= E + 4.0)
    rows = []
    for i in range(40):
        rows.append({"vehicle_id": "ego_vehicle", "timestamp": ts[i], "t": np.round(ts[i] * 2) / 2,
                     "x": x[i], "y": 0.0, "delta_x": 0.0, "delta_y": 0.0, "front_vehicle": 0,
                     "stop_line_token": "sl-1" if inside[i] else None,
                     "stop_line_need_stop": 1.0 if inside[i] else None})
    sc = load_authors_scene(_write_csv(tmp_path / "synthetic", rows))
    assert sc.obstacles == () and all(tok is None for tok in sc.leader_tokens)
    assert all(img is None for img in sc.images)
    (sl,) = sc.stop_lines
    s_true = E - x[0]  # the path is the x axis, s = 0 at the first pose
    assert abs(sl.s - s_true) < 1.0
    k = int(np.flatnonzero(inside)[0])
    assert sc.ego_s[k - 1] < sl.s <= sc.ego_s[k]
    assert sl.binds
    assert sl.bind_start == 0.0 and 12.0 < sl.bind_end < 13.0
    assert authors_stop_lines(tmp_path / "synthetic")["need_stop"].tolist() == [1.0]


# ------------------------------------------------------------------------------------------
# bad input


def _copy_scene(tmp_path: Path, tok: str = TRUCK) -> Path:
    dst = tmp_path / tok
    dst.mkdir()
    shutil.copy(DATA / tok / CSV_NAME, dst / CSV_NAME)
    return dst


def test_missing_folder(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(AuthorsSceneError, match="nope"):
        load_authors_scene(missing)


def test_missing_csv(tmp_path):
    folder = _copy_scene(tmp_path)
    (folder / CSV_NAME).unlink()
    with pytest.raises(AuthorsSceneError) as err:
        load_authors_scene(folder)
    assert str(folder / CSV_NAME) in str(err.value)


@pytest.mark.parametrize("column", ["x", "timestamp", "stop_line_token"])
def test_missing_column(tmp_path, column):
    folder = _copy_scene(tmp_path)
    df = pd.read_csv(folder / CSV_NAME)
    df.drop(columns=[column]).to_csv(folder / CSV_NAME, index=False)
    with pytest.raises(AuthorsSceneError) as err:
        load_authors_scene(folder)
    assert str(folder / CSV_NAME) in str(err.value) and repr(column) in str(err.value)


def test_missing_front_vehicle_column_only_matters_for_the_flags(tmp_path):
    folder = _copy_scene(tmp_path)
    df = pd.read_csv(folder / CSV_NAME)
    df.drop(columns=["front_vehicle"]).to_csv(folder / CSV_NAME, index=False)
    assert load_authors_scene(folder).n_keyframes == 39
    with pytest.raises(AuthorsSceneError, match="front_vehicle"):
        authors_front_vehicle_flags(folder)


def test_nan_ego_position(tmp_path):
    folder = _copy_scene(tmp_path)
    df = pd.read_csv(folder / CSV_NAME)
    idx = df.index[df["vehicle_id"] == "ego_vehicle"][5]
    df.loc[idx, "y"] = np.nan
    df.to_csv(folder / CSV_NAME, index=False)
    with pytest.raises(AuthorsSceneError) as err:
        load_authors_scene(folder)
    assert str(folder / CSV_NAME) in str(err.value) and "NaN" in str(err.value)


def test_no_ego_rows(tmp_path):
    folder = _copy_scene(tmp_path)
    df = pd.read_csv(folder / CSV_NAME)
    df[df["vehicle_id"] != "ego_vehicle"].to_csv(folder / CSV_NAME, index=False)
    with pytest.raises(AuthorsSceneError) as err:
        load_authors_scene(folder)
    assert str(folder / CSV_NAME) in str(err.value) and "ego_vehicle" in str(err.value)


def test_object_row_off_keyframe(tmp_path):
    folder = _copy_scene(tmp_path)
    df = pd.read_csv(folder / CSV_NAME)
    idx = df.index[df["vehicle_id"] != "ego_vehicle"][0]
    df.loc[idx, "timestamp"] += 0.2
    df.to_csv(folder / CSV_NAME, index=False)
    with pytest.raises(AuthorsSceneError, match="match no ego keyframe"):
        load_authors_scene(folder)


def test_error_is_a_value_error():
    assert issubclass(AuthorsSceneError, ValueError)


# ------------------------------------------------------------------------------------------
# tags table, images, the authors' front vehicle (issue #10 items 7, 9)

REPO = Path(__file__).resolve().parents[1]
SHIPPED_TABLE = REPO / "configs" / "authors_scenes_tags.csv"


def test_shipped_tags_table_tags_both_scenes():
    from vlmmpc.data.authors_csv import load_authors_dir, read_tags_table

    table = read_tags_table(SHIPPED_TABLE)
    assert set(table) == {NIGHT, TRUCK}
    assert table[NIGHT].tags.cell == (False, True, False) and table[NIGHT].location == "singapore"
    assert table[TRUCK].tags.cell == (False, False, True) and table[TRUCK].location == "boston-seaport"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # tagged scenes with images: nothing to warn about
        loaded = {s.token: s for s in load_authors_dir(DATA, tags_table=SHIPPED_TABLE)}
    assert loaded[NIGHT].tags.night and not loaded[NIGHT].tags.intersection
    assert loaded[TRUCK].tags.intersection and "truck" in loaded[TRUCK].description
    assert all(s.data_notes == () for s in loaded.values())


def test_configs_scenes_authors_points_at_the_shipped_table():
    from vlmmpc.config import ScenesFileConfig, load_config

    cfg = load_config(REPO / "configs" / "scenes_authors.yaml", ScenesFileConfig).scenes
    assert cfg.source == "authors" and (REPO / cfg.tags_table).resolve() == SHIPPED_TABLE.resolve()


def _folder_with(tmp_path: Path, tok: str, *, images: str = "none") -> Path:
    """A copy of a shipped scene folder: ``images`` = none | single | frames."""
    dst = _copy_scene(tmp_path, tok)
    if images == "single":
        shutil.copy(DATA / tok / "cam_front" / "frame_00.jpg", dst / "cam_front_data.png")
    elif images == "frames":
        shutil.copytree(DATA / tok / "cam_front", dst / "cam_front")
    return dst


def test_tags_table_beside_the_scenes_is_found_by_default_and_untagged_scenes_are_reported(tmp_path):
    from vlmmpc.data.authors_csv import load_authors_dir

    root = tmp_path / "mine"
    root.mkdir()
    _folder_with(root, NIGHT, images="frames")
    _folder_with(root, TRUCK, images="frames")
    (root / "scenes.csv").write_text("token,rain,night,intersection,parking_lot,location,description\n"
                                     f"{TRUCK},1,0,1,yes,somewhere,\"wet, with a truck\"\n")
    with pytest.warns(UserWarning, match=f"{NIGHT}: untagged: no row for it in the tags table"):
        loaded = {s.token: s for s in load_authors_dir(root)}
    truck, night = loaded[TRUCK], loaded[NIGHT]
    assert truck.tags.as_dict() == {"rain": True, "night": False, "intersection": True, "parking_lot": True}
    assert truck.location == "somewhere" and truck.description == "wet, with a truck" and truck.data_notes == ()
    assert night.tags.cell == (False, False, False)
    assert len(night.data_notes) == 1 and night.data_notes[0].startswith("untagged")
    # an explicit table wins over the one beside the scenes
    other = tmp_path / "other.csv"
    other.write_text(f"token,rain,night,intersection,parking_lot\n{NIGHT},0,1,0,0\n{TRUCK},0,0,0,0\n")
    loaded = {s.token: s for s in load_authors_dir(root, tags_table=other)}
    assert loaded[NIGHT].tags.night and not loaded[TRUCK].tags.rain


def test_no_tags_table_at_all_is_reported(tmp_path):
    from vlmmpc.data.authors_csv import load_authors_dir

    _folder_with(tmp_path, TRUCK, images="frames")
    with pytest.warns(UserWarning, match="untagged: no tags table"):
        (sc,) = load_authors_dir(tmp_path)
    assert sc.data_notes and "scenes.tags_table" in sc.data_notes[0]


@pytest.mark.parametrize("text, match", [
    ("token,rain,night,intersection\nabc,0,0,0\n", r"missing column\(s\) \['parking_lot'\]"),
    ("token,rain,night,intersection,parking_lot,weather\nabc,0,0,0,0,sun\n", "unknown column"),
    ("token,rain,night,intersection,parking_lot\nabc,0,maybe,0,0\n", "line 2: column 'night'"),
    ("token,rain,night,intersection,parking_lot\nabc,0,,0,0\n", "empty: write 0"),
    ("token,rain,night,intersection,parking_lot\nabc,0,0,0,0\nabc,1,0,0,0\n", "line 3: token abc appears twice"),
])
def test_bad_tags_table_is_one_clear_error(tmp_path, text, match):
    from vlmmpc.data.authors_csv import read_tags_table

    p = tmp_path / "scenes.csv"
    p.write_text(text)
    with pytest.raises(AuthorsSceneError, match=match) as err:
        read_tags_table(p)
    assert str(p) in str(err.value)
    with pytest.raises(AuthorsSceneError, match="not found"):
        read_tags_table(tmp_path / "absent.csv")


def test_single_cam_front_data_png_is_the_image_of_every_keyframe(tmp_path):
    folder = _folder_with(tmp_path, TRUCK, images="single")
    with pytest.warns(UserWarning, match="cam_front_data.png\\) is used for every keyframe"):
        sc = load_authors_scene(folder)
    assert sc.images == (str(folder / "cam_front_data.png"),) * sc.n_keyframes
    assert any("every keyframe" in n for n in sc.data_notes)


def test_a_scene_without_any_image_is_reported(tmp_path):
    folder = _folder_with(tmp_path, TRUCK, images="none")
    with pytest.warns(UserWarning, match="no camera image"):
        sc = load_authors_scene(folder)
    assert all(im is None for im in sc.images) and any("no camera image" in n for n in sc.data_notes)


@pytest.mark.parametrize("tok, want", [(NIGHT, 4.510), (TRUCK, 5.778)])
def test_scene_carries_the_authors_front_vehicle(scenes, tok, want):
    from vlmmpc.data.authors_csv import authors_pet_paper_arrays
    from vlmmpc.metrics import pet_paper

    sc = scenes[tok]
    _, ego_xy, lead_xy = authors_pet_paper_arrays(DATA / tok)
    assert sc.authors_front_xy.shape == (sc.n_keyframes, 2)
    np.testing.assert_array_equal(sc.authors_front_xy, lead_xy)
    np.testing.assert_array_equal(np.column_stack([sc.ego_x, sc.ego_y]), ego_xy)
    assert pet_paper(sc.t, ego_xy, sc.authors_front_xy) == pytest.approx(want, abs=5e-3)

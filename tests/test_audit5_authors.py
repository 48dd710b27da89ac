"""The authors' CSV scenes, fifth audit (2026-12-22): a helper rebuilt both real scenes from the
CSV by its own code (keyframes, path, speed, the flagged car's gap, stop lines, pet_paper: all
agreed) and loaded ≈ 64 edited copies. Wrong before, each test failed: a ``timestamp`` column in
µs overflowed into one time (duration 0, a crash far away), in ms every speed came out 1000× too
small and PET 1000× too large without a word; a scene folder without ``vehs_trj2.csv`` was left
out silently."""

from __future__ import annotations

import shutil
import warnings

import pandas as pd
import pytest

from conftest import AUTHORS_DIR
from vlmmpc.data.authors_csv import AuthorsSceneError, load_authors_dir, load_authors_scene

A, B = "19640fe4b6894f97b16e0faad51432b4", "28e4134bcd664522907277f1ceec2893"
pytestmark = pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="the authors' example scenes are not here")


def _copy(tmp_path, token=A):
    dst = tmp_path / token
    shutil.copytree(AUTHORS_DIR / token, dst)
    return dst


@pytest.mark.parametrize("factor,unit", [(1e6, "µs"), (1e3, "ms")])
def test_timestamps_not_in_seconds_are_refused_naming_the_unit(tmp_path, factor, unit):
    folder = _copy(tmp_path)
    csv = folder / "vehs_trj2.csv"
    df = pd.read_csv(csv)
    df["timestamp"] = (df["timestamp"] * factor).round()
    df.to_csv(csv, index=False)
    with pytest.raises(AuthorsSceneError) as exc:
        load_authors_scene(folder)
    assert "not in seconds" in str(exc.value) and unit in str(exc.value) and "vehs_trj2.csv" in str(exc.value)


def test_relative_timestamps_in_seconds_still_load(tmp_path):
    folder = _copy(tmp_path)
    csv = folder / "vehs_trj2.csv"
    df = pd.read_csv(csv)
    df["timestamp"] -= df["timestamp"].min()
    df.to_csv(csv, index=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = load_authors_scene(folder)
        ref = load_authors_scene(AUTHORS_DIR / A)
    assert sc.duration == pytest.approx(ref.duration, abs=1e-5)
    assert abs(sc.ego_v - ref.ego_v).max() < 1e-6


def test_a_scene_folder_without_its_trajectory_file_is_named(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    _copy(root, A)
    b = _copy(root, B)
    (b / "vehs_trj2.csv").unlink()
    tags = root / "scenes.csv"
    tags.write_text("token,rain,night,intersection,parking_lot\n"
                    f"{A},0,1,0,0\n{B},0,0,0,0\n")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        scenes = load_authors_dir(root)
    msgs = [str(x.message) for x in w]
    assert [s.name for s in scenes] == [A]
    assert any(B in m and "no vehs_trj2.csv" in m for m in msgs), msgs
    assert any(B in m and "no scene folder" in m for m in msgs), msgs

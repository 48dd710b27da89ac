"""`vlmmpc build-memory` when the quality filter drops every scene: a clear error, exit status
non-zero, and no memory file (issue #10 item 10). Scene: one of the authors' real nuScenes scenes
(CC BY-NC-SA 4.0), read in place."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import AUTHORS_DIR
from vlmmpc.calibrate import BuildMemoryConfig, NoUsableSceneError, build_memory
from vlmmpc.cli import app
from vlmmpc.data.authors_csv import load_authors_dir

pytestmark = pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="authors' scenes absent")
TRUCK = "28e4134bcd664522907277f1ceec2893"
# a tiny budget and an impossible quality bar: every scene is dropped
TINY = {"popsize": 2, "maxiter": 1, "max_rmse": 1e-6}


def test_every_scene_dropped_raises_and_writes_no_memory(tmp_path):
    scenes = load_authors_dir(AUTHORS_DIR, tags_table="configs/authors_scenes_tags.csv", names=[TRUCK])
    cfg = BuildMemoryConfig(calibration=TINY, executor={"kind": "serial"})
    with pytest.raises(NoUsableSceneError, match="every scene was dropped") as err:
        build_memory(cfg, tmp_path, scenes=scenes, memory_path=tmp_path / "mem.yaml")
    assert TRUCK in str(err.value) and "max_rmse" in str(err.value)
    assert not (tmp_path / "mem.yaml").exists() and not (tmp_path / "memory.yaml").exists()
    # what was fitted stays on disk for diagnosis
    cal = pd.read_csv(tmp_path / "calibration.csv")
    assert list(cal.scene_token) == [TRUCK] and not cal.kept.any()
    assert err.value.calibration is not None and len(err.value.dropped) == 1


def test_cli_build_memory_with_every_scene_dropped_exits_non_zero(tmp_path):
    out = tmp_path / "mem.yaml"
    res = CliRunner().invoke(app, [
        "build-memory", "--dataroot", str(AUTHORS_DIR), "--out", str(out), "--out-dir", str(tmp_path / "bm"),
        "--set", "scenes.tags_table=configs/authors_scenes_tags.csv", "--set", f"scenes.names=[{TRUCK}]",
        "--set", "calibration.popsize=2", "--set", "calibration.maxiter=1", "--set", "calibration.max_rmse=1e-6",
        "--set", "executor.kind=serial"])
    assert res.exit_code != 0, res.output
    assert "every scene was dropped" in res.output and "no memory was written" in res.output
    assert not out.exists()


def test_a_resumed_calibration_takes_todays_tags(tmp_path):
    import dataclasses

    from vlmmpc.calibrate import calibrate
    from vlmmpc.types import SceneTags

    (scene,) = load_authors_dir(AUTHORS_DIR, tags_table="configs/authors_scenes_tags.csv", names=[TRUCK])
    cfg = BuildMemoryConfig(calibration={"popsize": 2, "maxiter": 1}, executor={"kind": "serial"})
    first = calibrate(cfg, [scene], tmp_path)
    assert not first.rain.iloc[0]
    wet = dataclasses.replace(scene, tags=SceneTags(rain=True, intersection=True))  # the table was edited
    again = calibrate(cfg, [wet], tmp_path)
    assert again.rain.iloc[0] and again.fit_seconds.iloc[0] == first.fit_seconds.iloc[0]  # resumed, retagged


def test_untagged_scenes_are_fitted_but_counted_in_no_cell(tmp_path):
    """Without a row in the tags table a scene's cell is unknown (SPEC §1): its fit is listed in
    calibration.csv (tagged false) and it is dropped from the statistics with that reason — not
    counted as a clear-day, non-intersection scene of cell 000."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the loader's "untagged" warning
        untagged = load_authors_dir(AUTHORS_DIR, tags_table=None)
    tagged = load_authors_dir(AUTHORS_DIR, tags_table="configs/authors_scenes_tags.csv")
    cfg = BuildMemoryConfig(calibration={"popsize": 2, "maxiter": 1, "max_rmse": 100.0}, executor={"kind": "serial"})
    with pytest.raises(NoUsableSceneError, match="untagged") as err:
        build_memory(cfg, tmp_path / "a", scenes=untagged)
    cal = pd.read_csv(tmp_path / "a" / "calibration.csv")
    assert len(cal) == 2 and not cal.tagged.any() and not cal.kept.any()
    assert cal.drop_reason.str.startswith("untagged").all() and "tags_table" in str(err.value)
    from vlmmpc.calibrate import calibrate

    cal = calibrate(cfg, tagged, tmp_path / "b")  # the same scenes with their tags: judged on their fits
    assert cal.tagged.all() and not cal.drop_reason.str.startswith("untagged").any()
    assert list(cal.kept) == [d == "" for d in cal.drop_reason]

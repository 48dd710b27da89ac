"""The real CLI end to end: synth → scenes (table, JSON, plots), authors' scenes, errors."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from conftest import AUTHORS_DIR
from vlmmpc.cli import app

runner = CliRunner()


def test_help_on_every_command():
    for args in ([], ["synth"], ["scenes"]):
        res = runner.invoke(app, [*args, "--help"])
        assert res.exit_code == 0 and "Usage" in res.output


def test_synth_then_scenes_json_and_plot(tmp_path):
    root = tmp_path / "syn"
    res = runner.invoke(app, ["synth", "--out", str(root), "--scenes", "2", "--seed", "1"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["scenes", "--dataroot", str(root), "--version", "v1.0-mini", "--json",
                              "--plot", str(tmp_path / "fig"),
                              "--set", f"scenes.cache_dir={tmp_path / 'cache'}"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout[res.stdout.index("["):])
    assert [r["name"] for r in rows] == ["scene-0061", "scene-0103"]
    assert rows[0]["leaders"] == 1 and rows[0]["images"] == rows[0]["keyframes"]
    assert rows[1]["leaders"] == 2  # the cut-in changes the leader
    pngs = sorted((tmp_path / "fig").glob("*.png"))
    assert [p.stem for p in pngs] == ["scene-0061", "scene-0103"]
    assert all(p.stat().st_size > 20_000 for p in pngs)
    res = runner.invoke(app, ["scenes", "--dataroot", str(root), "--set",
                              f"scenes.cache_dir={tmp_path / 'cache'}"])
    assert res.exit_code == 0 and "scene-0103" in res.stdout and "tags" in res.stdout
    # a `vlmmpc synth` folder is what `vlmmpc run --dataroot` calls it: synthetic (was nuscenes here)
    assert "2 scenes (synthetic)" in res.stdout


@pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="authors' scenes absent")
def test_scenes_on_the_authors_folders(tmp_path):
    # tags come from the table that configs/scenes_authors.yaml names (the shared folder is
    # read-only, so the repository ships it); without one the scenes are loaded untagged, loudly
    res = runner.invoke(app, ["scenes", "--dataroot", str(AUTHORS_DIR), "--json"])
    assert res.exit_code == 0, res.output
    assert "untagged" in res.stderr
    res = runner.invoke(app, ["scenes", "--config", "configs/scenes_authors.yaml", "--dataroot", str(AUTHORS_DIR),
                              "--json"])
    assert res.exit_code == 0, res.output
    assert "untagged" not in res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout[res.stdout.index("["):])}
    assert rows["28e4134bcd664522907277f1ceec2893"]["intersection"] is True
    assert rows["19640fe4b6894f97b16e0faad51432b4"]["night"] is True
    assert rows["19640fe4b6894f97b16e0faad51432b4"]["stop_lines"] == 1


def test_bad_input_is_one_clear_message(tmp_path):
    res = runner.invoke(app, ["scenes", "--dataroot", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "does not exist" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["scenes", "--set", "scenes.bogus=1"])
    assert res.exit_code == 2 and "scenes.bogus: unknown key" in res.output
    res = runner.invoke(app, ["synth", "--out", str(tmp_path / "x"), "--scenes", "100000", "--no-images"])
    assert res.exit_code == 2 and "at most" in res.output

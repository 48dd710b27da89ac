"""`vlmmpc run` on the authors' two real scenes (nuScenes, CC BY-NC-SA 4.0, read in place from
``shared/data/authors-example-scenes``): the logged drive's ``pet_paper`` in metrics.csv is the
authors' own number (their flagged front vehicle and formula; SPEC §7–8, issue #10 item 7), and
the tags come from the shipped table (item 9)."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from conftest import AUTHORS_DIR
from vlmmpc.config import load_config
from vlmmpc.experiment import RunConfig, run_experiment

REPO = Path(__file__).resolve().parents[1]
NIGHT = "19640fe4b6894f97b16e0faad51432b4"
TRUCK = "28e4134bcd664522907277f1ceec2893"

pytestmark = pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="authors' scenes absent")


def _cfg(**scenes) -> RunConfig:
    cfg = load_config(REPO / "configs" / "scenes_authors.yaml", RunConfig,
                      [f"scenes.dataroot={AUTHORS_DIR}",
                       f"scenes.tags_table={REPO / 'configs' / 'authors_scenes_tags.csv'}",
                       "controllers=[{name: real_world}, {name: mpc}]", "mpc.backend=qpoases"])
    return cfg.model_copy(update={"scenes": cfg.scenes.model_copy(update=scenes)}) if scenes else cfg


@pytest.fixture(scope="module")
def authors_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("authors_run")
    df = run_experiment(_cfg(), out)
    return out, df


def test_logged_pet_paper_in_the_run_is_the_authors_number(authors_run):
    out, df = authors_run
    m = pd.read_csv(out / "metrics.csv").set_index(["scene_name", "controller"])
    assert m.loc[(NIGHT, "real_world"), "pet_paper"] == pytest.approx(4.510, abs=5e-3)
    assert m.loc[(TRUCK, "real_world"), "pet_paper"] == pytest.approx(5.778, abs=5e-3)
    # simulated runs keep their own leader choice (the authors' flags describe the logged ego)
    assert m.loc[(NIGHT, "mpc"), "pet_paper"] > 0 and m.loc[(TRUCK, "mpc"), "pet_paper"] > 0


def test_the_run_takes_the_tags_from_the_shipped_table(authors_run):
    out, _ = authors_run
    m = pd.read_csv(out / "metrics.csv").set_index(["scene_name", "controller"])
    assert bool(m.loc[(NIGHT, "real_world"), "night"]) and not bool(m.loc[(NIGHT, "real_world"), "intersection"])
    assert bool(m.loc[(TRUCK, "real_world"), "intersection"])
    man = json.loads((out / "manifest.json").read_text())
    assert all(not s.get("notes") for s in man["scenes"])
    assert "untagged" not in (out / "report.md").read_text()


def test_untagged_and_single_image_scenes_are_reported_by_the_run(tmp_path):
    import shutil

    from typer.testing import CliRunner

    from vlmmpc.cli import app

    root = tmp_path / "scenes"
    folder = root / TRUCK
    folder.mkdir(parents=True)
    shutil.copy(AUTHORS_DIR / TRUCK / "vehs_trj2.csv", folder / "vehs_trj2.csv")
    shutil.copy(AUTHORS_DIR / TRUCK / "cam_front" / "frame_00.jpg", folder / "cam_front_data.png")
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(out),
                                   "--set", "scenes.source=authors", "--set", f"scenes.dataroot={root}",
                                   "--set", "controllers=[{name: real_world}]"])
    assert res.exit_code == 0, res.output
    assert "untagged" in res.stderr and "cam_front_data.png" in res.stderr  # terminal
    assert "1 scene(s) with data notes" in res.stderr
    (sc,) = json.loads((out / "manifest.json").read_text())["scenes"]  # manifest
    assert any(n.startswith("untagged") for n in sc["notes"]) and any("every keyframe" in n for n in sc["notes"])
    head = "\n".join((out / "report.md").read_text().splitlines()[:6])  # report's first lines
    assert f"scene `{TRUCK}`: untagged" in head
    # no controller of this run looks at the camera: the image note stays in the manifest only
    assert "cam_front_data.png" not in head
    from vlmmpc.report import headline_lines

    man = json.loads((out / "manifest.json").read_text())
    man["config"]["controllers"].append({"name": "vlm_mpc"})
    lines = "\n".join(headline_lines(pd.read_csv(out / "metrics.csv"), out, man))
    assert "untagged" in lines and "cam_front_data.png" in lines


def test_editing_the_tags_table_reruns_the_results_it_changes(tmp_path):
    """The table is user-editable: a resumed run must not keep results computed under the old
    tags (the tags choose the memory cell, so the MPC's θ̄)."""
    import shutil

    root = tmp_path / "scenes"
    for tok in (NIGHT, TRUCK):
        (root / tok).mkdir(parents=True)
        shutil.copy(AUTHORS_DIR / tok / "vehs_trj2.csv", root / tok / "vehs_trj2.csv")
        shutil.copytree(AUTHORS_DIR / tok / "cam_front", root / tok / "cam_front")
    table = root / "scenes.csv"
    header = "token,rain,night,intersection,parking_lot\n"
    table.write_text(header + f"{NIGHT},0,1,0,0\n{TRUCK},0,0,1,0\n")
    cfg = _cfg(dataroot=root, tags_table=None)
    out = tmp_path / "run"
    run_experiment(cfg, out)
    first = pd.read_csv(out / "metrics.csv").set_index(["scene_name", "controller"])
    table.write_text(header + f"{NIGHT},0,1,0,0\n{TRUCK},1,0,1,0\n")  # the truck scene: rain after all
    run_experiment(cfg, out)
    m = pd.read_csv(out / "metrics.csv").set_index(["scene_name", "controller"])
    assert bool(m.loc[(TRUCK, "mpc"), "rain"]) and bool(m.loc[(TRUCK, "real_world"), "rain"])
    tr = pd.read_parquet(out / "trajectories" / f"{TRUCK}__mpc.parquet")
    from vlmmpc.memory import ReferenceMemory

    assert tr["v_d"].iloc[0] == ReferenceMemory.load(cfg.memory).lookup((True, False, True)).v_d
    # the untouched scene is resumed, not recomputed
    assert m.loc[(NIGHT, "mpc"), "wall_s"] == first.loc[(NIGHT, "mpc"), "wall_s"]

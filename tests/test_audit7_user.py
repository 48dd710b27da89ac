"""A first-time user's mistakes (seventh audit, 2026-12-25): CLI paths that destroy data, give a
wrong hint, ignore an impossible setting, or print a wrong value. Each test failed on the code at
97c14ff for the defect its docstring names and passes since its fix."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from vlmmpc.cli import app
from vlmmpc.config import ConfigError, load_config
from vlmmpc.data.synthetic import GROUND_TRUTH_FILE

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
MPC_CONFIG = ROOT / "configs" / "mpc.yaml"
pytestmark = pytest.mark.filterwarnings("ignore:.*CAM_FRONT files are missing")


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture()
def nuscenes_copy(small_synth, tmp_path) -> Path:
    """A folder in the nuScenes layout that `vlmmpc synth` did not write (no ground-truth file):
    what the loader and `--dataroot` treat as a user's nuScenes copy."""
    nus = tmp_path / "nuscenes"
    shutil.copytree(small_synth, nus)
    (nus / GROUND_TRUTH_FILE).unlink()
    return nus


def test_synth_does_not_overwrite_a_nuscenes_copy(nuscenes_copy):
    """`vlmmpc synth --out DIR` on a nuScenes copy (a folder it did not write) silently replaced
    its metadata tables, its map-expansion files (maps/expansion/boston-seaport.json, … — the real
    nuScenes names) and its CAN-bus files of scene-0061/0103 (real nuScenes scene names) with
    synthetic ones, exit 0. The project can tell the two apart (the ground-truth file, as
    `--dataroot` does): expected a refusal (exit 2) naming the folder, and nothing changed."""
    before = _digest(nuscenes_copy)
    res = runner.invoke(app, ["synth", "--out", str(nuscenes_copy), "--scenes", "1", "--no-images"])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and str(nuscenes_copy) in " ".join(res.output.split())
    assert _digest(nuscenes_copy) == before


def test_a_nuscenes_dataroot_given_by_set_or_config_is_not_told_to_run_synth_into_it(nuscenes_copy, tmp_path):
    """`--set scenes.dataroot=DIR` (or `dataroot:` in the user's config, whose `source:` defaults
    to synthetic) on a nuScenes copy with another version folder said "… holds no synthetic
    dataset — generate one there with `vlmmpc synth --out DIR …`": the third audit fixed this for
    `--dataroot` only. Following that hint overwrites the copy (test above). Expected: the
    message of a nuScenes copy (the version folders found), never `vlmmpc synth --out DIR`."""
    cfg = tmp_path / "mine.yaml"
    cfg.write_text(yaml.safe_dump({"name": "mine", "scenes": {"dataroot": str(nuscenes_copy),
                                                              "version": "v1.0-trainval"},
                                   "controllers": [{"name": "mpc"}]}))
    for args in (["--config", str(MPC_CONFIG), "--set", f"scenes.dataroot={nuscenes_copy}",
                  "--set", "scenes.version=v1.0-trainval"],
                 ["--config", str(cfg)]):
        res = runner.invoke(app, ["run", *args, "--out", str(tmp_path / "run")])
        text = " ".join(res.output.split())
        assert res.exit_code == 2 and "Traceback" not in res.output, text
        assert "v1.0-mini" in text, text  # the version folder it has
        assert f"vlmmpc synth --out {nuscenes_copy}" not in text, text


def test_build_memory_default_config_is_found_from_any_directory(small_synth, tmp_path, monkeypatch):
    """`vlmmpc build-memory` defaults to `--config configs/build_memory.yaml` relative to the
    current directory: from anywhere but the repository root (or after a non-editable install)
    the documented default fails with "config file configs/build_memory.yaml does not exist" (and
    suggests package:configs/mpc.yaml, a run config). The shipped config exists as
    `package:configs/build_memory.yaml`, as `run`'s examples do; expected it to be used, so the
    command gets as far as the scene selection."""
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["build-memory", "--dataroot", str(small_synth), "--out-dir", str(tmp_path / "m"),
                              "--set", "scenes.names=[scene-9999]"])
    text = " ".join(res.output.split())
    assert "does not exist" not in text, text
    assert res.exit_code == 2 and "scene-9999" in text, text


@pytest.mark.parametrize("item", ["mpc.tau=inf", "mpc.d0=inf", "mpc.rho=inf", "mpc.u_min=-inf",
                                  "mpc.d_min=nan", "mpc.rho_gap=nan", "mpc.rho_gap=-100"])
def test_impossible_mpc_values_are_refused(item):
    """NaN is refused for the bounded keys, but ±inf passes `gt=0`/`ge=0`, and `mpc.d_min` /
    `mpc.rho_gap` have no check at all. Each ran to exit 0 with nonsense: tau=inf (no engine
    response) collides with RMS^a 0.03; d0=inf and rho=inf fail every MPC step (194 of 194, the
    fallback drives); rho_gap=-100 (a negative slack weight, a non-convex QP) fails 391 of 391
    IPOPT steps; d_min=nan is ignored by daqp and fails every IPOPT step. Expected ConfigError
    naming the key, as for tau=nan."""
    with pytest.raises(ConfigError, match=item.split("=")[0].replace(".", r"\.")):
        load_config(MPC_CONFIG, __import__("vlmmpc.experiment", fromlist=["RunConfig"]).RunConfig, [item])


@pytest.fixture(scope="module")
def one_scene_run(small_synth, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("one")
    res = runner.invoke(app, ["run", "--config", str(MPC_CONFIG), "--dataroot", str(small_synth), "--out", str(out),
                              "--set", "scenes.names=[scene-0061]"])
    assert res.exit_code == 0, res.output
    return out


def test_report_of_an_interrupted_run_prints_no_none_duration(one_scene_run, tmp_path):
    """An interrupted run's manifest has no `wall_s`: `vlmmpc report` on it wrote
    "started 2026-…, None s" in report.md's first line. Expected no "None" (leave the duration
    out, or say the run was interrupted)."""
    run = tmp_path / "run"
    shutil.copytree(one_scene_run, run)
    man = json.loads((run / "manifest.json").read_text())
    man.pop("wall_s", None)
    man.update(status="interrupted", error="KeyboardInterrupt")
    (run / "manifest.json").write_text(json.dumps(man))
    res = runner.invoke(app, ["report", str(run), "--scenes", "0"])
    assert res.exit_code == 0, res.output
    head = (run / "report.md").read_text().splitlines()[:4]
    assert not any("None s" in line for line in head), head


def test_build_memory_terminal_names_parameters_no_scene_identifies(small_synth, tmp_path):
    """build-memory on a scene that never drives free prints v_d (0.58 m/s on scene-0061 of the
    seed-3 set, here whatever the optimiser left) in all eight cells like a fitted value; only the
    memory file says `identified_by_no_scene: v_d: … the loss is flat in it`. A run with such a
    memory then crawls at that v_d on every free road (progress 0.18 on a free-road scene) without
    a word. Expected: the terminal names each parameter no kept scene identifies."""
    out = tmp_path / "m"
    res = runner.invoke(app, ["build-memory", "--config", str(ROOT / "configs" / "build_memory.yaml"),
                              "--dataroot", str(small_synth), "--out-dir", str(out),
                              "--set", "scenes.names=[scene-0061]", "--set", "executor.kind=serial"])
    assert res.exit_code == 0, res.output
    meta = yaml.safe_load((out / "memory.yaml").read_text())
    unidentified = list(meta.get("identified_by_no_scene") or {})
    assert unidentified, "precondition: scene-0061 leaves some parameter unidentified"
    lines = [ln for ln in res.output.splitlines() if "identif" in ln and not ln.startswith("dropped")]
    for p in unidentified:
        assert any(re.search(rf"\b{re.escape(p)}\b", ln) for ln in lines), (p, res.output)


def test_synth_replaces_another_synthetic_set_only_with_force(tmp_path):
    """A synthetic set in --out is replaced by one of other settings only with --force (the
    docs' 303-scene command overwrote the 16-scene set there without a word); regenerating the
    same settings (byte-identical) needs none, and a nuScenes copy is refused even with --force."""
    out = tmp_path / "set"
    assert runner.invoke(app, ["synth", "--out", str(out), "--scenes", "1", "--no-images"]).exit_code == 0
    before = _digest(out)
    res = runner.invoke(app, ["synth", "--out", str(out), "--scenes", "2", "--no-images"])
    text = " ".join(res.output.split())
    assert res.exit_code == 2 and "another synthetic set (1 scenes, seed 0" in text and "--force" in text, text
    assert _digest(out) == before
    assert runner.invoke(app, ["synth", "--out", str(out), "--scenes", "1", "--no-images"]).exit_code == 0
    assert _digest(out) == before  # same settings: the same bytes
    assert runner.invoke(app, ["synth", "--out", str(out), "--scenes", "2", "--no-images", "--force"]).exit_code == 0
    assert len(json.loads((out / GROUND_TRUTH_FILE).read_text())["scenes"]) == 2
    (out / GROUND_TRUTH_FILE).unlink()  # now a nuScenes-format folder synth did not write
    res = runner.invoke(app, ["synth", "--out", str(out), "--scenes", "2", "--no-images", "--force"])
    assert res.exit_code == 2 and "did not write" in " ".join(res.output.split())


def test_an_empty_config_file_is_refused(tmp_path):
    """A zero-byte config (a failed save) ran every default (real_world + mpc, name `run`) and
    exited 0."""
    cfg = tmp_path / "empty.yaml"
    cfg.write_text("# nothing yet\n")
    res = runner.invoke(app, ["run", "--config", str(cfg), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "is empty" in " ".join(res.output.split()), res.output
    from vlmmpc.experiment import RunConfig

    with pytest.raises(ConfigError, match="is empty"):
        load_config(cfg, RunConfig)


def test_a_run_whose_mpc_mostly_failed_says_so(capsys):
    """A run whose MPC failed at every step (the fallback drove) exited 0 with only a count in
    the solver-failures column; the end-of-run warnings name the controller and the share."""
    import pandas as pd
    from rich.console import Console

    from vlmmpc import cli
    from vlmmpc.experiment import RunConfig

    df = pd.DataFrame({"scene_name": ["a", "a", "b", "b"], "controller": ["real_world", "mpc"] * 2,
                       "solver_failures": [0, 194, 0, 3], "n_steps": [195, 195, 195, 195]})
    old = cli.console
    cli.console = Console(width=200, force_terminal=False)
    try:
        cli._end_of_run_warnings(df, Path("/nonexistent"), [], RunConfig())
    finally:
        cli.console = old
    out = " ".join(capsys.readouterr().out.split())
    assert "mpc: the MPC failed at 197 of 390 control steps" in out and "real_world:" not in out, out


def test_a_run_that_fails_before_writing_leaves_no_empty_out_folder(tmp_path):
    """A run that failed on a data error (a dataroot that does not exist) left its new, empty --out
    behind; an --out that existed before is kept."""
    out = tmp_path / "new-run"
    args = ["run", "--config", str(MPC_CONFIG), "--out", str(out), "--set", f"scenes.dataroot={tmp_path / 'nope'}"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and not out.exists(), res.output
    out.mkdir()
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and out.is_dir()


def test_drawing_the_scene_cards_shows_progress(small_synth, tmp_path):
    """`vlmmpc report --scenes all` drew every card without a word (minutes at 303 scenes × 7
    controllers), as did the end of `vlmmpc run`: both show a "drawing scene cards" progress."""
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", "--config", str(MPC_CONFIG), "--out", str(out), "--dataroot", str(small_synth),
                              "--set", "scenes.names=[scene-0061]"])
    assert res.exit_code == 0, res.output
    assert "drawing scene cards" in res.output
    res = runner.invoke(app, ["report", str(out), "--scenes", "all"])
    assert res.exit_code == 0 and "drawing scene cards: 2/2" in res.output, res.output

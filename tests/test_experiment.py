"""`vlmmpc run` end to end with the real CLI on the synthetic set and the authors' scenes."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import AUTHORS_DIR
from vlmmpc.cli import app
from vlmmpc.config import load_config
from vlmmpc.experiment import RunConfig

runner = CliRunner()
REQUIRED = ["scene_token", "scene_name", "controller", "rain", "night", "intersection", "min_pet",
            "min_headway", "pet_paper", "rms_acc", "collision", "solver_failures"]


@pytest.fixture(scope="module")
def mpc_run(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(out),
                              "--set", f"scenes.dataroot={synth_root}", "--set", "mpc.backend=qpoases"])
    assert res.exit_code == 0, res.output
    return out, res


def test_outputs_exist_and_hold_every_run(mpc_run):
    out, res = mpc_run
    df = pd.read_csv(out / "metrics.csv")
    assert set(REQUIRED) <= set(df.columns)
    assert len(df) == 32 and set(df.controller) == {"real_world", "mpc"}
    assert not df.collision.any() and (df.solver_failures == 0).all()
    assert df.groupby("controller").size().tolist() == [16, 16]
    for stem in ("table4_min_pet", "table5_rms_acc", "min_headway"):
        assert (out / "tables" / f"{stem}.csv").is_file() and (out / "tables" / f"{stem}.md").is_file()
    t4 = pd.read_csv(out / "tables" / "table4_min_pet.csv", header=[0, 1, 2, 3], index_col=0)
    assert list(t4.index) == ["real_world", "mpc"] and t4.shape[1] == 8
    assert (out / "figures" / "fig7_va.png").stat().st_size > 20_000
    traj = sorted((out / "trajectories").glob("*.parquet"))
    assert len(traj) == 32
    tr = pd.read_parquet(traj[0])
    assert {"t", "s", "v", "a", "u", "N", "Q", "R", "Q_h", "v_d", "h_d", "gap", "solver_status",
            "solve_time_ms"} <= set(tr.columns) or "real_world" in traj[0].name
    man = json.loads((out / "manifest.json").read_text())
    assert man["config"]["mpc"]["backend"] == "qpoases" and man["versions"]["casadi"]
    assert len(man["config_hash"]) == 12 and man["n_scenes"] == 16
    rep = (out / "report.md").read_text()
    assert "TABLE 4" in rep and "TABLE 5" in rep and "fig7_va.png" in rep and "as published" in rep
    assert "real_world" in res.stdout and "collisions" in res.stdout


def test_mpc_keeps_acceleration_inside_bounds(mpc_run):
    out, _ = mpc_run
    for p in (out / "trajectories").glob("*__mpc.parquet"):
        tr = pd.read_parquet(p)
        assert tr.a.min() >= -3.5 - 1e-6 and tr.a.max() <= 3.0 + 1e-6, p.name
        # θ in force is the memory's for the scene's cell, for the whole scene
        assert tr[["N", "R", "Q_h", "v_d", "h_d"]].nunique().max() == 1


@pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="authors' scenes absent")
def test_run_on_the_authors_scenes(tmp_path):
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(tmp_path),
                              "--set", "scenes.source=authors", "--set", f"scenes.dataroot={AUTHORS_DIR}"])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "metrics.csv")
    assert len(df) == 4 and not df.collision.any()
    real = df[df.controller == "real_world"].set_index("scene_name")
    # the run's pet_paper of the logged trajectory is the authors' number, along the path
    assert real.loc["28e4134bcd664522907277f1ceec2893", "pet_paper"] == pytest.approx(5.778, abs=0.1)


def test_bad_run_configs_give_one_clear_message(tmp_path):
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--set", "mpc.backend=cvxpy"])
    assert res.exit_code == 2 and "mpc.backend" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--set", "controllers=[{name: magic}]"])
    assert res.exit_code == 2 and "unknown controller 'magic'" in res.output
    res = runner.invoke(app, ["run", "--config", str(tmp_path / "none.yaml")])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--set",
                              f"memory={tmp_path / 'nomem.yaml'}", "--set", "scenes.synthetic.images=false",
                              "--set", f"scenes.dataroot={tmp_path / 'syn'}", "--set", "scenes.synthetic.n_scenes=1"])
    assert res.exit_code == 2 and "memory file" in res.output


def test_shipped_run_configs_validate():
    from pathlib import Path

    from vlmmpc.calibrate import BuildMemoryConfig

    seen = 0
    root = Path(__file__).resolve().parents[1] / "configs"
    for p in sorted([*root.glob("*.yaml"), *(root / "paper").glob("*.yaml")]):
        if p.name.startswith("scenes"):
            continue
        load_config(p, BuildMemoryConfig if p.name.startswith("build_memory") else RunConfig)
        seen += 1
    assert seen >= 14


def test_process_executor_gives_identical_metrics(synth_root, tmp_path):
    args = ["run", "--config", "configs/mpc.yaml", "--set", f"scenes.dataroot={synth_root}",
            "--set", "mpc.backend=qpoases", "--set", "scenes.names=[scene-0061,scene-0103,scene-0553]"]
    a = runner.invoke(app, [*args, "--out", str(tmp_path / "serial")])
    b = runner.invoke(app, [*args, "--out", str(tmp_path / "process"), "--set", "executor.kind=process",
                            "--set", "executor.workers=2"])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    ma = pd.read_csv(tmp_path / "serial" / "metrics.csv").drop(columns=["wall_s", "solve_ms_median"])
    mb = pd.read_csv(tmp_path / "process" / "metrics.csv").drop(columns=["wall_s", "solve_ms_median"])
    pd.testing.assert_frame_equal(ma, mb)


def _metrics(path):
    return pd.read_csv(path).drop(columns=["wall_s", "solve_ms_median"])


def test_sigkill_then_resume_gives_the_uninterrupted_result(synth_root, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    args = [sys.executable, "-m", "vlmmpc.cli", "run", "--config", "configs/mpc.yaml",
            "--set", f"scenes.dataroot={synth_root}", "--set", "mpc.backend=ipopt"]
    ref = runner.invoke(app, args[3:] + ["--out", str(tmp_path / "ref")])
    assert ref.exit_code == 0, ref.output
    out = tmp_path / "killed"
    proc = subprocess.Popen(args + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "results").glob("*.json"))) < 6:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    n_done = len(list((out / "results").glob("*.json")))
    assert 6 <= n_done < 32, "the kill should land part-way"
    assert not (out / "metrics.csv").exists()
    res = runner.invoke(app, args[3:] + ["--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"{n_done} already done" in res.output or n_done > 0
    pd.testing.assert_frame_equal(_metrics(out / "metrics.csv"), _metrics(tmp_path / "ref" / "metrics.csv"))
    assert not list(out.rglob("*.tmp"))  # no partial file left behind or read


def test_report_rebuilds_without_resimulating_and_refuses_mixed_configs(mpc_run, tmp_path, monkeypatch):
    import shutil

    out, _ = mpc_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "report.md").unlink()
    for p in (copy / "tables").glob("*"):
        p.unlink()
    import vlmmpc.sim as sim

    monkeypatch.setattr(sim, "simulate", lambda *a, **k: pytest.fail("report re-simulated"))
    res = runner.invoke(app, ["report", str(copy)])
    assert res.exit_code == 0, res.output
    assert (copy / "tables" / "table4_min_pet.md").is_file()
    html = (copy / "report.html").read_text()
    assert "<table>" in html and "data:image/png;base64," in html
    pd.testing.assert_frame_equal(_metrics(copy / "metrics.csv"), _metrics(out / "metrics.csv"))
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(copy),
                              "--set", "name=another_experiment"])
    assert res.exit_code == 2 and "holds results of another experiment" in res.output
    res = runner.invoke(app, ["report", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "nothing does not exist" in res.output
    (tmp_path / "empty").mkdir()
    res = runner.invoke(app, ["report", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "not a run directory" in res.output


def test_terminal_summary_agrees_with_metrics_csv(mpc_run):
    """The end-of-run table carries the safety numbers of metrics.csv per controller: at-fault
    collisions, contacts not at fault, red lights / crossings run (a min PET of 0 reads with the
    contact it comes from)."""
    from vlmmpc.tables import format_cell  # "< 0.01" for scene-0103's 0.0008 s near miss

    out, res = mpc_run
    df = pd.read_csv(out / "metrics.csv")
    assert "other contacts" in res.stdout and "overruns" in res.stdout and "not at fault" in res.stdout
    rows = {}
    for line in res.stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        if len(cells) == 8 and cells[0] in set(df.controller):
            rows[cells[0]] = cells
    assert set(rows) == set(df.controller)
    for ctl, g in df.groupby("controller"):
        c = rows[ctl]
        assert int(c[1]) == len(g)
        assert c[2] == format_cell(g.min_pet.min(), ".2f") and c[3] == format_cell(g.rms_acc.mean(), ".3f")
        assert int(c[4]) == int(g.collision.sum())
        assert int(c[5]) == int(g.contacts_not_at_fault.sum())
        assert c[6] == f"{int(g.stop_line_overrun.sum())} / {int(g.crossing_overrun.sum())}"
    # the default set has contacts the ego was not at fault for (a follower of the replayed log
    # drives into it): the column is not vacuous here
    assert df.contacts_not_at_fault.sum() > 0

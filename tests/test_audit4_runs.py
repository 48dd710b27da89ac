"""Fourth audit (2026-12-21): the run folder under damage, narrowed and interrupted re-runs, two
runs at once and a driver killed with SIGKILL. Each test failed on the code before its fix."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from vlmmpc.cli import app
from vlmmpc.config import load_config
from vlmmpc.experiment import RunConfig, rebuild_report, run_experiment
from vlmmpc.runstore import RunStoreError, result_paths

runner = CliRunner()


def _cfg(root: Path, cache: Path, *sets: str) -> RunConfig:
    return load_config("configs/mpc.yaml", RunConfig,
                       [f"scenes.dataroot={root}", f"scenes.cache_dir={cache}", "mpc.backend=daqp",
                        "executor.kind=serial", *sets])


@pytest.fixture()
def finished(six_scenes, tmp_path):
    out = tmp_path / "run"
    cfg = _cfg(six_scenes, tmp_path / "cache")
    df = run_experiment(cfg, out)
    return cfg, out, df


def _damage_inside(p: Path) -> None:
    """Zero the middle of a Parquet file, keeping its magic bytes at both ends."""
    b = bytearray(p.read_bytes())
    n = len(b)
    b[n // 4: n // 2] = bytes(n // 2 - n // 4)
    p.write_bytes(bytes(b))


def test_a_trajectory_damaged_inside_is_recomputed_not_reused(finished, tmp_path):
    cfg, out, df = finished
    traj, _ = result_paths(out, "scene-0103", "mpc")
    before = pd.read_parquet(traj).drop(columns=["solve_time_ms"])
    _damage_inside(traj)
    notes = []
    df2 = run_experiment(cfg, out, progress=lambda d, t, n: notes.append((d, n)))
    assert notes[0][0] == len(df) - 1  # every other result reused, this one recomputed
    pd.testing.assert_frame_equal(pd.read_parquet(traj).drop(columns=["solve_time_ms"]), before)  # written again
    pd.testing.assert_frame_equal(df2.drop(columns=["wall_s", "solve_ms_median"], errors="ignore"),
                                  df.drop(columns=["wall_s", "solve_ms_median"], errors="ignore"))
    assert (out / "report.md").is_file()


def test_report_on_a_damaged_trajectory_says_which_and_keeps_the_rest(finished):
    cfg, out, df = finished
    traj, _ = result_paths(out, "scene-0103", "mpc")
    traj.write_bytes(traj.read_bytes()[: len(traj.read_bytes()) // 2])  # truncated
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output
    assert "damaged or missing trajectory" in res.output and "scene-0103__mpc" in res.output
    rep = (out / "report.md").read_text()
    assert "Incomplete run" in rep and "1 scene × controller results are missing" in rep
    assert len(pd.read_csv(out / "metrics.csv")) == len(df) - 1


def test_an_unreadable_trajectory_without_its_digest_is_one_message(finished):
    # a result written by an older version (no trajectory_sha256 in its row)
    cfg, out, df = finished
    traj, row_path = result_paths(out, "scene-0103", "mpc")
    row = json.loads(row_path.read_text())
    row.pop("trajectory_sha256")
    row_path.write_text(json.dumps(row))
    _damage_inside(traj)
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and "scene-0103__mpc.parquet" in res.output
    assert "not a readable trajectory" in res.output


def test_fig7_reads_only_the_runs_results(finished, tmp_path):
    from vlmmpc.report import load_trajectories

    cfg, out, df = finished
    one = _cfg(cfg.scenes.dataroot, tmp_path / "cache", "scenes.names=[scene-0061]")
    df1 = run_experiment(one, out)
    assert set(df1.scene_name) == {"scene-0061"}
    trajs = load_trajectories(out, ["real_world", "mpc"], df1)
    alone = pd.read_parquet(result_paths(out, "scene-0061", "mpc")[0])
    assert len(trajs["mpc"]) == len(alone)  # was all six scenes' samples (the folder still holds them)


def test_an_interrupted_rerun_with_another_setting_leaves_no_old_summary(finished, tmp_path):
    cfg, out, df = finished
    changed = _cfg(cfg.scenes.dataroot, tmp_path / "cache", "mpc.tau=0.7")

    def stop_after_first_new(done, total, note):
        if note.endswith("· mpc"):  # the first mpc result of the new config (a task per scene × controller)
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_experiment(changed, out, progress=stop_after_first_new)
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "interrupted" and man["config"]["mpc"]["tau"] == 0.7
    # the old config's summaries are gone: nothing in the folder presents them as the new config's
    assert not (out / "metrics.csv").exists() and not (out / "report.md").exists()
    with pytest.warns(UserWarning, match="another config"):
        df2 = rebuild_report(out, card_scenes=0)
    n_mpc_new = int((df2.controller == "mpc").sum())
    assert n_mpc_new == 1  # only the result computed with τ = 0.7; the five τ = 0.5 ones are stale
    rep = (out / "report.md").read_text()
    assert "Incomplete run" in rep and "another config" in rep and "interrupted" in rep
    # the re-run finishes it
    df3 = run_experiment(changed, out)
    assert len(df3) == len(df) and json.loads((out / "manifest.json").read_text())["status"] == "complete"


def test_a_run_stopped_while_reporting_is_not_complete(finished, monkeypatch):
    cfg, out, df = finished
    (out / "report.md").unlink()
    import vlmmpc.report as report

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "write_report", stop)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(cfg, out)
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"


def test_a_folder_in_use_is_refused(finished):
    from vlmmpc.runstore import run_lock

    cfg, out, df = finished
    with run_lock(out):
        with pytest.raises(RunStoreError, match="in use by another vlmmpc process"):
            run_experiment(cfg, out)
        with pytest.raises(RunStoreError, match=f"pid {os.getpid()}"):
            rebuild_report(out, card_scenes=0)
        res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(out),
                                  "--set", f"scenes.dataroot={cfg.scenes.dataroot}",
                                  "--set", f"scenes.cache_dir={cfg.scenes.cache_dir}", "--set", "mpc.backend=daqp",
                                  "--set", "executor.kind=serial"])
        assert res.exit_code == 2 and "in use" in res.output and "Traceback" not in res.output
    run_experiment(cfg, out)  # released


def test_process_workers_die_with_a_driver_killed_by_sigkill(tmp_path):
    pids = tmp_path / "pids"
    pids.mkdir()
    script = tmp_path / "driver.py"
    script.write_text(textwrap.dedent(f"""
        import os, time
        from pathlib import Path
        from vlmmpc.executors import run_tasks

        def task(i):
            Path({str(pids)!r}, str(os.getpid())).write_text("")
            time.sleep(60)
            Path({str(pids)!r}, f"late-{{i}}").write_text("")  # a write after the driver died
            return i

        if __name__ == "__main__":
            for _ in run_tasks(task, [0, 1, 2, 3], kind="process", workers=2):
                pass
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    drv = subprocess.Popen([sys.executable, str(script)], env=env, cwd=tmp_path)
    try:
        deadline = time.time() + 60
        while len([p for p in pids.iterdir() if p.name.isdigit()]) < 2 and time.time() < deadline:
            time.sleep(0.2)
        workers = [int(p.name) for p in pids.iterdir() if p.name.isdigit()]
        assert len(workers) == 2
        drv.send_signal(signal.SIGKILL)
        drv.wait(10)
        deadline = time.time() + 10
        alive = workers
        while alive and time.time() < deadline:
            time.sleep(0.2)
            alive = [w for w in workers if _alive(w)]
        assert not alive, f"workers {alive} outlived their driver"
    finally:
        for p in pids.iterdir():
            if p.name.isdigit() and _alive(int(p.name)):
                os.kill(int(p.name), signal.SIGKILL)
        if drv.poll() is None:
            drv.kill()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][:1] not in ("Z", "X")
    except FileNotFoundError:
        return False


def test_the_digest_is_not_a_metrics_column(finished):
    cfg, out, df = finished
    assert "trajectory_sha256" not in pd.read_csv(out / "metrics.csv").columns
    row = json.loads(result_paths(out, "scene-0061", "mpc")[1].read_text())
    assert len(row["trajectory_sha256"]) == 64
    assert np.isfinite(df.rms_acc).all()

"""Fault injection (issue #12): signals at random points of serial and process runs, file-system
errors at random writes, and damaged stored results — then a resume. A fault may stop a run; it
must never leave a wrong result behind: after the resume, metrics.csv equals an undisturbed run,
and no partial file remains. The session summary prints "N faults injected, 0 wrong results
stored" (tests/conftest.py)."""

from __future__ import annotations

import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

import conftest
from conftest import comparable_metrics
from vlmmpc.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _args(dataroot, out, *extra, backend="daqp"):
    return ["run", "--config", str(ROOT / "configs/mpc.yaml"), "--out", str(out),
            "--set", f"scenes.dataroot={dataroot}", "--set", f"mpc.backend={backend}", *extra]


def _reference(dataroot, tmp_path_factory, backend):
    out = tmp_path_factory.mktemp(f"ref_{backend}")
    res = runner.invoke(app, _args(dataroot, out, backend=backend))
    assert res.exit_code == 0, res.output
    return out, comparable_metrics(out / "metrics.csv")


@pytest.fixture(scope="module")
def ref_ipopt(six_scenes, tmp_path_factory):
    """IPOPT: slow enough for a signal to land mid-run, and it catches SIGINT itself."""
    return _reference(six_scenes, tmp_path_factory, "ipopt")


@pytest.fixture(scope="module")
def ref_daqp(six_scenes, tmp_path_factory):
    return _reference(six_scenes, tmp_path_factory, "daqp")


def _check_resume(dataroot, out, reference, backend="daqp"):
    """Resume; count a wrong result if anything stored differs from the undisturbed run."""
    res = runner.invoke(app, _args(dataroot, out, backend=backend))
    ok = res.exit_code == 0 and not list(out.rglob("*.tmp"))
    if ok:
        try:
            pd.testing.assert_frame_equal(comparable_metrics(out / "metrics.csv"), reference)
        except AssertionError:
            ok = False
    conftest.FAULTS["wrong"] += 0 if ok else 1
    assert ok, res.output


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_signals_at_random_points(six_scenes, ref_ipopt, tmp_path, seed):
    rng = random.Random(seed)
    executor = rng.choice(["serial", "process"])
    sig = rng.choice([signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
    out = tmp_path / "run"
    args = _args(six_scenes, out, "--set", f"executor.kind={executor}", backend="ipopt")
    proc = subprocess.Popen([sys.executable, "-m", "vlmmpc.cli", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "results").is_dir() and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(rng.uniform(0.0, 3.0))  # anywhere in the run: mid-solve, mid-write, between scenes
    if proc.poll() is None:
        os.kill(proc.pid, sig)
    proc.wait(timeout=60)
    if sig != signal.SIGKILL:
        for kid in subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split():
            pytest.fail(f"worker {kid} outlived the run")
    conftest.FAULTS["injected"] += 1
    _check_resume(six_scenes, out, ref_ipopt[1], backend="ipopt")


@pytest.mark.parametrize("seed", range(4))
def test_file_system_errors_at_random_writes(six_scenes, ref_daqp, tmp_path, seed, monkeypatch):
    """The k-th atomic write of the run fails (disk full, read-only file system, I/O error): the
    command stops with one message (exit 2), no partial file is left, the resume is clean."""
    import vlmmpc.runstore as R  # where the run directory's files are written
    import vlmmpc.fileio as F

    rng = random.Random(100 + seed)
    k_fail = rng.randint(1, 12)
    err = rng.choice([errno.ENOSPC, errno.EROFS, errno.EIO])
    calls = {"n": 0}
    real = F.atomic_write

    def flaky(path, write):
        calls["n"] += 1
        if calls["n"] == k_fail:
            def broken(p):
                write(p)  # the temporary file is written, then the rename "fails"
                raise OSError(err, os.strerror(err), str(path))
            return real(path, broken)
        return real(path, write)

    monkeypatch.setattr(R, "atomic_write", flaky)
    monkeypatch.setattr(R, "atomic_write_text", lambda p, text: flaky(p, lambda q: q.write_text(text)))
    out = tmp_path / "run"
    res = runner.invoke(app, _args(six_scenes, out, "--set", "executor.kind=serial"))
    conftest.FAULTS["injected"] += 1
    assert res.exit_code in (0, 2), res.output
    assert "Traceback" not in res.output
    assert not list(out.rglob("*.tmp"))
    monkeypatch.undo()
    _check_resume(six_scenes, out, ref_daqp[1])


@pytest.mark.parametrize("damage", ["truncate_json", "truncate_parquet", "garbage_json", "other_key", "delete_json"])
def test_damaged_stored_results_are_recomputed(six_scenes, ref_daqp, tmp_path, damage):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(ref_daqp[0], out)
    rows = sorted((out / "results").glob("*__mpc.json"))
    trajs = sorted((out / "trajectories").glob("*__mpc.parquet"))
    row, traj = rows[1], trajs[1]
    if damage == "truncate_json":
        row.write_text(row.read_text()[: len(row.read_text()) // 2])
    elif damage == "truncate_parquet":
        b = traj.read_bytes()
        traj.write_bytes(b[: len(b) // 2])
    elif damage == "garbage_json":
        row.write_bytes(os.urandom(200))
    elif damage == "other_key":
        d = json.loads(row.read_text())
        d["result_key"] = "0" * 64
        d["min_pet"] = 123.0  # a wrong number under a stale key must not survive
        row.write_text(json.dumps(d))
    else:
        row.unlink()
    (out / "metrics.csv").unlink()
    conftest.FAULTS["injected"] += 1
    _check_resume(six_scenes, out, ref_daqp[1])

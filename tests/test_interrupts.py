"""Ctrl-C and SIGTERM stop `vlmmpc run` promptly with 130 / 143, store nothing half-done, and a
resumed run equals an uninterrupted one — serial (IPOPT catches SIGINT itself) and process
executors (issue #12 item 1)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import comparable_metrics
from vlmmpc.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def reference(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    res = runner.invoke(app, ["run", "--config", str(ROOT / "configs/mpc.yaml"), "--out", str(out),
                              "--set", f"scenes.dataroot={synth_root}", "--set", "mpc.backend=ipopt"])
    assert res.exit_code == 0, res.output
    return comparable_metrics(out / "metrics.csv")


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["serial", "process"])
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_the_run_and_resume_equals_a_clean_run(synth_root, reference, tmp_path, executor, sig, status):
    out = tmp_path / "run"
    args = [sys.executable, "-m", "vlmmpc.cli", "run", "--config", str(ROOT / "configs/mpc.yaml"),
            "--out", str(out), "--set", f"scenes.dataroot={synth_root}", "--set", "mpc.backend=ipopt",
            "--set", f"executor.kind={executor}", "--set", "executor.workers=2"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 180
    while time.time() < deadline and len(list((out / "results").glob("*.json"))) < 3 and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before the signal: make the scenes longer"
    os.kill(proc.pid, sig)
    t0 = time.time()
    text, _ = proc.communicate(timeout=30)
    # ~1.5 s on an idle 2-core machine; the bound leaves room for a loaded CI host
    assert time.time() - t0 < 20, "stopping took too long"
    assert proc.returncode == status, text
    assert "Traceback" not in text and ("interrupted" in text or "terminated" in text), text
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "interrupted"
    n_done = len(list((out / "results").glob("*.json")))
    assert n_done < 32 and not (out / "metrics.csv").exists()
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*.tmp*"))
    for p in (out / "results").glob("*.json"):  # what is stored is whole and failure-free
        row = json.loads(p.read_text())
        assert row["solver_failures"] == 0, (p.name, row["solver_failures"])
    if executor == "process":  # no worker outlives the run
        time.sleep(0.5)
        kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.strip()
        assert kids == "", f"worker processes left behind: {kids}"
    res = runner.invoke(app, args[3:])
    assert res.exit_code == 0, res.output
    pd.testing.assert_frame_equal(comparable_metrics(out / "metrics.csv"), reference)


def test_a_solver_that_caught_sigterm_still_exits_143(monkeypatch):
    """IPOPT catches the signal (our handler runs inside its callback) and reports only
    'interrupted': the MPC re-raises it as the signal that was received."""
    import vlmmpc.interrupts as I

    monkeypatch.setattr(I, "_received", [])
    assert type(I.solver_interrupted("x")) is KeyboardInterrupt
    with pytest.raises(I.Terminated):
        I._raise_terminated(signal.SIGTERM, None)
    err = I.solver_interrupted("x")
    assert isinstance(err, I.Terminated) and I.exit_status(err) == 143
    assert I.exit_status(KeyboardInterrupt()) == 130


def test_a_swallowed_signal_is_raised_again_after_the_solve(monkeypatch):
    """A native solver that catches the interrupt and returns normally cannot lose the stop: the
    next MPC solve raises it again (inside `vlmmpc run`, where the handlers are installed)."""
    import numpy as np

    import vlmmpc.interrupts as I
    from vlmmpc.control.mpc import LongitudinalMPC, MPCConfig
    from vlmmpc.types import DrivingParams

    mpc = LongitudinalMPC(10, MPCConfig(backend="ipopt"))
    th = DrivingParams(N=10, Q=1, R=1, Q_h=1, v_d=5, h_d=2)
    with I.stop_on_signals():
        assert mpc.solve(np.array([0.0, 5.0, 0.0]), th, None).success
        try:
            I._raise_interrupt(signal.SIGINT, None)
        except KeyboardInterrupt:
            pass  # swallowed, as a library might
        with pytest.raises(KeyboardInterrupt):
            mpc.solve(np.array([0.0, 5.0, 0.0]), th, None)
    assert mpc.solve(np.array([0.0, 5.0, 0.0]), th, None).success  # outside: forgotten

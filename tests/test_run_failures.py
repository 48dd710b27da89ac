"""A run in which every upper-layer call of a controller failed (the server is unreachable)
says so loudly — at the end of `vlmmpc run` and in the report's first lines — since its results
then equal the fallback's; `--strict` makes it exit non-zero (SPEC §7; issues #10, #12 item 7).
Scene: one of the authors' real nuScenes scenes (CC BY-NC-SA 4.0), read in place."""

from __future__ import annotations

import json
import socket

import pandas as pd
import pytest
from typer.testing import CliRunner

import vlmmpc.experiment as E
from conftest import AUTHORS_DIR
from vlmmpc.cli import app
from vlmmpc.vlm.fake import ScriptedClient

pytestmark = pytest.mark.skipif(not AUTHORS_DIR.is_dir(), reason="authors' scenes absent")
runner = CliRunner()
TRUCK = "28e4134bcd664522907277f1ceec2893"


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there: connection refused
    return port


def _args(out, *extra):
    return ["run", "--config", "configs/mpc.yaml", "--out", str(out), "--force",
            "--set", "scenes.source=authors", "--set", f"scenes.dataroot={AUTHORS_DIR}",
            "--set", "scenes.tags_table=configs/authors_scenes_tags.csv", "--set", f"scenes.names=[{TRUCK}]",
            "--set", "controllers=[{name: real_world}, {name: mpc}, {name: llm_mpc}]",
            "--set", "environment.kind=scene_tags", "--set", "mpc.backend=qpoases", *extra]


def _unreachable(out, *extra):
    return _args(out, "--set", "vlm.backend=openai", "--set", f"vlm.base_url=http://127.0.0.1:{_closed_port()}/v1",
                 "--set", "vlm.model=m", "--set", "vlm.cache=none", "--set", "vlm.timeout_s=2", *extra)


def test_unreachable_server_is_reported_loudly(tmp_path):
    res = runner.invoke(app, _unreachable(tmp_path))
    assert res.exit_code == 0, res.output
    assert "EVERY UPPER-LAYER CALL OF llm_mpc FAILED" in res.stderr and "Connection refused" in res.stderr
    m = pd.read_csv(tmp_path / "metrics.csv").set_index("controller")
    assert m.loc["llm_mpc", "n_calls"] == 1 and m.loc["llm_mpc", "calls_valid"] == 0
    assert m.loc["llm_mpc", "calls_transport_error"] == 1 and m.loc["llm_mpc", "calls_fallback"] == 1
    # ... and then its results are the fallback's: exactly the MPC baseline
    assert m.loc["llm_mpc", "rms_acc"] == m.loc["mpc", "rms_acc"]
    report = (tmp_path / "report.md").read_text().splitlines()
    head = "\n".join(report[:4])
    assert "Every upper-layer call of `llm_mpc` failed" in head and "fallback" in head
    assert "Every upper-layer call of" in (tmp_path / "report.html").read_text()
    # `vlmmpc report` rebuilds the same headline
    res = runner.invoke(app, ["report", str(tmp_path)])
    assert res.exit_code == 0 and "Every upper-layer call of `llm_mpc` failed" in (tmp_path / "report.md").read_text()


def test_strict_makes_an_all_failed_run_exit_non_zero(tmp_path):
    res = runner.invoke(app, _unreachable(tmp_path, "--strict"))
    assert res.exit_code == 1, res.output
    assert "--strict" in res.stderr and "llm_mpc" in res.stderr
    assert (tmp_path / "report.md").is_file()  # the outputs are still written


def test_a_working_model_is_not_flagged_and_strict_passes(tmp_path, monkeypatch):
    good = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
    monkeypatch.setattr(E, "make_client", lambda v: ScriptedClient([good], latency_s=0.2, cycle=True))
    res = runner.invoke(app, _args(tmp_path, "--strict"))
    assert res.exit_code == 0, res.output
    assert "FAILED" not in res.stderr
    assert "failed" not in "\n".join((tmp_path / "report.md").read_text().splitlines()[:4])

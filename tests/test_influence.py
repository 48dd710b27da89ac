"""Influence of the upper layer (vlmmpc.influence) on a tiny run with a scripted model: one
controller whose answers copy the memory θ̄ (no influence), one that changes v_d."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

import vlmmpc.experiment as E
from vlmmpc.cli import app
from vlmmpc.vlm.fake import ScriptedClient

THETA_BAR = {"N": 9, "Q": 1, "R": 1.68, "Q_h": 2.75, "v_d": 6.44, "h_d": 2.6}
SCENES = "scenes.names=[scene-0061,scene-0103]"


def flat_memory(path: Path) -> Path:
    """Every cell the same θ̄, so a scripted copy of it is the memory's whatever the scene."""
    cells = [{"rain": r, "night": n, "intersection": i, **THETA_BAR}
             for r in (False, True) for n in (False, True) for i in (False, True)]
    path.write_text(json.dumps({"name": "flat", "source": "test", "cells": cells}))
    return path


def answer(req) -> str:  # vlm_mpc (with the image) copies θ̄; llm_mpc (text only) slows down
    return json.dumps(THETA_BAR if req.image else {**THETA_BAR, "v_d": 3.0})


@pytest.fixture(scope="module")
def tiny_run(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("influence-run")
    mem = flat_memory(out.parent / "flat_memory.json")
    mp = pytest.MonkeyPatch()
    mp.setattr(E, "make_client", lambda v: ScriptedClient([answer], latency_s=0.5, cycle=True))
    try:
        res = CliRunner().invoke(app, [
            "run", "--config", "configs/vlm_mpc.yaml", "--out", str(out),
            "--set", f"scenes.dataroot={synth_root}", "--set", SCENES, "--set", "environment.kind=scene_tags",
            "--set", f"memory={mem}", "--set", "executor.kind=serial",
            "--set", "controllers=[{name: real_world}, {name: mpc}, {name: vlm_mpc}, {name: llm_mpc}]"])
    finally:
        mp.undo()
    assert res.exit_code == 0, res.output
    return out


def test_influence_tables(tiny_run):
    from vlmmpc.influence import answers_table, closed_loop_table, influence_table

    ans = answers_table(tiny_run)
    vlm = ans[ans.controller == "vlm_mpc"]
    assert len(vlm) >= 2 and vlm.valid.all() and not vlm.differs.any()
    assert (vlm.memory_v_d == 6.44).all() and vlm.took_effect.all()
    llm = ans[ans.controller == "llm_mpc"]
    assert len(llm) == 2 and llm.diff_v_d.all() and not llm.diff_N.any()
    cl = closed_loop_table(tiny_run)
    assert set(cl.controller) == {"vlm_mpc", "llm_mpc"} and len(cl) == 4
    assert cl[cl.controller == "vlm_mpc"].equal.all() and (cl[cl.controller == "vlm_mpc"].max_abs_dv <= 1e-6).all()
    assert not cl[cl.controller == "llm_mpc"].equal.any()
    tab = influence_table(tiny_run).set_index("controller")
    assert tab.loc["vlm_mpc", "share_differs"] == 0 and tab.loc["vlm_mpc", "scenes_equal"] == 2
    assert tab.loc["llm_mpc", "share_differs_v_d"] == 1 and tab.loc["llm_mpc", "share_differs_R"] == 0
    assert tab.loc["llm_mpc", "mean_abs_dv_d"] == pytest.approx(3.44)
    assert tab.loc["llm_mpc", "scenes_equal"] == 0 and tab.loc["llm_mpc", "effective_changes"] == 2
    assert tab.loc["vlm_mpc", "model"] == "scripted-model"
    assert tab.loc["vlm_mpc", "mean_d_rms_acc"] == 0 and tab.loc["vlm_mpc", "max_abs_dv"] <= 1e-6


def test_report_headline(tiny_run):
    lines = (tiny_run / "report.md").read_text().splitlines()
    head = "\n".join(lines[:12])
    assert "`vlm_mpc` (scripted-model): trajectories equal `mpc`'s on 2 of 2 scenes" in head
    assert "no influence" in head and "0 of" in head
    assert "`llm_mpc`" not in head  # it changed v_d, and its trajectories differ
    assert (tiny_run / "tables" / "influence.csv").is_file()
    assert pd.read_csv(tiny_run / "tables" / "influence_scenes.csv").shape[0] == 4


def test_influence_cli_and_no_baseline(tiny_run, tmp_path):
    res = CliRunner().invoke(app, ["influence", str(tiny_run)])
    assert res.exit_code == 0, res.output
    assert "vlm_mpc" in res.output and "2 of 2" in res.output
    from vlmmpc.influence import headline_of, influence_table

    tab = influence_table(tiny_run)
    tab.loc[tab.controller == "vlm_mpc", ["scenes_equal"]] = 1
    line = headline_of(tab, "mpc")[0]
    assert "1 of 2 scenes" in line and "no influence" not in line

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


PRECISE = {"N": 9, "Q": 1, "R": 1.68123456, "Q_h": 2.75000049, "v_d": 6.44444444, "h_d": 2.6}


@pytest.fixture(scope="module")
def edge_run(synth_root, tmp_path_factory):
    """A memory with more decimals than calls.csv keeps (a build-memory output), a VLM-MPC on a
    one-sided-gap MPC beside its own baseline, and an answer in force only at the last step."""
    out = tmp_path_factory.mktemp("influence-edge")
    cells = [{"rain": r, "night": n, "intersection": i, **PRECISE}
             for r in (False, True) for n in (False, True) for i in (False, True)]
    mem = out.parent / "precise_memory.json"
    mem.write_text(json.dumps({"name": "precise", "source": "test", "cells": cells}))

    def copy_or_slow(req):  # the image controller copies θ̄ exactly; the text one slows down
        return json.dumps(PRECISE if req.image else {**PRECISE, "v_d": 3.0})

    mp = pytest.MonkeyPatch()
    mp.setattr(E, "make_client", lambda v: ScriptedClient([copy_or_slow], latency_s=0.5, cycle=True))
    # scene-0061 of the test set ends at 19.3 s: an answer at 19.25 s is in force only at the last sample
    ctls = ("[{name: real_world}, {name: mpc}, {name: mpc, label: mpc_one_sided, mpc: {gap_cost: one_sided}}, "
            "{name: vlm_mpc}, {name: vlm_mpc, label: vlm_mpc_one_sided, mpc: {gap_cost: one_sided}}, "
            "{name: llm_mpc, label: llm_late, vlm: {fixed_latency_s: 19.25}}]")
    try:
        res = CliRunner().invoke(app, [
            "run", "--config", "configs/vlm_mpc.yaml", "--out", str(out),
            "--set", f"scenes.dataroot={synth_root}", "--set", "scenes.names=[scene-0061]",
            "--set", "environment.kind=scene_tags", "--set", f"memory={mem}", "--set", "executor.kind=serial",
            "--set", f"controllers={ctls}"])
    finally:
        mp.undo()
    assert res.exit_code == 0, res.output
    return out


def test_influence_edge_cases(edge_run):
    from vlmmpc.influence import answers_table, influence_table

    tr = pd.read_parquet(edge_run / "trajectories" / "scene-0061__llm_late.parquet")
    assert tr.t.iloc[-2] < 19.25 <= tr.t.iloc[-1] + 1e-9  # the premise of the last-step case
    ans = answers_table(edge_run)
    # θ̄ with 8 decimals, copied exactly, logged with 6: not a change
    copies = ans[ans.controller.isin(["vlm_mpc", "vlm_mpc_one_sided"])]
    assert len(copies) >= 2 and copies.valid.all() and not copies.differs.any()
    late = ans[ans.controller == "llm_late"]
    assert late.diff_v_d.all() and not late.took_effect.any()  # in force at the last sample only
    tab = influence_table(edge_run).set_index("controller")
    # each compared with the baseline of its own lower layer: the copies equal it
    assert tab.loc["vlm_mpc", "scenes_equal"] == 1 and tab.loc["vlm_mpc_one_sided", "scenes_equal"] == 1
    assert tab.loc["vlm_mpc_one_sided", "max_abs_dv"] <= 1e-6
    assert tab.loc["llm_late", "effective_changes"] == 0 and tab.loc["llm_late", "scenes_equal"] == 1
    assert tab.loc["vlm_mpc", "effective_changes"] == 0


def test_baseline_is_the_mpc_with_the_same_lower_layer():
    from vlmmpc.influence import _baseline_for

    one = {"gap_cost": "one_sided"}
    man = {"config": {"controllers": [{"name": "mpc"}, {"name": "mpc", "label": "mpc_os", "mpc": one},
                                      {"name": "vlm_mpc"}, {"name": "vlm_mpc", "label": "vlm_os", "mpc": one}]}}
    names = {"mpc", "mpc_os", "vlm_mpc", "vlm_os"}
    assert _baseline_for(man, "vlm_mpc", names) == "mpc" and _baseline_for(man, "vlm_os", names) == "mpc_os"
    only_os = {"config": {"controllers": [{"name": "mpc", "label": "mpc_os", "mpc": one}, {"name": "vlm_mpc"}]}}
    assert _baseline_for(only_os, "vlm_mpc", {"mpc_os", "vlm_mpc"}) is None  # another lower layer: not compared
    assert _baseline_for({}, "vlm_mpc", {"mpc", "vlm_mpc"}) == "mpc"  # an old manifest without specs

"""Content-addressed resume (issue #12 item 2): results are keyed by what they depend on, not by
the paths in the config; a run can be extended; another experiment is refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

import vlmmpc.experiment as E
from vlmmpc.cli import app
from vlmmpc.vlm.fake import ScriptedClient

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _run(out, dataroot, *extra, config="configs/mpc.yaml"):
    res = runner.invoke(app, ["run", "--config", str(ROOT / config), "--out", str(out),
                              "--set", f"scenes.dataroot={dataroot}", "--set", "mpc.backend=qpoases", *extra])
    return res


def _mtimes(out):
    return {p.name: p.stat().st_mtime_ns for p in (out / "results").glob("*.json")}


@pytest.fixture()
def mem_file(tmp_path):
    p = tmp_path / "memory.yaml"
    shutil.copy(ROOT / "configs" / "memory" / "paper_table2.yaml", p)
    return p


def test_editing_the_memory_file_recomputes_the_mpc_results(small_synth, tmp_path, mem_file):
    out = tmp_path / "run"
    names = "scenes.names=[scene-0061,scene-0103]"
    r1 = _run(out, small_synth, "--set", names, "--set", f"memory={mem_file}")
    assert r1.exit_code == 0, r1.output
    before = pd.read_csv(out / "metrics.csv").set_index(["scene_name", "controller"])
    t1 = _mtimes(out)
    data = yaml.safe_load(mem_file.read_text())
    for c in data["cells"]:
        c["v_d"] = 3.0
    mem_file.write_text(yaml.safe_dump(data))
    r2 = _run(out, small_synth, "--set", names, "--set", f"memory={mem_file}")
    assert r2.exit_code == 0, r2.output
    t2 = _mtimes(out)
    after = pd.read_csv(out / "metrics.csv").set_index(["scene_name", "controller"])
    for name, t in t1.items():  # the logged drive does not depend on the memory; the MPC does
        assert (t2[name] == t) == name.endswith("__real_world.json"), name
    mpc = [i for i in after.index if i[1] == "mpc"]
    assert (after.loc[mpc, "progress"] != before.loc[mpc, "progress"]).all()
    # an unchanged re-run reuses everything
    r3 = _run(out, small_synth, "--set", names, "--set", f"memory={mem_file}")
    assert r3.exit_code == 0 and _mtimes(out) == t2
    assert "4 already done" in r3.output


def test_adding_a_scene_extends_the_run(small_synth, tmp_path):
    out = tmp_path / "run"
    assert _run(out, small_synth, "--set", "scenes.names=[scene-0061]").exit_code == 0
    t1 = _mtimes(out)
    r = _run(out, small_synth, "--set", "scenes.names=[scene-0061,scene-0103]")
    assert r.exit_code == 0, r.output
    t2 = _mtimes(out)
    assert {k: t2[k] for k in t1} == t1 and len(t2) == 4
    assert len(pd.read_csv(out / "metrics.csv")) == 4


def test_another_experiment_is_refused(small_synth, tmp_path):
    out = tmp_path / "run"
    assert _run(out, small_synth, "--set", "scenes.names=[scene-0061]").exit_code == 0
    r = _run(out, small_synth, "--set", "scenes.names=[scene-0061]", "--set", "name=other")
    assert r.exit_code == 2 and "another experiment" in r.output and "'other'" in r.output
    assert _run(out, small_synth, "--set", "scenes.names=[scene-0061]", "--set", "name=other",
                "--force").exit_code == 0


def test_editing_a_prompt_template_recomputes_only_the_upper_layer(small_synth, tmp_path, monkeypatch):
    good = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
    monkeypatch.setattr(E, "make_client", lambda v: ScriptedClient([good], latency_s=0.5, cycle=True))
    from vlmmpc.prompting.generator import PromptGenerator

    prompts = tmp_path / "prompts"
    shutil.copytree(PromptGenerator(None).template_dir, prompts)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump({"base": str(ROOT / "configs" / "vlm_mpc.yaml"), "prompts": str(prompts),
                                   "controllers": [{"name": "mpc"}, {"name": "vlm_mpc"}],
                                   "environment": {"kind": "scene_tags"}, "executor": {"kind": "serial"},
                                   "vlm": {"cache": "none"}}))
    out = tmp_path / "run"
    args = ["--set", "scenes.names=[scene-0061]"]
    r1 = _run(out, small_synth, *args, config=str(cfg))
    assert r1.exit_code == 0, r1.output
    t1 = _mtimes(out)
    upd = prompts / "update.j2"
    upd.write_text(upd.read_text() + "\nKeep the headway generous.\n")
    r2 = _run(out, small_synth, *args, config=str(cfg))
    assert r2.exit_code == 0, r2.output
    t2 = _mtimes(out)
    changed = {k for k in t1 if t2[k] != t1[k]}
    assert changed == {k for k in t1 if k.endswith("__vlm_mpc.json")}


def test_a_new_package_version_recomputes(small_synth, tmp_path, monkeypatch):
    out = tmp_path / "run"
    assert _run(out, small_synth, "--set", "scenes.names=[scene-0061]").exit_code == 0
    t1 = _mtimes(out)
    import vlmmpc.runstore as RS

    monkeypatch.setattr(RS, "package_version", lambda: "99.0")
    assert _run(out, small_synth, "--set", "scenes.names=[scene-0061]").exit_code == 0
    assert all(_mtimes(out)[k] != t for k, t in t1.items())


def test_two_controllers_whose_files_differ_only_in_case_are_refused(small_synth, tmp_path):
    """Labels ``MPC`` and ``mpc`` write trajectories/<scene>__MPC.parquet and …__mpc.parquet:
    one file on a case-insensitive file system (macOS' and Windows' default), where each run
    then overwrote the other's result without a word. Refused before anything runs, naming both."""
    from vlmmpc.runstore import RunStoreError, check_distinct_files

    out = tmp_path / "run"
    r = _run(out, small_synth, "--set", "scenes.names=[scene-0061]",
             "--set", "controllers=[{name: mpc}, {name: mpc, label: MPC}]")
    assert r.exit_code != 0
    assert "'mpc' and 'MPC'" in r.output and "rename one" in r.output
    assert not (out / "results").exists() or not any((out / "results").iterdir())
    with pytest.raises(RunStoreError, match="'a b' and 'a_b'"):  # names _safe() writes alike
        check_distinct_files(["a b", "a_b"], ["mpc"])
    check_distinct_files(["scene-0061", "scene-0103"], ["mpc", "real_world"])  # distinct: no error

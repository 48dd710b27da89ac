"""Per-controller loop timing (`sim:` in a controller spec): the update-rate sweep's plumbing."""

from __future__ import annotations

import pytest

from vlmmpc.experiment import RunConfig, build_controllers
from vlmmpc.memory import ReferenceMemory
from vlmmpc.vlm.fake import ScriptedClient


def _cfg(**spec):
    return RunConfig.model_validate({"controllers": [{"name": "mpc"}, {"name": "vlm_mpc", **spec}],
                                     "vlm": {"backend": "llamacpp", "cache": "none"},
                                     "environment": {"kind": "scene_tags"}})


def test_a_controller_can_have_its_own_upper_layer_timing():
    cfg = _cfg(label="vlm_mpc_dt1", sim={"upper_dt": 1.0, "latency": "none"})
    spec = cfg.controllers[1]
    assert cfg.sim_for(spec).upper_dt == 1.0 and cfg.sim_for(spec).latency == "none"
    assert cfg.sim_config(spec).upper_dt == 1.0 and cfg.sim_config().upper_dt == 5.0
    assert cfg.sim_for(cfg.controllers[0]) == cfg.sim


@pytest.mark.parametrize("spec, msg", [
    ({"sim": {"corridor_half_width": 2}}, "cannot be set per controller"),
    ({"sim": {"agents": "idm"}}, "cannot be set per controller"),
    ({"sim": {"upper_dt": -1}}, "sim.upper_dt"),
    ({"sim": {"latency": "soon"}}, "sim.latency"),
])
def test_bad_sim_overrides_name_the_controller(spec, msg):
    with pytest.raises(ValueError) as e:
        _cfg(**spec)
    assert "controllers[1] (vlm_mpc)" in str(e.value) and msg in str(e.value)
    with pytest.raises(ValueError, match="has no upper layer"):
        RunConfig.model_validate({"controllers": [{"name": "mpc", "sim": {"upper_dt": 1}}]})


def test_the_policy_and_the_loop_get_the_controllers_timing(monkeypatch):
    cfg = _cfg(label="vlm_mpc_dt2", sim={"upper_dt": 2.0, "latency": "fixed", "fixed_latency": 0.3})
    import vlmmpc.experiment as E

    monkeypatch.setattr(E.UpperLayerFactory, "client_for", lambda self, v: ScriptedClient(["[9, 1, 1, 1, 5, 2]"], cycle=True))
    ctl = build_controllers(cfg, memory=ReferenceMemory.load())
    c = ctl["vlm_mpc_dt2"]
    assert c.policy.update_interval == 2.0
    assert c.sim.latency == "fixed" and c.sim.fixed_latency == 0.3 and c.sim.upper_dt == 2.0
    assert ctl["mpc"].sim.upper_dt == 5.0


def test_update_interval_sweep_end_to_end(synth_root, tmp_path, monkeypatch):
    """configs/paper/update_interval.yaml on one scene with a scripted model taking 1.5 s per
    answer: Δt^u = 1 s skips calls while busy, `latency: none` never does; the report has the
    sweep table and figure."""
    import json

    import pandas as pd
    from typer.testing import CliRunner

    import vlmmpc.experiment as E
    from vlmmpc.cli import app

    good = json.dumps({"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5})
    monkeypatch.setattr(E, "make_client", lambda v: ScriptedClient([good], latency_s=1.5, cycle=True))
    res = CliRunner().invoke(app, ["run", "--config", "configs/paper/update_interval.yaml", "--out",
                                   str(tmp_path), "--set", f"scenes.dataroot={synth_root}",
                                   "--set", "scenes.names=[scene-0061]", "--set", "environment.kind=scene_tags",
                                   "--set", "executor.kind=serial"])
    assert res.exit_code == 0, res.output
    tab = pd.read_csv(tmp_path / "tables" / "update_interval.csv", index_col=0)
    assert len(tab) == 10
    calls = pd.read_csv(tmp_path / "calls.csv")
    n = calls.groupby("controller").size()
    assert n["vlm_mpc_dt1"] == 20 and n["vlm_mpc_dt5"] == 4 and n["vlm_mpc_once"] == 1
    assert tab.loc["vlm_mpc_dt1", "skipped_share"] == 0.5  # 1.5 s answers: every other 1 s slot is busy
    assert tab.loc["vlm_mpc_dt1_nolat", "skipped_share"] == 0.0
    assert tab.loc["vlm_mpc_dt5", "skipped_share"] == 0.0
    assert (tmp_path / "figures" / "update_interval.png").stat().st_size > 10_000
    assert "Update-rate sweep" in (tmp_path / "report.md").read_text()

"""The MPC's config plumbing: `mpc.gap_cost` / `mpc.min_time_headway` in `vlmmpc run` and
`build-memory`, and per-controller `mpc:` overrides (issue #10 item 8)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from vlmmpc.calibrate import BuildMemoryConfig, SceneObjective, build_memory
from vlmmpc.config import ConfigError, load_config
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.experiment import RunConfig, build_controllers
from vlmmpc.memory import ReferenceMemory
from vlmmpc.types import DrivingParams

TABLE2 = DrivingParams(N=9, Q=1.0, R=1.68, Q_h=2.75, v_d=6.44, h_d=2.60)
SIDE_BY_SIDE = [{"name": "real_world"}, {"name": "mpc"},
                {"name": "mpc", "label": "mpc_one_sided", "mpc": {"gap_cost": "one_sided"}},
                {"name": "mpc", "label": "mpc_headway", "mpc": {"min_time_headway": 1.0, "backend": "daqp"}}]


@pytest.fixture(scope="module")
def scenes(small_synth, tmp_path_factory):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenes(small_synth, cache_dir=tmp_path_factory.mktemp("c"))


def test_run_config_sections_reach_the_mpc():
    cfg = RunConfig(mpc={"gap_cost": "one_sided", "min_time_headway": 1.2, "rho_headway": 500.0,
                         "backend": "daqp"})
    m = cfg.mpc_config()
    assert (m.gap_cost, m.min_time_headway, m.rho_headway, m.backend) == ("one_sided", 1.2, 500.0, "daqp")
    assert RunConfig().mpc_config().gap_cost == "two_sided"  # eq. 15 as written stays the default


def test_invalid_mpc_sections_are_refused_with_the_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mpc:\n  gap_cost: both\n")
    with pytest.raises(ConfigError, match="mpc.gap_cost"):
        load_config(p, RunConfig)
    p.write_text("mpc:\n  min_time_headway: 1.0\n  rho_headway: 1.0e+5\n")
    with pytest.raises(ConfigError, match="rho_headway .* below mpc.rho"):
        load_config(p, RunConfig)
    p.write_text("mpc:\n  min_time_headway: -1\n")
    with pytest.raises(ConfigError, match="min_time_headway"):
        load_config(p, RunConfig)


def test_each_controller_runs_its_own_mpc_section(scenes):
    """Side by side in one run: the simulator uses each controller's merged section."""
    cfg = RunConfig(controllers=SIDE_BY_SIDE, mpc={"backend": "qpoases"})
    ctls = build_controllers(cfg, memory=ReferenceMemory.load())
    assert list(ctls) == ["real_world", "mpc", "mpc_one_sided", "mpc_headway"]
    got = {k: (c.mpc.gap_cost, c.mpc.min_time_headway, c.mpc.backend, c._bank.cfg.gap_cost)
           for k, c in ctls.items() if k != "real_world"}
    assert got == {"mpc": ("two_sided", None, "qpoases", "two_sided"),
                   "mpc_one_sided": ("one_sided", None, "qpoases", "one_sided"),
                   "mpc_headway": ("two_sided", 1.0, "daqp", "two_sided")}
    assert ctls["mpc_one_sided"].mpc.front_offset == cfg.scenes.ego.rear_axle_to_front
    # the one-sided cost never accelerates towards a far leader: its runs differ and stay slower
    differ = 0
    for scene in scenes:
        a = ctls["mpc"].run(scene).trajectory
        b = ctls["mpc_one_sided"].run(scene).trajectory
        differ += not np.allclose(a["v"].to_numpy(), b["v"].to_numpy(), atol=1e-3)
    assert differ >= 1
    assert cfg.config_hash() != RunConfig(controllers=SIDE_BY_SIDE[:2] + [
        {"name": "mpc", "label": "mpc_one_sided"}, SIDE_BY_SIDE[3]], mpc={"backend": "qpoases"}).config_hash()


@pytest.mark.parametrize("spec,match", [
    ({"name": "mpc", "label": "bad", "mpc": {"gap_cost": "both"}}, r"controllers\[1\] \(bad\): mpc.gap_cost"),
    ({"name": "mpc", "label": "bad", "mpc": {"min_time_headway": 1.0, "rho_headway": 1e5}},
     r"controllers\[1\] \(bad\): mpc: .*rho_headway"),
    ({"name": "mpc", "label": "bad", "mpc": {"gap_costs": "one_sided"}}, r"controllers\[1\] \(bad\): mpc.gap_costs"),
    ({"name": "real_world", "label": "bad", "mpc": {"gap_cost": "one_sided"}}, r"controllers\[1\] \(bad\).*no MPC"),
    ({"name": "vlm_mpc", "label": "bad", "mpc": {"v_max": 10}}, r"controllers\[1\] \(bad\).*v_max"),
])
def test_invalid_per_controller_mpc_sections_name_the_controller(tmp_path, spec, match):
    with pytest.raises(ValueError, match=match):
        RunConfig(controllers=[{"name": "real_world", "label": "rw"}, spec])


def test_build_memory_fits_with_either_gap_cost(scenes, tmp_path):
    cfgs = {g: BuildMemoryConfig(mpc={"backend": "daqp", "gap_cost": g},
                                 calibration={"popsize": 4, "maxiter": 3, "max_rmse": 100.0, "ident_tol": 0.0,
                                              "min_excitation_s": 0.0})  # a small budget
            for g in ("two_sided", "one_sided")}
    for g, c in cfgs.items():
        assert c.mpc_config().gap_cost == g
    # the objective replays the scene with the configured cost: somewhere the losses differ
    losses = {g: [SceneObjective(s, c.mpc_config(), c.sim_config(), c.calibration).errors(TABLE2)[:2]
                  for s in scenes] for g, c in cfgs.items()}
    assert not np.allclose(losses["two_sided"], losses["one_sided"], atol=1e-6)
    res = build_memory(cfgs["one_sided"], tmp_path / "m", scenes=scenes)
    assert res["memory"].meta["fitted_with_mpc"]["gap_cost"] == "one_sided"
    assert ReferenceMemory.load(res["memory_path"]).meta["fitted_with_mpc"]["gap_cost"] == "one_sided"


def test_upper_layer_controllers_get_their_own_mpc_section():
    """configs/paper/gap_cost.yaml: vlm_mpc and vlm_mpc_one_sided share the upper layer but each
    drives its own lower layer."""
    from vlmmpc.config import load_config

    class _Upper:  # stands in for UpperLayerFactory: no model is loaded
        def policy(self, *args, **kwargs):
            return object()

    cfg = load_config("configs/paper/gap_cost.yaml", RunConfig)
    ctls = build_controllers(cfg, memory=ReferenceMemory.load(), upper=_Upper())
    assert {k: c.mpc.gap_cost for k, c in ctls.items() if k != "real_world"} == {
        "mpc": "two_sided", "mpc_one_sided": "one_sided", "vlm_mpc": "two_sided", "vlm_mpc_one_sided": "one_sided"}
    assert ctls["vlm_mpc_one_sided"]._bank.cfg.gap_cost == "one_sided"

"""A new user's paths that gave a traceback or a silent oddity (third audit, 2026-12-21): each
now a clear error or the documented behaviour."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

import vlmmpc.api as api
from vlmmpc.cli import app
from vlmmpc.config import ConfigError
from vlmmpc.memory import ReferenceMemory

runner = CliRunner()


@pytest.fixture(scope="module")
def mpc_only_run(small_synth, tmp_path_factory):
    out = tmp_path_factory.mktemp("mpc-only")
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--dataroot", str(small_synth), "--out", str(out),
                              "--set", "scenes.names=[scene-0061]", "--set", "mpc.backend=daqp"])
    assert res.exit_code == 0, res.output
    return out


def test_rebuild_report_takes_all_like_the_cli(mpc_only_run):
    from vlmmpc.experiment import rebuild_report

    assert len(rebuild_report(mpc_only_run, card_scenes="all")) == 2
    with pytest.raises(ValueError, match="card_scenes='many'"):
        rebuild_report(mpc_only_run, card_scenes="many")


def test_simulate_validates_its_dicts_like_the_config(small_synth):
    (sc,) = api.load_scenes(dataroot=small_synth, names="scene-0061")  # one name, not its letters
    for kw, word in ((dict(mpc={"u_min": "abc"}), "mpc.u_min"), (dict(sim={"latency": "sometimes"}), "sim.latency"),
                     (dict(mpc={"backnd": "daqp"}), "unknown key(s) backnd"), (dict(sim={"idm": {"a": -1}}), "sim.idm.a")):
        with pytest.raises(ConfigError, match=word.replace("(", r"\(").replace(")", r"\)")):
            api.simulate(sc, None, **kw)
    res = api.simulate(sc, None, mpc={"backend": "daqp", "tau": 0.5}, sim={"dt": 0.1, "agents": "idm", "idm": {"a": 1.5}})
    assert len(res.trajectory) > 100


def test_load_scenes_errors_are_config_errors(small_synth):
    with pytest.raises(ConfigError, match="scenes.source"):
        api.load_scenes(dataroot=small_synth, source="kitti")
    with pytest.raises(ConfigError, match="scenes.nmes: unknown key"):
        api.load_scenes(dataroot=small_synth, overrides=["scenes.nmes=[x]"])


def test_run_trajectories_of_an_unknown_controller_or_scene_is_a_key_error(mpc_only_run):
    run = api.load_run(mpc_only_run)
    assert len(run.trajectories("mpc")) > 100 and len(run.trajectories("mpc", scenes="scene-0061")) > 100
    with pytest.raises(KeyError, match="no controller 'vlm_mpc'"):
        run.trajectories("vlm_mpc")
    with pytest.raises(KeyError, match="scene-9999"):
        run.trajectories("mpc", scenes=["scene-9999"])


def test_influence_of_a_run_without_an_upper_layer_says_so(mpc_only_run):
    res = runner.invoke(app, ["influence", str(mpc_only_run)])
    assert res.exit_code == 0 and "no upper-layer controller" in " ".join(res.output.split())


def test_overrides_with_an_empty_key_part_or_no_controllers_are_refused(tmp_path):
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(tmp_path), "--set", "mpc..tau=1"])
    assert res.exit_code == 2 and "empty part in the key" in res.output
    res = runner.invoke(app, ["run", "--config", "configs/mpc.yaml", "--out", str(tmp_path), "--set", "controllers=[]"])
    assert res.exit_code == 2 and "the list is empty" in " ".join(res.output.split())


def test_memory_file_that_is_a_folder_or_a_list(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        ReferenceMemory.load(tmp_path)
    (tmp_path / "m.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        ReferenceMemory.load(tmp_path / "m.yaml")

from pathlib import Path

import pytest

from vlmmpc.config import ConfigError, ScenesFileConfig, load_config


def test_defaults_and_overrides(tmp_path):
    cfg = load_config(None, ScenesFileConfig, ["scenes.build.corridor_half_width=2.0",
                                               "scenes.names=[scene-0061]"])
    assert cfg.scenes.build.corridor_half_width == 2.0
    assert cfg.scenes.names == ["scene-0061"]
    # no dataroot: the synthetic set of these settings, generated on first use into the cache
    from vlmmpc.data.cache import default_cache_dir

    assert cfg.scenes.resolved_dataroot() == default_cache_dir().parent / "synthetic" / "v1.0-mini-n16-seed0-noise1-20s"


def test_unknown_key_and_wrong_type_name_the_key_path(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("scenes:\n  sourse: nuscenes\n  build:\n    corridor_half_width: wide\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p, ScenesFileConfig)
    msg = str(exc.value)
    assert "scenes.sourse: unknown key" in msg
    assert "scenes.build.corridor_half_width" in msg and "'wide'" in msg
    assert str(p) in msg


def test_missing_file_bad_yaml_and_bad_override(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "none.yaml", ScenesFileConfig)
    p = tmp_path / "bad.yaml"
    p.write_text("scenes: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p, ScenesFileConfig)
    with pytest.raises(ConfigError, match="dotted.key=value"):
        load_config(None, ScenesFileConfig, ["scenes.source"])
    with pytest.raises(ConfigError, match="required for source 'nuscenes'"):
        load_config(None, ScenesFileConfig, ["scenes.source=nuscenes"]).scenes.resolved_dataroot()


def test_shipped_configs_validate():
    root = Path(__file__).resolve().parents[1] / "configs"
    for p in sorted(root.glob("scenes*.yaml")):
        load_config(p, ScenesFileConfig)


def test_base_chain_merges_mappings_and_replaces_lists(tmp_path):
    from vlmmpc.experiment import RunConfig

    (tmp_path / "a.yaml").write_text("name: a\nvlm: {backend: openai, model: m1, retries: 3}\n"
                                     "controllers: [{name: real_world}, {name: mpc}, {name: llm_mpc}]\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nname: b\nvlm: {model: m2}\ncontrollers: [{name: llm_mpc}]\n")
    cfg = load_config(tmp_path / "b.yaml", RunConfig, ["vlm.retries=0"])
    assert cfg.name == "b" and cfg.vlm.backend == "openai" and cfg.vlm.model == "m2" and cfg.vlm.retries == 0
    assert [c.name for c in cfg.controllers] == ["llm_mpc"]  # lists are replaced, not appended


def test_base_errors_name_the_file(tmp_path):
    from vlmmpc.experiment import RunConfig

    (tmp_path / "x.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(ConfigError, match=r"x\.yaml: base missing\.yaml does not exist"):
        load_config(tmp_path / "x.yaml", RunConfig)
    (tmp_path / "c1.yaml").write_text("base: c2.yaml\n")
    (tmp_path / "c2.yaml").write_text("base: c1.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "c1.yaml", RunConfig)
    (tmp_path / "y.yaml").write_text("base: [a, b]\n")
    with pytest.raises(ConfigError, match="base must be a file name"):
        load_config(tmp_path / "y.yaml", RunConfig)


def test_sibling_configs_inherit_the_embedded_default():
    from vlmmpc.experiment import RunConfig

    root = Path(__file__).resolve().parents[1] / "configs"
    main = load_config(root / "vlm_mpc.yaml", RunConfig)
    for name in ("llm_mpc", "llm_to_action", "vlm_mpc_no_memory", "vlm_mpc_no_env"):
        cfg = load_config(root / f"{name}.yaml", RunConfig)
        assert cfg.name == name and name in [c.name for c in cfg.controllers]
        assert cfg.vlm == main.vlm and cfg.environment == main.environment and cfg.sim == main.sim


def test_scenes_of_a_run_config(tmp_path):
    """`vlmmpc scenes --config` and `api.load_scenes(config)` take any run config (its `scenes:`
    section, through its `base:` chain); a misspelt top-level key is still reported."""
    from vlmmpc.config import load_scenes_config

    run = tmp_path / "run.yaml"
    run.write_text("name: r\ncontrollers: [{name: mpc}]\nmpc: {backend: daqp}\n"
                   "scenes: {source: synthetic, names: [scene-0061]}\n")
    child = tmp_path / "child.yaml"
    child.write_text("base: run.yaml\nvlm: {temperature: 0.0}\nscenes: {names: [scene-0103]}\n")
    assert load_scenes_config(run).names == ["scene-0061"]
    assert load_scenes_config(child).names == ["scene-0103"]
    assert load_scenes_config(child, ["scenes.names=[scene-0553]"]).names == ["scene-0553"]
    assert load_scenes_config(Path("configs/vlm_mpc.yaml")).source == "synthetic"
    bad = tmp_path / "bad.yaml"
    bad.write_text("scenez: {source: synthetic}\nmpc: {backend: daqp}\n")
    with pytest.raises(ConfigError, match="scenez: unknown key"):
        load_scenes_config(bad)
    with pytest.raises(ConfigError, match="scenes.sourse: unknown key"):
        load_scenes_config(run, ["scenes.sourse=x"])


def test_cli_scenes_and_api_take_a_run_config():
    from typer.testing import CliRunner

    from vlmmpc import api
    from vlmmpc.cli import app

    res = CliRunner().invoke(app, ["scenes", "--config", "configs/vlm_mpc_no_env.yaml", "--name", "scene-0061"])
    assert res.exit_code == 0, res.output
    assert "scene-0061" in res.output
    assert [s.name for s in api.load_scenes("configs/mpc.yaml", names=["scene-0103"])] == ["scene-0103"]

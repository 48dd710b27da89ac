from pathlib import Path

import pytest

from vlmmpc.config import ConfigError, ScenesFileConfig, load_config


def test_defaults_and_overrides(tmp_path):
    cfg = load_config(None, ScenesFileConfig, ["scenes.build.corridor_half_width=2.0",
                                               "scenes.names=[scene-0061]"])
    assert cfg.scenes.build.corridor_half_width == 2.0
    assert cfg.scenes.names == ["scene-0061"]
    assert cfg.scenes.resolved_dataroot() == Path("data/synthetic")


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

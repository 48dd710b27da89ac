"""Paths in configs resolve from the config file's folder, whatever the current directory; the
synthetic set is generated only where the config says, loudly (issue #12 item 5)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from vlmmpc.cli import app
from vlmmpc.config import ConfigError, ScenesFileConfig, load_config
from vlmmpc.experiment import RunConfig

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
MPC_CONFIG = ROOT / "configs" / "mpc.yaml"
pytestmark = pytest.mark.filterwarnings("ignore:.*CAM_FRONT files are missing")


def _write(path: Path, doc: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc))
    return path


def test_relative_paths_resolve_from_each_files_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / "a" / "base.yaml", {"memory": "mem/m.yaml", "scenes": {"dataroot": "../data/set"},
                                          "vlm": {"model_path": "models/x.gguf"}})
    child = _write(tmp_path / "b" / "c" / "child.yaml", {
        "base": "../../a/base.yaml", "prompts": "tpl",
        "controllers": [{"name": "real_world"}, {"name": "vlm_mpc", "label": "v2", "vlm": {"model_path": "~/p.gguf"}}],
        "environment": {"checkpoint": "package:clip.pt"}, "vlm": {"cache": "answers.sqlite"}})
    cfg = load_config(child, RunConfig)
    assert cfg.memory == tmp_path / "a" / "mem" / "m.yaml"
    assert cfg.scenes.dataroot == tmp_path / "data" / "set"
    assert cfg.vlm.model_path == tmp_path / "a" / "models" / "x.gguf"
    assert cfg.prompts == tmp_path / "b" / "c" / "tpl"
    assert cfg.controllers[1].vlm["model_path"] == str(Path("~/p.gguf").expanduser())
    assert str(cfg.environment.checkpoint) == "package:clip.pt"  # shipped files are left alone
    assert cfg.vlm.cache == str(tmp_path / "b" / "c" / "answers.sqlite")
    assert load_config(child, RunConfig, ["vlm.cache=none"]).vlm.cache == "none"  # a keyword, not a path
    # --set is a command line: relative to the current directory
    cfg = load_config(child, RunConfig, ["memory=other.yaml"])
    assert cfg.memory == Path("other.yaml")
    # the same from another directory
    monkeypatch.chdir(tmp_path / "b")
    assert load_config(child, RunConfig).memory == tmp_path / "a" / "mem" / "m.yaml"


def test_a_path_only_found_from_the_current_directory_is_used_with_a_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mem.yaml").write_text("x")
    cfg_file = _write(tmp_path / "configs" / "x.yaml", {"memory": "mem.yaml"})
    with caplog.at_level(logging.WARNING, logger="vlmmpc.config"):
        cfg = load_config(cfg_file, RunConfig)
    assert cfg.memory == tmp_path / "mem.yaml"
    assert "relative to its folder — write memory: ../mem.yaml" in caplog.text


def test_shipped_configs_read_their_files_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = load_config(MPC_CONFIG, RunConfig)
    assert str(cfg.memory) == "package:memory/paper_table2.yaml"  # shipped with the package
    from vlmmpc.memory import ReferenceMemory

    assert len(ReferenceMemory.load(cfg.memory).cells) == 8
    for rel in ("scenes_authors.yaml", "paper/gap_cost_authors.yaml"):  # their folders, from any directory
        c = load_config(ROOT / "configs" / rel, RunConfig if "/" in rel else ScenesFileConfig).scenes
        assert c.dataroot == ROOT.parent / "shared" / "data" / "authors-example-scenes"
    scenes = load_config(ROOT / "configs" / "scenes.yaml", ScenesFileConfig).scenes
    assert scenes.dataroot is None  # generated on first use, into the cache


def test_run_from_another_directory(small_synth, tmp_path, monkeypatch):
    work = tmp_path / "elsewhere"
    work.mkdir()
    monkeypatch.chdir(work)
    res = runner.invoke(app, ["run", "--config", str(MPC_CONFIG), "--out", "out",
                              "--set", f"scenes.dataroot={small_synth}", "--set", "scenes.names=[scene-0061]",
                              "--set", "mpc.backend=qpoases"])
    assert res.exit_code == 0, res.output
    man = json.loads((work / "out" / "manifest.json").read_text())
    assert man["memory"] == "package:memory/paper_table2.yaml"
    assert sorted(p.name for p in work.iterdir()) == ["out"]  # no dataset, nothing else, written here


def test_synthetic_set_is_generated_only_at_its_default_place_and_says_where(tmp_path, monkeypatch):
    work = tmp_path / "elsewhere"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("VLMMPC_CACHE", str(tmp_path / "cache"))
    res = runner.invoke(app, ["scenes", "--config", str(ROOT / "configs" / "scenes.yaml"), "--json",
                              "--set", "scenes.synthetic.n_scenes=1", "--set", "scenes.synthetic.images=false"])
    assert res.exit_code == 0, res.output
    where = tmp_path / "cache" / "synthetic" / "v1.0-mini-n1-seed0-noise1-20s-noimages"
    assert (where / "v1.0-mini" / "scene.json").is_file()
    assert f"generating the synthetic set (1 scenes, seed 0) into {where}" in " ".join(res.stderr.split())
    assert list(work.iterdir()) == []
    # the second time it is only read
    res = runner.invoke(app, ["scenes", "--config", str(ROOT / "configs" / "scenes.yaml"), "--json",
                              "--set", "scenes.synthetic.n_scenes=1", "--set", "scenes.synthetic.images=false"])
    assert res.exit_code == 0 and "generating" not in res.stderr


def test_a_misspelt_synthetic_dataroot_is_an_error_not_a_new_dataset(small_synth, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    typo = small_synth.parent / (small_synth.name + "x")
    res = runner.invoke(app, ["run", "--config", str(MPC_CONFIG), "--out", str(tmp_path / "out"),
                              "--set", f"scenes.dataroot={typo}", "--set", "mpc.backend=qpoases"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    assert f"scenes.dataroot {typo} does not exist" in msg and f"did you mean {small_synth}" in msg
    assert f"vlmmpc synth --out {typo} --scenes 16 --seed 0" in msg and "leave scenes.dataroot unset" in msg
    assert not typo.exists()
    # a folder that exists but holds no dataset is not written into either
    (tmp_path / "mine").mkdir()
    res = runner.invoke(app, ["scenes", "--dataroot", str(tmp_path / "mine"), "--source", "synthetic"])
    assert res.exit_code == 2 and "has no v1.0-mini/ folder" in res.stderr
    assert list((tmp_path / "mine").iterdir()) == []


def test_a_missing_memory_suggests_something_else(tmp_path):
    cfg_file = _write(tmp_path / "c" / "run.yaml", {"base": str(MPC_CONFIG), "memory": "nomem.yaml"})
    res = runner.invoke(app, ["run", "--config", str(cfg_file), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    msg = " ".join(res.stderr.split())
    missing = str(tmp_path / "c" / "nomem.yaml")
    assert f"memory file {missing} does not exist" in msg and msg.count(missing) == 1
    assert "leave it unset" in msg and "vlmmpc build-memory" in msg
    assert not (tmp_path / "out" / "results").exists()  # found before any scene loads


def test_config_errors_name_the_file(tmp_path):
    bad = _write(tmp_path / "c.yaml", {"base": "nope.yaml"})
    with pytest.raises(ConfigError, match=r"base nope.yaml does not exist \(looked for .*nope.yaml\)"):
        load_config(bad, RunConfig)


def test_prompt_templates_can_be_copied_out_to_edit(tmp_path):
    from vlmmpc.prompting.generator import DEFAULT_TEMPLATE_DIR, PromptGenerator

    res = runner.invoke(app, ["prompts", "--out", str(tmp_path / "tpl")])
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in (tmp_path / "tpl").iterdir())
    assert names == sorted(p.name for p in DEFAULT_TEMPLATE_DIR.glob("*.j2")) and "system.j2" in names
    assert PromptGenerator(tmp_path / "tpl").template_dir == tmp_path / "tpl"
    res = runner.invoke(app, ["prompts", "--out", str(tmp_path / "tpl")])
    assert res.exit_code == 2 and "--force" in res.stderr
    assert runner.invoke(app, ["prompts", "--out", str(tmp_path / "tpl"), "--force"]).exit_code == 0

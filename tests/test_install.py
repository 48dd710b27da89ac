"""A non-editable install works from any folder: the default memory and the prompt templates are
package data, not files of the checkout (issue #12 item 6)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """``pip install .`` (no dependencies: they come from this environment) of a copy of the
    checkout into a folder of its own; returns that folder (a ``--target`` site)."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src_copy"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "MANIFEST.in"):
        shutil.copy2(ROOT / name, src / name)
    for name in ("src", "configs"):  # with their links: resources/configs -> configs, configs/memory -> resources
        shutil.copytree(ROOT / name, src / name, symlinks=True,
                        ignore=shutil.ignore_patterns("*.egg-info", "__pycache__", "*.pyc"))
    site = tmp / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                          "--no-index", "--quiet", "--target", str(site), str(src)],
                         capture_output=True, text=True, timeout=600, cwd=tmp)
    assert res.returncode == 0, res.stdout + res.stderr
    return site


def _vlmmpc(site: Path, cwd: Path, *args: str, cache: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site), "VLMMPC_CACHE": str(cache)}
    return subprocess.run([sys.executable, "-c", "from vlmmpc.cli import app; app()", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def _python(site: Path, cwd: Path, code: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(site)}
    res = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return res.stdout


@pytest.mark.slow
def test_installed_package_ships_its_memory_and_templates(installed, tmp_path):
    res = installed / "vlmmpc" / "resources"
    assert (res / "memory" / "paper_table2.yaml").is_file()
    assert {p.name for p in (res / "prompts").glob("*.j2")} >= {"system.j2", "initial.j2", "update.j2", "cot.j2",
                                                                  "action.j2", "action_system.j2"}
    out = _python(installed, tmp_path, "import vlmmpc, vlmmpc.memory as m, vlmmpc.prompting as p; "
                                       "print(vlmmpc.__file__); print(m.DEFAULT_MEMORY); print(p.DEFAULT_TEMPLATE_DIR); "
                                       "print(len(m.ReferenceMemory.load().cells)); "
                                       "print(len(m.ReferenceMemory.load('package:memory/paper_table2.yaml').cells))")
    lines = out.split()
    assert all(line.startswith(str(installed)) for line in lines[:3]), out  # not the checkout's files
    assert lines[3:] == ["8", "8"]


@pytest.mark.slow
def test_installed_run_of_the_packaged_config_from_an_unrelated_folder(installed, small_synth, tmp_path):
    work = tmp_path / "unrelated"
    work.mkdir()
    assert (installed / "vlmmpc" / "resources" / "configs" / "mpc.yaml").is_file()  # the examples ship too
    res = _vlmmpc(installed, work, "run", "--config", "package:configs/mpc.yaml", "--out", "out",
                  "--set", f"scenes.dataroot={small_synth}", "--set", "scenes.names=[scene-0061]",
                  "--set", "mpc.backend=qpoases", cache=tmp_path / "cache")
    assert res.returncode == 0, res.stdout + res.stderr
    man = json.loads((work / "out" / "manifest.json").read_text())
    assert man["status"] == "complete" and man["memory"] == "package:memory/paper_table2.yaml"
    assert len(list((work / "out" / "results").glob("*.json"))) == 2


@pytest.mark.slow
def test_installed_templates_can_be_copied_out_and_edited(installed, tmp_path):
    res = _vlmmpc(installed, tmp_path, "prompts", "--out", "tpl", cache=tmp_path / "cache")
    assert res.returncode == 0, res.stdout + res.stderr
    system = tmp_path / "tpl" / "system.j2"
    system.write_text("EDITED {{ v_max }}\n" + system.read_text())
    code = ("from vlmmpc.prompting import PromptGenerator as G\n"
            "class S:\n    t = 0.0\n    def text(self): return 'speed 4 m/s'\n"
            "p = G('tpl', v_max=12.0).initial(None, None, S())\n"
            "print(p.system.splitlines()[0])\n"
            "print(G().initial(None, None, S()).system.splitlines()[0])\n")
    first, shipped = _python(installed, tmp_path, code).splitlines()[:2]
    assert first == "EDITED 12.0" and not shipped.startswith("EDITED")  # the copy is used, the shipped one kept
    res = _vlmmpc(installed, tmp_path, "prompts", "--out", "tpl", cache=tmp_path / "cache")
    assert res.returncode == 2 and "--force" in res.stderr

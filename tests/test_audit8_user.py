"""Eighth audit, the user's view (helper user8): crashes while the run's summaries or the
synthetic set are written, and the notebook API's errors for a wrong argument type.

Each test fails on the code audited (a2df61f) for the defect its docstring names."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pandas as pd
import pytest

import vlmmpc as vm
from vlmmpc.data.synthetic import generate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("user8_ds")
    generate(root, n_scenes=2, seed=0, images=False)
    return root


def _scene(root: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no camera image" (written with images=False)
        return vm.load_scenes(dataroot=root, source="synthetic", names=["scene-0061"])[0]


def test_ctrl_c_while_metrics_csv_is_written_keeps_the_complete_file(two_scenes, tmp_path, monkeypatch):
    """metrics.csv (like calls.csv, tables/*.csv and report.md) is written in place with
    ``DataFrame.to_csv`` (experiment._write_tables_of_rows), not through fileio.atomic_write as
    the results and the manifest are. A Ctrl-C (or SIGKILL) while a re-run of a finished folder
    rewrites it leaves a truncated metrics.csv, and ``vm.load_run`` reads that as the run's
    results without a word (here 1 of 4 rows; the manifest says "interrupted", which load_run
    does not look at). Expected: the complete previous file (an atomic write), or load_run
    refusing / warning about an interrupted folder — never 1 row read as the whole run."""
    out = tmp_path / "run"
    ov = [f"scenes.dataroot={two_scenes}", "executor.kind=serial"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = vm.run(ROOT / "configs/mpc.yaml", out, overrides=ov)
    assert len(first.metrics) == 4

    real = pd.DataFrame.to_csv

    def interrupted(self, path_or_buf=None, *a, **kw):
        # metrics.csv itself, or the temporary file it is written to before it replaces it
        if isinstance(path_or_buf, (str, Path)) and "metrics.csv" in Path(path_or_buf).name:
            real(self.iloc[:1], path_or_buf, *a, **kw)  # what was on disk when Ctrl-C came
            raise KeyboardInterrupt
        return real(self, path_or_buf, *a, **kw)

    monkeypatch.setattr(pd.DataFrame, "to_csv", interrupted)
    with warnings.catch_warnings(), pytest.raises(KeyboardInterrupt):
        warnings.simplefilter("ignore")
        vm.run(ROOT / "configs/mpc.yaml", out, overrides=ov)  # the same command again (a resume)
    monkeypatch.undo()
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    with pytest.warns(UserWarning, match="not complete"):  # and load_run says the run is not complete
        again = vm.load_run(out)
    assert again.status == "interrupted"
    assert len(again.metrics) == 4, (
        f"load_run read a truncated metrics.csv of an interrupted run as complete: {len(again.metrics)} of 4 rows")


def test_synthetic_set_interrupted_while_its_tables_are_written_is_regenerated(tmp_path, monkeypatch):
    """The synthetic set generated on first use (scenes.dataroot unset) counts as present as soon
    as ``<version>/scene.json`` exists (sources.ensure_synthetic), but generate() writes
    scene.json before sensor.json, visibility.json and synthetic_ground_truth.json. A Ctrl-C (or
    SIGKILL) between them leaves a cache folder that every later run takes as the set and fails
    on ("lacks table(s) sensor.json, visibility.json … regenerate with `vlmmpc synth`"), and
    `vlmmpc synth --out <that folder> --force` refuses it (no ground-truth file: "a nuScenes-format
    dataset that `vlmmpc synth` did not write"): the user must find and delete the folder by
    hand. Expected: the next load regenerates the set (scene.json or the ground truth written
    last as the completeness mark, or the set written to a temporary folder and renamed)."""
    import vlmmpc.data.synthetic as S
    from vlmmpc.config import ScenesConfig
    from vlmmpc.data.sources import load_configured_scenes

    monkeypatch.setenv("VLMMPC_CACHE", str(tmp_path / "cache"))
    cfg = ScenesConfig.model_validate({"source": "synthetic", "synthetic": {"n_scenes": 2, "images": False}})
    real = S._write_json

    def ctrl_c_after_scene_json(path, obj, indent=None):
        if Path(path).name == "sensor.json":
            raise KeyboardInterrupt
        return real(path, obj, indent)

    monkeypatch.setattr(S, "_write_json", ctrl_c_after_scene_json)
    with warnings.catch_warnings(), pytest.raises(KeyboardInterrupt):
        warnings.simplefilter("ignore")
        load_configured_scenes(cfg)
    monkeypatch.setattr(S, "_write_json", real)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_configured_scenes(cfg)  # the next run
    assert [s.name for s in scenes] == ["scene-0061", "scene-0103"]


def test_simulate_with_a_scene_name_says_it_wants_a_scene(two_scenes):
    """``vm.simulate("scene-0061")`` (a notebook user passing the name) raises
    ``AttributeError: 'str' object has no attribute 'ego'`` from inside api.simulate. Expected:
    a TypeError saying a ``vm.Scene`` (from ``vm.load_scenes``) is needed and what was given."""
    with pytest.raises(TypeError, match="Scene"):
        vm.simulate("scene-0061", mpc={"backend": "daqp"})


def test_simulate_with_a_controller_name_as_policy_says_what_a_policy_is(two_scenes):
    """``vm.simulate(scene, policy="vlm_mpc")`` raises ``AttributeError: 'str' object has no
    attribute 'update_interval'`` deep in sim/loop.py. Expected: a TypeError naming
    ``UpperLayerPolicy`` (docs/api.md: "policy: an upper layer (see vlmmpc.sim.UpperLayerPolicy)")."""
    scene = _scene(two_scenes)
    theta = vm.DrivingParams(N=10, R=1.5, Q_h=2.0, v_d=6.0, h_d=2.0)
    with pytest.raises(TypeError, match="UpperLayerPolicy"):
        vm.simulate(scene, theta=theta, policy="vlm_mpc", mpc={"backend": "daqp"})


def test_simulate_with_theta_as_a_string_names_the_type(two_scenes):
    """A θ given as a string is split into its characters (api._theta → DrivingParams.from_list):
    ``theta="9,1,1.68,2.75,6.44,2.6"`` says "expected 6 values …, got 24" and ``theta="912345"``
    "N must be an integer, got '9'" — the same letter-splitting the third audit fixed for
    ``load_scenes(names=...)``. Expected: an error that says a str is not a θ and lists the
    accepted forms (DrivingParams, dict, [N, Q, R, Q_h, v_d, h_d])."""
    scene = _scene(two_scenes)
    for bad in ("9,1,1.68,2.75,6.44,2.6", "912345"):
        with pytest.raises((TypeError, ValueError), match=r"\bstr\b"):
            vm.simulate(scene, theta=bad, mpc={"backend": "daqp"})

"""`vlmmpc build-memory`, fifth audit (2026-12-22): a helper recomputed every statistic of nine
calibrations independently (all agreed) and found where the memory, the figures and the messages
said something else. Each test failed on the code before. The fits are real but tiny (a budget of
a few replays); the rows a test needs are then edited through ``fit_scene``."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import vlmmpc.calibrate as C
from vlmmpc import calibration_stats as CS
from vlmmpc.cli import app
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate

TINY = {"executor": {"kind": "serial"}, "calibration": {"popsize": 2, "maxiter": 1, "max_rmse": 100}}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    p = tmp_path_factory.mktemp("mem5")
    generate(p, n_scenes=8, seed=5, images=False)
    return p


@pytest.fixture(scope="module")
def scenes(root, tmp_path_factory):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenes(root, cache_dir=tmp_path_factory.mktemp("c"))


def _patched(monkeypatch, edit):
    orig = C.fit_scene

    def fit(scene, cfg):
        row = orig(scene, cfg)
        edit(scene, row)
        return row

    monkeypatch.setattr(C, "fit_scene", fit)


def test_a_parameter_no_scene_identifies_is_one_pooled_mean_in_every_cell(scenes, tmp_path, monkeypatch):
    """R identified by no kept scene: the memory said "the mean of all kept fits, in every cell"
    but a chance Welch p < α on those arbitrary values split it by night (2.10 / 0.69)."""
    def edit(scene, row):
        row["identified_R"] = False
        row["R"] = 0.5 if scene.tags.night else 3.0  # as different as arbitrary values can be

    _patched(monkeypatch, edit)
    cfg = C.BuildMemoryConfig.model_validate(TINY)
    res = C.build_memory(cfg, tmp_path / "out", scenes=scenes, force=True)
    df, mem, tests = res["calibration"], res["memory"], res["tests"]
    kept = df[df["kept"]]
    assert kept["night"].nunique() == 2  # both sides present: the split was possible
    assert {round(th.R, 9) for th in mem.cells.values()} == {round(float(kept["R"].mean()), 9)}
    r = tests[tests["param"] == "R"]
    assert r["welch_p"].isna().all() and r["mwu_p"].isna().all()
    assert (r["note"] == CS.UNIDENTIFIED_NOTE).all()
    assert mem.meta["significant"]["R"] == [] and "R" in mem.meta["identified_by_no_scene"]


def test_the_cell_histograms_show_the_scenes_the_memory_uses(scenes, tmp_path, monkeypatch):
    """The histograms were drawn from the table before pooling: "no usable scene" for a parameter
    the memory had pooled from every kept fit, and without the θ̄ lines."""
    seen = {}
    _patched(monkeypatch, lambda scene, row: row.__setitem__("identified_N", False))
    monkeypatch.setattr(CS, "plot_cell_histograms", lambda df, path, merged=None: seen.update(df=df, merged=merged))
    res = C.build_memory(C.BuildMemoryConfig.model_validate(TINY), tmp_path / "out", scenes=scenes, force=True)
    n_kept = int(res["calibration"]["kept"].sum())
    assert len(CS.usable(seen["df"], "N")) == n_kept > 0
    assert seen["merged"] is not None and set(seen["merged"]["cells"]) == set(CS.CELLS)


def test_the_memory_holds_the_q_the_fits_used(scenes, tmp_path):
    cfg = C.BuildMemoryConfig.model_validate({**TINY, "calibration": {**TINY["calibration"], "Q": 2.0}})
    res = C.build_memory(cfg, tmp_path / "out", scenes=scenes[:4], force=True)
    assert (res["calibration"]["Q"] == 2.0).all()
    assert {th.Q for th in res["memory"].cells.values()} == {2.0}


def test_a_scene_whose_fit_loss_is_nan_is_dropped_saying_why(scenes, tmp_path, monkeypatch):
    bad = scenes[1].name
    _patched(monkeypatch, lambda scene, row: row.__setitem__("rmse", math.nan) if scene.name == bad else None)
    res = C.build_memory(C.BuildMemoryConfig.model_validate(TINY), tmp_path / "out", scenes=scenes[:4], force=True)
    row = res["calibration"].set_index("scene_name").loc[bad]
    assert not row["kept"] and "not a number" in row["drop_reason"]
    assert any(d.startswith(f"{bad}: ") and d != f"{bad}: " for d in res["dropped"])


def test_an_empty_cell_names_the_parameters_it_lacks(root, tmp_path, monkeypatch):
    """"no usable scene" was printed for a cell with kept scenes of its own, where only v_d had
    no value in its merged pool."""
    # v_d differs by rain and by night; the rainy day scenes identify no v_d: cells (1, 0, ·) have
    # kept scenes of their own, but no v_d in their pool
    spec = [(0, 0, 5.0), (0, 0, 5.1), (0, 1, 7.0), (0, 1, 7.1), (1, 1, 12.0), (1, 1, 12.1),
            (1, 0, None), (1, 0, None), (1, 0, None)]
    mem = CS.build_memory(pd.DataFrame([
        {"scene_name": f"s{k}", "rain": bool(r), "night": bool(n), "intersection": False, "parking_lot": False,
         "N": 10, "Q": 1.0, "R": 1.0, "Q_h": 1.0, "v_d": v if v is not None else 1.0, "h_d": 1.5, "kept": True,
         **{f"identified_{p}": True for p in ("N", "R", "Q_h", "h_d")}, "identified_v_d": v is not None}
        for k, (r, n, v) in enumerate(spec)]),
        alpha=0.5, name="t", source="t", dataset="t", config_hash="t", dropped=[])
    assert mem.meta["empty_cell_missing"] and all(ps == ["v_d"] for ps in mem.meta["empty_cell_missing"].values())
    monkeypatch.setattr(C, "build_memory", lambda *a, **k: {
        "calibration": pd.DataFrame(), "tests": pd.DataFrame(), "memory": mem,
        "memory_path": tmp_path / "m.yaml", "dropped": [], "authors": None})
    out = CliRunner().invoke(app, ["build-memory", "--dataroot", str(root), "--out-dir", str(tmp_path / "o")])
    lines = [ln for ln in out.output.splitlines() if "empty cell" in ln]
    assert lines and all("no usable scene for v_d in its merged pool" in ln for ln in lines), out.output
    assert np.isfinite([th.v_d for th in mem.cells.values()]).all()

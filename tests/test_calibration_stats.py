"""Statistics of the calibration table and the reference memory built from it (SPEC §6)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from vlmmpc import calibration_stats as cs
from vlmmpc.memory import ReferenceMemory
from vlmmpc.types import DrivingParams

# scenes per (rain, night, intersection) cell; no scene in (1, 1, 1)
COUNTS = {(0, 0, 0): 20, (0, 0, 1): 20, (0, 1, 0): 8, (0, 1, 1): 8, (1, 0, 0): 8, (1, 0, 1): 8,
          (1, 1, 0): 8}
SEED = 1  # checked: with this seed exactly the designed effects are significant


def _row(k, r, n, i, **kw):
    row = dict(scene_token=f"tok{k:03d}", scene_name=f"scene-{k:04d}", rain=bool(r),
               night=bool(n), intersection=bool(i), parking_lot=False, N=9, Q=1.0, R=1.0,
               Q_h=2.0, v_d=7.0, h_d=2.0, rmse=0.3, rmse_s=0.5, rmse_v=0.2, evaluations=600,
               identified_N=True, identified_R=True, identified_Q_h=True, identified_v_d=True,
               identified_h_d=True, kept=True)
    row.update(kw)
    return row


def make_table(seed: int = SEED) -> pd.DataFrame:
    """Known structure: v_d 3 m/s lower with rain; h_d 0.8 s higher at intersections (only
    identified with a leader; otherwise at the bound 4.0); R depends on all three factors;
    N and Q_h have no effect. Plus 4 dropped scenes (kept False) with wild values, one of them
    in the otherwise empty cell (1, 1, 1)."""
    rng = np.random.default_rng(seed)
    rows, k = [], 0
    for (r, n, i), c in COUNTS.items():
        for _ in range(c):
            leader = bool(rng.random() < 0.75)
            rows.append(_row(
                k, r, n, i, N=int(rng.integers(5, 16)),
                R=float(np.clip(1.0 + 1.0 * r + 0.8 * n + 0.6 * i + rng.normal(0, 0.15), 0.1, 5)),
                Q_h=float(np.clip(2.0 + rng.normal(0, 0.6), 0.1, 5)) if leader else 5.0,
                v_d=float(np.clip(8.0 - 3.0 * r + rng.normal(0, 0.8), 0.5, 15)),
                h_d=float(np.clip(2.0 + 0.8 * i + rng.normal(0, 0.3), 0.5, 4)) if leader else 4.0,
                identified_Q_h=leader, identified_h_d=leader))
            k += 1
    for r, n, i in [(1, 1, 1), (0, 0, 0), (1, 0, 0), (0, 1, 0)]:
        rows.append(_row(k, r, n, i, N=15, R=5.0, Q_h=5.0, v_d=15.0, h_d=4.0, rmse=9.0,
                         kept=False))
        k += 1
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def table() -> pd.DataFrame:
    return make_table()


@pytest.fixture(scope="module")
def tests_df(table) -> pd.DataFrame:
    return cs.factor_tests(table)


def _good(table, param):
    return table[table["kept"] & table[f"identified_{param}"]]


def _test_row(tests, param, factor):
    sel = tests[(tests["param"] == param) & (tests["factor"] == factor)]
    assert len(sel) == 1
    return sel.iloc[0]


# --------------------------------------------------------------------------- usable / tests

def test_usable_excludes_dropped_unidentified_and_nonfinite(table):
    t = table.copy()
    t.loc[0, "v_d"] = np.nan
    u = cs.usable(t, "v_d")
    assert len(u) == 80 - 1  # 4 dropped rows and the NaN row out
    assert u["kept"].all() and np.isfinite(u["v_d"]).all()
    uh = cs.usable(t, "h_d")
    assert len(uh) == int((t["kept"] & t["identified_h_d"]).sum()) < 80
    assert uh["identified_h_d"].all()
    with pytest.raises(ValueError, match="unknown parameter"):
        cs.usable(t, "Q")


def test_factor_tests_shape_and_columns(tests_df):
    assert list(tests_df[["param", "factor"]].itertuples(index=False, name=None)) == [
        (p, f) for p in cs.PARAMS for f in cs.FACTORS]
    for col in ("n0", "n1", "mean0", "mean1", "std0", "std1", "welch_t", "welch_p", "mwu_u",
                "mwu_p", "note"):
        assert col in tests_df.columns
    assert tests_df["welch_p"].notna().all() and (tests_df["note"] == "").all()


def test_rain_significant_for_v_d_night_not(table, tests_df):
    rain = _test_row(tests_df, "v_d", "rain")
    assert rain["welch_p"] < 1e-3 and rain["mwu_p"] < 1e-3
    assert rain["mean1"] < rain["mean0"] - 2.0
    night = _test_row(tests_df, "v_d", "night")
    assert night["welch_p"] > 0.05 and night["mwu_p"] > 0.05
    assert _test_row(tests_df, "h_d", "intersection")["welch_p"] < 1e-3
    # the statistics are scipy's on the usable values
    from scipy import stats

    good = _good(table, "v_d")
    ref = stats.ttest_ind(good.loc[~good["rain"], "v_d"], good.loc[good["rain"], "v_d"],
                          equal_var=False)
    assert rain["welch_t"] == pytest.approx(ref.statistic)
    assert rain["welch_p"] == pytest.approx(ref.pvalue)
    mw = stats.mannwhitneyu(good.loc[~good["rain"], "v_d"], good.loc[good["rain"], "v_d"],
                            alternative="two-sided")
    assert rain["mwu_u"] == pytest.approx(mw.statistic)
    assert rain["mwu_p"] == pytest.approx(mw.pvalue)


def test_counts_exclude_dropped_and_unidentified(table, tests_df):
    kept = table[table["kept"]]
    v = _test_row(tests_df, "v_d", "rain")
    # unidentified h_d rows still count for v_d
    assert v["n0"] + v["n1"] == len(kept) == 80
    assert v["n1"] == int(kept["rain"].sum()) == 24
    h = _test_row(tests_df, "h_d", "intersection")
    good = _good(table, "h_d")
    assert h["n0"] + h["n1"] == len(good) < 80
    assert h["mean1"] == pytest.approx(good.loc[good["intersection"], "h_d"].mean())
    assert h["mean0"] == pytest.approx(good.loc[~good["intersection"], "h_d"].mean())
    assert h["std1"] == pytest.approx(good.loc[good["intersection"], "h_d"].std(ddof=1))
    # had the bound values 4.0 of the leaderless scenes entered, the mean would be higher
    all_kept = kept.loc[kept["intersection"], "h_d"].mean()
    assert all_kept > h["mean1"] + 0.1


def test_significant_structure(tests_df):
    sig = cs.significant(tests_df)
    assert sig == {"N": [], "R": ["rain", "night", "intersection"], "Q_h": [],
                   "v_d": ["rain"], "h_d": ["intersection"]}
    assert cs.significant(tests_df, test="mannwhitney") == sig
    with pytest.raises(ValueError, match="test must be one of"):
        cs.significant(tests_df, test="t")


def test_significant_modes_and_nan():
    t = pd.DataFrame({"param": ["v_d"] * 3 + ["R"] * 3, "factor": list(cs.FACTORS) * 2,
                      "welch_p": [0.01, 0.2, np.nan, 0.049, 0.05, np.nan],
                      "mwu_p": [0.2, 0.01, np.nan, 0.001, 0.04, 0.01]})
    assert cs.significant(t, test="welch") == {"R": ["rain"], "v_d": ["rain"]}
    assert cs.significant(t, test="mannwhitney") == {"R": ["rain", "night", "intersection"],
                                                     "v_d": ["night"]}
    assert cs.significant(t, test="either") == {"R": ["rain", "night", "intersection"],
                                                "v_d": ["rain", "night"]}
    assert cs.significant(t, test="both") == {"R": ["rain"], "v_d": []}
    assert cs.significant(t, alpha=0.001, test="either") == {"R": [], "v_d": []}


def _small(values_rain: list[float], values_dry: list[float], param="v_d", night=False):
    rows, k = [], 0
    for r, vals in ((1, values_rain), (0, values_dry)):
        for j, v in enumerate(vals):
            rows.append(_row(k, r, night, j % 2, **{param: v}))
            k += 1
    return pd.DataFrame(rows)


def test_n_below_two_gives_nan_and_note():
    t = _small([5.0], [7.0, 7.5, 8.0, 6.5, 7.2])  # one rain scene, no night scene
    res = cs.factor_tests(t)
    rain = _test_row(res, "v_d", "rain")
    assert (rain["n0"], rain["n1"]) == (5, 1)
    assert all(math.isnan(rain[c]) for c in ("welch_t", "welch_p", "mwu_u", "mwu_p", "std1"))
    assert rain["note"] == "n < 2 with rain"
    night = _test_row(res, "v_d", "night")
    assert night["n1"] == 0 and math.isnan(night["mean1"]) and math.isnan(night["welch_p"])
    assert night["note"] == "n < 2 with night"
    assert cs.significant(res, test="either")["v_d"] == []


def test_zero_variance_handled_without_warnings():
    # -W error: scipy must not be asked for a t test of two constant samples
    same = cs.factor_tests(_small([5.0, 5.0, 5.0], [5.0, 5.0, 5.0]))
    r = _test_row(same, "v_d", "rain")
    assert r["welch_p"] == 1.0 and r["mwu_p"] == 1.0 and r["welch_t"] == 0.0
    assert "equal constants" in r["note"]
    diff = cs.factor_tests(_small([5.0, 5.0, 5.0], [7.0, 7.0, 7.0]))
    r = _test_row(diff, "v_d", "rain")
    assert r["welch_p"] == 0.0 and r["welch_t"] == math.inf  # dry − rain > 0
    assert "different constants" in r["note"]
    assert 0.0 < r["mwu_p"] < 0.2  # Mann–Whitney stays finite
    # N is constant (9) everywhere in these tables: equal constants
    assert _test_row(diff, "N", "rain")["welch_p"] == 1.0


def test_bool_columns_from_csv_and_strings(table, tests_df, tmp_path):
    p = tmp_path / "calibration.csv"
    table.to_csv(p, index=False)
    back = pd.read_csv(p)
    pd.testing.assert_frame_equal(cs.factor_tests(back), tests_df)
    s = table.copy()
    for c in ("rain", "kept", "identified_h_d"):
        s[c] = s[c].map({True: "true", False: "False"})
    pd.testing.assert_frame_equal(cs.factor_tests(s), tests_df)
    bad = table.copy()
    bad["rain"] = bad["rain"].map({True: "wet", False: "dry"})
    with pytest.raises(ValueError, match="non-boolean"):
        cs.factor_tests(bad)
    with pytest.raises(ValueError, match="lacks column"):
        cs.factor_tests(table.drop(columns=["night"]))


# --------------------------------------------------------------------------- merging

@pytest.fixture(scope="module")
def merged(table, tests_df):
    return cs.merged_cells(table, tests_df)


def test_merged_v_d_shared_across_night_and_intersection(table, merged):
    c = merged["cells"]
    good = _good(table, "v_d")
    dry = good.loc[~good["rain"], "v_d"]
    wet = good.loc[good["rain"], "v_d"]
    for cell in cs.CELLS:
        e = c[cell]["v_d"]
        ref = wet if cell[0] else dry
        assert e["mean"] == pytest.approx(ref.mean())
        assert e["value"] == e["mean"]
        assert e["std"] == pytest.approx(ref.std(ddof=1))
        assert e["n"] == len(ref)
        assert e["pooled_over"] == ["night", "intersection"]
        assert e["significant_factors"] == ["rain"]
    assert c[(False, False, False)]["v_d"]["mean"] == c[(False, True, True)]["v_d"]["mean"]
    assert c[(False, False, False)]["v_d"]["mean"] - c[(True, False, False)]["v_d"]["mean"] > 2
    assert c[(False, True, False)]["v_d"]["own_n"] == 8
    assert c[(True, True, True)]["v_d"]["own_n"] == 0  # the dropped scene does not count


def test_merged_h_d_and_R_and_N_by_hand(table, merged):
    c = merged["cells"]
    good = _good(table, "h_d")
    at_int = good.loc[good["intersection"], "h_d"]
    # (1, 1, 1) has no scene of its own, but h_d only depends on intersection
    e = c[(True, True, True)]["h_d"]
    assert e["mean"] == pytest.approx(at_int.mean()) and e["n"] == len(at_int)
    assert e["pooled_over"] == ["rain", "night"] and e["own_n"] == 0
    # R: all factors significant → the cell's own scenes only
    kept = table[table["kept"]]
    own = kept[kept["rain"] & kept["night"] & ~kept["intersection"]]
    e = c[(True, True, False)]["R"]
    assert e["mean"] == pytest.approx(own["R"].mean()) and e["n"] == e["own_n"] == 8
    assert e["pooled_over"] == []
    # N: nothing significant → one pool, rounded to the nearest integer
    e = c[(False, True, False)]["N"]
    assert e["mean"] == pytest.approx(kept["N"].mean()) and e["n"] == 80
    assert isinstance(e["value"], int) and e["value"] == int(math.floor(kept["N"].mean() + 0.5))
    assert merged["n_scenes"][(False, False, False)] == 20
    assert merged["n_scenes"][(True, True, True)] == 0


def test_empty_cell_reported_not_filled(merged):
    cell = (True, True, True)
    assert merged["empty_cells"] == [cell]
    assert merged["missing"] == {cell: ["R"]}
    e = merged["cells"][cell]["R"]
    assert e["n"] == 0 and math.isnan(e["mean"]) and math.isnan(e["value"])


def test_significance_choice_changes_the_merge(table, tests_df):
    # with a tiny alpha nothing but the strongest effects survive; v_d stays split by rain
    m = cs.merged_cells(table, tests_df, alpha=1e-12)
    assert m["significant"]["v_d"] == ["rain"]
    assert m["cells"][(True, True, True)]["v_d"]["pooled_over"] == ["night", "intersection"]
    none = cs.merged_cells(table, tests_df, alpha=0.0)
    assert none["empty_cells"] == []
    assert all(none["cells"][c]["R"]["n"] == 80 for c in cs.CELLS)


# --------------------------------------------------------------------------- memory

@pytest.fixture(scope="module")
def memory(table):
    dropped = table.loc[~table["kept"], "scene_token"].tolist()
    return cs.build_memory(table, name="synthetic-test", source="test_calibration_stats",
                           dataset="synthetic 84 scenes", config_hash="abc123", dropped=dropped)


def test_memory_cells_and_extras(memory, merged):
    assert len(memory.cells) == 7 and (True, True, True) not in memory.cells
    for cell, th in memory.cells.items():
        m = merged["cells"][cell]
        assert isinstance(th, DrivingParams) and isinstance(th.N, int) and th.Q == 1.0
        assert th.N == m["N"]["value"]
        for p in ("R", "Q_h", "v_d", "h_d"):
            assert getattr(th, p) == pytest.approx(m[p]["mean"])
        ex = memory.extra[cell]
        assert ex["n_scenes"] == merged["n_scenes"][cell]
        assert ex["n_pooled"] == {p: m[p]["n"] for p in cs.PARAMS}
        assert ex["pooled_over"]["v_d"] == ["night", "intersection"]
        assert ex["std"]["v_d"] == pytest.approx(m["v_d"]["std"])
    meta = memory.meta
    assert meta["empty_cells"] == ["(rain=1, night=1, intersection=1)"]
    assert meta["empty_cell_missing"] == {"(rain=1, night=1, intersection=1)": ["R"]}
    assert meta["dropped_scenes"] == ["tok080", "tok081", "tok082", "tok083"]
    assert meta["alpha"] == 0.05 and meta["test"] == "welch" and meta["config_hash"] == "abc123"
    assert meta["p_values"]["v_d"]["rain"]["welch"] < 1e-3
    assert set(meta["p_values"]) == set(cs.PARAMS)
    assert meta["untested"] == {}


def test_lookup_of_empty_cell_raises(memory):
    with pytest.raises(KeyError, match="rain=1, night=1, intersection=1"):
        memory.lookup((True, True, True))
    assert memory.lookup((True, True, False)).R > memory.lookup((False, False, False)).R


def test_yaml_round_trip(memory, tmp_path):
    path = memory.save(tmp_path / "memory.yaml")
    back = ReferenceMemory.load(path)
    assert back.name == "synthetic-test" and back.source == "test_calibration_stats"
    assert set(back.cells) == set(memory.cells)
    for cell, th in memory.cells.items():
        assert back.cells[cell].as_dict() == pytest.approx(th.as_dict())
        assert back.extra[cell] == memory.extra[cell]
    for k in ("dataset", "config_hash", "alpha", "test", "p_values", "significant",
              "empty_cells", "dropped_scenes", "n_scenes_total", "n_scenes_kept"):
        assert back.meta[k] == memory.meta[k], k
    assert back.meta["n_scenes_total"] == 84 and back.meta["n_scenes_kept"] == 80
    with pytest.raises(KeyError):
        back.lookup((True, True, True))


def test_nan_p_values_written_as_null(tmp_path):
    t = _small([5.0, 5.5], [7.0, 7.5, 8.0, 6.5, 7.2])  # no night scene at all
    mem = cs.build_memory(t, name="small", source="", dataset="d", config_hash="h", dropped=[])
    text = mem.to_yaml()
    assert "nan" not in text.lower()
    back = ReferenceMemory.load(mem.save(tmp_path / "m.yaml"))
    assert back.meta["p_values"]["v_d"]["night"] == {"welch": None, "mannwhitney": None}
    assert back.meta["untested"]["v_d"] == ["night"]
    # night untestable → merged: night cells take the pooled values but own no scene
    assert back.extra[(True, True, False)]["n_scenes"] == 0
    wet_night, wet_day = back.cells[(True, True, False)], back.cells[(True, False, False)]
    assert wet_night.v_d == pytest.approx(wet_day.v_d)


# --------------------------------------------------------------------------- figures

def _png_ok(path, min_bytes=20_000):
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > min_bytes
    img = mpimg.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 600
    assert float(np.std(img[..., :3])) > 0.05  # not blank


def test_pvalue_heatmap_written(tests_df, tmp_path):
    out = cs.plot_pvalue_heatmap(tests_df, tmp_path / "fig4.png")
    _png_ok(out)
    # NaN p-values (hatched n/a) render too
    small = cs.factor_tests(_small([5.0], [7.0, 7.5, 8.0, 6.5, 7.2]))
    _png_ok(cs.plot_pvalue_heatmap(small, tmp_path / "fig4_nan.png"))


def test_cell_histograms_written(table, merged, tmp_path):
    _png_ok(cs.plot_cell_histograms(table, tmp_path / "hist.png", merged=merged))
    _png_ok(cs.plot_cell_histograms(table, tmp_path / "hist_plain.png"))


def test_cell_label():
    assert [cs.cell_label(c) for c in cs.CELLS] == [
        "S1 000", "S2 001", "S3 010", "S4 011", "S5 100", "S6 101", "S7 110", "S8 111"]


def test_the_note_of_a_parameter_no_scene_identifies_says_why():
    """Flat loss and missing excitation are different reasons (the second biases the value)."""
    from vlmmpc.calibrate import CalibrationSection, unidentified_note

    kept = pd.DataFrame({"sensitive_v_d": [True, False, True], "sensitive_N": [False, False, False]})
    vd = unidentified_note(kept, "v_d", CalibrationSection(min_excitation_s=4.0))
    assert "mean of all 3 kept fits" in vd and "reacts to it on 2 of them" in vd
    assert "4 s of free driving" in vd and "biased" in vd and "flat in it on the other 1" in vd
    n = unidentified_note(kept, "N", CalibrationSection())
    assert "flat in it on every kept scene" in n and "biased" not in n
    assert "following a moving vehicle" in unidentified_note(kept.rename(columns={"sensitive_v_d": "sensitive_h_d"}),
                                                            "h_d", CalibrationSection())

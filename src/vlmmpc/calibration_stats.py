"""Statistics of the per-scene calibration and the reference memory built from it (SPEC §6).

``vlmmpc build-memory`` fits θ = [N, Q, R, Q_h, v_d, h_d] per scene (Q fixed at 1) and writes
``calibration.csv``, one row per scene: ``scene_token, scene_name, rain, night, intersection,
parking_lot, N, Q, R, Q_h, v_d, h_d, rmse, rmse_s, rmse_v, evaluations, identified_N,
identified_R, identified_Q_h, identified_v_d, identified_h_d, kept``. This module turns that
table into

* :func:`factor_tests` — for each parameter and each scenario factor (rain, night,
  intersection), the two sides compared with Welch's t test and the Mann–Whitney U test;
* :func:`merged_cells` — the paper's procedure (§2.2.3): for each of the eight
  (rain, night, intersection) cells and each parameter, θ̄ is the mean over the scenes that share
  the cell's values of *that parameter's significant factors only*; non-significant factors
  are merged;
* :func:`build_memory` — a :class:`vlmmpc.memory.ReferenceMemory` with counts, spreads, the
  p-value matrix and the provenance; cells whose θ̄ cannot be formed are left out (never filled);
* :func:`plot_pvalue_heatmap` (paper Fig. 4) and :func:`plot_cell_histograms`.

Only *usable* values enter any statistic: the scene passed the fit-quality filter (``kept``),
the parameter is identifiable from the scene (``identified_<param>``, e.g. h_d and Q_h need a
leader) and the value is finite. A missing ``kept`` / ``identified_<param>`` column counts as
all true; the factor and parameter columns are required.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from vlmmpc.fileio import save_figure
from vlmmpc.memory import ReferenceMemory, _cell_name
from vlmmpc.types import DrivingParams

PARAMS = ("N", "R", "Q_h", "v_d", "h_d")
FACTORS = ("rain", "night", "intersection")
TESTS = ("welch", "mannwhitney", "either", "both")
CELLS: tuple[tuple[bool, bool, bool], ...] = tuple(
    (bool(r), bool(n), bool(i)) for r in (0, 1) for n in (0, 1) for i in (0, 1))
PARAM_LABELS = {"N": "N", "Q": "Q", "R": "R", "Q_h": "Q$^h$", "v_d": "v$^d$ (m/s)",
                "h_d": "h$^d$ (s)"}

Cell = tuple[bool, bool, bool]

_TRUE = {"true", "1", "yes", "y", "t", "1.0"}
_FALSE = {"false", "0", "no", "n", "f", "0.0", ""}


# --------------------------------------------------------------------------- helpers

def cell_label(cell: Cell) -> str:
    """``"S1 000"`` … ``"S8 111"``: the cell's number and its rain/night/intersection bits."""
    r, n, i = (int(bool(c)) for c in cell)
    return f"S{4 * r + 2 * n + i + 1} {r}{n}{i}"


def _to_bool(s: pd.Series, col: str, *, missing: bool | None) -> pd.Series:
    """A column as bools; accepts bools, 0/1 and "true"/"false" strings. ``missing``: the
    value of NaN entries (None → a NaN is an error)."""
    if s.dtype == bool:
        return s

    def conv(x: Any) -> bool:
        if x is None or (isinstance(x, float) and math.isnan(x)) or x is pd.NA:
            if missing is None:
                raise ValueError(f"calibration table: column {col!r} has a missing value")
            return missing
        if isinstance(x, (bool, np.bool_)):
            return bool(x)
        if isinstance(x, (int, float, np.integer, np.floating)) and x in (0, 1):
            return bool(x)
        t = str(x).strip().lower()
        if t in _TRUE:
            return True
        if t in _FALSE:
            return False
        raise ValueError(f"calibration table: column {col!r} has a non-boolean value {x!r}")

    return s.map(conv).astype(bool)


def _prepare(df: pd.DataFrame) -> pd.DataFrame:
    """A copy with factor / kept / identified_* columns as bool and parameters as float."""
    missing = [c for c in (*FACTORS, *PARAMS) if c not in df.columns]
    if missing:
        raise ValueError(f"calibration table lacks column(s) {', '.join(missing)} "
                         f"(has: {', '.join(map(str, df.columns))})")
    out = df.copy()
    for f in FACTORS:
        out[f] = _to_bool(out[f], f, missing=None)
    out["kept"] = _to_bool(out["kept"], "kept", missing=False) if "kept" in out else True
    for p in PARAMS:
        col = f"identified_{p}"
        out[col] = _to_bool(out[col], col, missing=False) if col in out else True
        out[p] = pd.to_numeric(out[p], errors="coerce").astype(float)
    return out


def usable(df: pd.DataFrame, param: str) -> pd.DataFrame:
    """Rows whose ``param`` enters the statistics: ``kept``, ``identified_<param>`` and a
    finite value (factor columns as bools, parameters as floats)."""
    if param not in PARAMS:
        raise ValueError(f"unknown parameter {param!r}; expected one of {', '.join(PARAMS)}")
    d = _prepare(df)
    ok = d["kept"] & d[f"identified_{param}"] & np.isfinite(d[param].to_numpy(dtype=float))
    return d.loc[ok]


def _std(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1)) if len(x) >= 2 else math.nan


def _two_sample(x0: np.ndarray, x1: np.ndarray) -> tuple[float, float, float, float, str]:
    """(welch_t, welch_p, mwu_u, mwu_p, note) for two samples with n ≥ 2 each."""
    const0, const1 = np.ptp(x0) == 0, np.ptp(x1) == 0
    if const0 and const1:
        if x0[0] == x1[0]:
            # identical constants: no difference at all (scipy would return NaN and warn)
            return 0.0, 1.0, len(x0) * len(x1) / 2.0, 1.0, "zero variance, equal constants"
        # two different constants: Welch's t is infinite. Mann–Whitney stays well defined
        # (the pooled ranks have two distinct values), so scipy computes it.
        t = math.copysign(math.inf, float(x0[0] - x1[0]))
        mw = stats.mannwhitneyu(x0, x1, alternative="two-sided")
        return t, 0.0, float(mw.statistic), float(mw.pvalue), \
            "zero variance on both sides, different constants (Welch p set to 0)"
    w = stats.ttest_ind(x0, x1, equal_var=False)
    mw = stats.mannwhitneyu(x0, x1, alternative="two-sided")
    return float(w.statistic), float(w.pvalue), float(mw.statistic), float(mw.pvalue), ""


# --------------------------------------------------------------------------- tests

UNIDENTIFIED_NOTE = "identified by no kept scene (any value fits as well): not tested, pooled over every cell"


def factor_tests(df: pd.DataFrame, untestable: tuple[str, ...] | list[str] = ()) -> pd.DataFrame:
    """One row per (param, factor), params in :data:`PARAMS` order, factors in
    :data:`FACTORS` order.

    Columns: ``param, factor, n0, n1`` (usable scenes without / with the factor), ``mean0,
    mean1, std0, std1`` (sample std, ddof = 1), ``welch_t, welch_p``
    (``scipy.stats.ttest_ind(x0, x1, equal_var=False)``), ``mwu_u, mwu_p``
    (``scipy.stats.mannwhitneyu(x0, x1, alternative="two-sided")``, U of the side without the
    factor) and ``note`` (empty, or why a statistic is missing / special). Fewer than 2 usable
    scenes on a side → NaN statistics and a note such as ``"n < 2 without rain"``. Zero
    variance on both sides: equal constants → t = 0, p = 1 for both tests; different constants
    → Welch t = ±inf, p = 0 (noted), Mann–Whitney computed as usual. ``untestable``:
    parameters no scene identifies (their fitted values are arbitrary): counts and means, but no
    test — a chance p < α would split their pool by cell (:data:`UNIDENTIFIED_NOTE`).
    """
    rows = []
    for p in PARAMS:
        u = usable(df, p)
        for f in FACTORS:
            x0 = u.loc[~u[f], p].to_numpy(dtype=float)
            x1 = u.loc[u[f], p].to_numpy(dtype=float)
            row: dict[str, Any] = {
                "param": p, "factor": f, "n0": len(x0), "n1": len(x1),
                "mean0": float(np.mean(x0)) if len(x0) else math.nan,
                "mean1": float(np.mean(x1)) if len(x1) else math.nan,
                "std0": _std(x0), "std1": _std(x1),
                "welch_t": math.nan, "welch_p": math.nan, "mwu_u": math.nan, "mwu_p": math.nan,
                "note": "",
            }
            short = [f"n < 2 {side} {f}" for side, x in (("without", x0), ("with", x1))
                     if len(x) < 2]
            if p in untestable:
                row["note"] = UNIDENTIFIED_NOTE
            elif short:
                row["note"] = "; ".join(short)
            else:
                (row["welch_t"], row["welch_p"], row["mwu_u"], row["mwu_p"],
                 row["note"]) = _two_sample(x0, x1)
            rows.append(row)
    out = pd.DataFrame(rows, columns=["param", "factor", "n0", "n1", "mean0", "mean1", "std0",
                                      "std1", "welch_t", "welch_p", "mwu_u", "mwu_p", "note"])
    return out.astype({"n0": int, "n1": int})


def _is_sig(row: pd.Series, alpha: float, test: str) -> bool:
    pw, pm = float(row["welch_p"]), float(row["mwu_p"])
    sw = bool(np.isfinite(pw) and pw < alpha)  # NaN p → not significant
    sm = bool(np.isfinite(pm) and pm < alpha)
    return {"welch": sw, "mannwhitney": sm, "either": sw or sm, "both": sw and sm}[test]


def _check_test(test: str) -> None:
    if test not in TESTS:
        raise ValueError(f"test must be one of {', '.join(TESTS)}, got {test!r}")


def significant(tests: pd.DataFrame, alpha: float = 0.05,
                test: str = "welch") -> dict[str, list[str]]:
    """Parameter → the factors whose p < ``alpha`` (in :data:`FACTORS` order; every parameter
    of ``tests`` is a key, possibly with an empty list). ``test``: ``"welch"``,
    ``"mannwhitney"``, ``"either"`` (any of the two) or ``"both"``. A NaN p is never
    significant."""
    _check_test(test)
    out: dict[str, list[str]] = {}
    params = [p for p in PARAMS if p in set(tests["param"])] + \
        [p for p in dict.fromkeys(tests["param"]) if p not in PARAMS]
    for p in params:
        sub = tests[tests["param"] == p]
        sig = {str(r["factor"]) for _, r in sub.iterrows() if _is_sig(r, alpha, test)}
        out[p] = [f for f in FACTORS if f in sig] + sorted(sig - set(FACTORS))
    return out


# --------------------------------------------------------------------------- merging

def _round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def merged_cells(df: pd.DataFrame, tests: pd.DataFrame, alpha: float = 0.05,
                 test: str = "welch") -> dict:
    """θ̄ of each of the 8 cells with non-significant factors merged (paper §2.2.3).

    For a cell c and parameter p with significant factors S_p (:func:`significant`), the pool
    is every usable scene (for p) with ``scene[f] == c[f]`` for f ∈ S_p. Returns::

        {"cells": {cell: {param: {"value": θ̄ (N rounded half up to an int), "mean": unrounded
                                  mean, "std": sample std (NaN if n < 2), "n": pool size,
                                  "own_n": usable scenes in exactly this cell,
                                  "significant_factors": S_p, "pooled_over": the other factors}}},
         "empty_cells": [cells where some parameter's pool is empty],
         "missing": {cell: [parameters with an empty pool]},
         "n_scenes": {cell: kept scenes in exactly this cell},
         "significant": S, "alpha": alpha, "test": test}

    Cells are ``(rain, night, intersection)`` tuples of bools in the order S1 000 … S8 111.
    An empty pool gives NaN value/mean/std and flags the cell; nothing is filled in.
    """
    _check_test(test)
    sig = significant(tests, alpha, test)
    d = _prepare(df)
    kept = d[d["kept"]]
    pools = {p: usable(d, p) for p in PARAMS}
    cells: dict[Cell, dict[str, dict]] = {}
    missing: dict[Cell, list[str]] = {}
    n_scenes: dict[Cell, int] = {}
    for cell in CELLS:
        own = np.ones(len(kept), dtype=bool)
        for f, v in zip(FACTORS, cell):
            own &= kept[f].to_numpy() == v
        n_scenes[cell] = int(own.sum())
        per: dict[str, dict] = {}
        for p in PARAMS:
            u = pools[p]
            s_p = sig.get(p, [])
            s_p = [f for f in FACTORS if f in s_p]
            sel = np.ones(len(u), dtype=bool)
            for f in s_p:
                sel &= u[f].to_numpy() == cell[FACTORS.index(f)]
            in_cell = np.ones(len(u), dtype=bool)
            for f, v in zip(FACTORS, cell):
                in_cell &= u[f].to_numpy() == v
            x = u.loc[sel, p].to_numpy(dtype=float)
            mean = float(np.mean(x)) if len(x) else math.nan
            value: float | int = mean
            if p == "N" and len(x):
                value = _round_half_up(mean)
            per[p] = {"value": value, "mean": mean, "std": _std(x), "n": int(len(x)),
                      "own_n": int(in_cell.sum()), "significant_factors": list(s_p),
                      "pooled_over": [f for f in FACTORS if f not in s_p]}
            if not len(x):
                missing.setdefault(cell, []).append(p)
        cells[cell] = per
    return {"cells": cells, "empty_cells": [c for c in CELLS if c in missing],
            "missing": missing, "n_scenes": n_scenes, "significant": sig, "alpha": alpha,
            "test": test}


# --------------------------------------------------------------------------- memory

def _yaml_float(x: Any) -> float | None:
    """A YAML-safe float: NaN → None; ±inf kept as a Python float (safe_dump writes .inf)."""
    if x is None:
        return None
    v = float(x)
    return None if math.isnan(v) else v


def build_memory(df: pd.DataFrame, *, alpha: float = 0.05, test: str = "welch", name: str,
                 source: str, dataset: str, config_hash: str,
                 dropped: list[str], untestable: tuple[str, ...] | list[str] = (),
                 Q: float = 1.0) -> ReferenceMemory:
    """The reference memory of a calibration table (SPEC §6).

    Cells whose θ̄ exists for every parameter get ``DrivingParams(N, Q=1, R, Q_h, v_d, h_d)``
    (validated against the bounds) and the extra keys ``n_scenes`` (kept scenes in exactly
    the cell), ``n_pooled`` / ``std`` / ``pooled_over`` (param → pool size / sample std, null
    if n < 2 / merged factors) and ``N_mean`` (the unrounded mean of N). The memory meta holds
    ``dataset, config_hash, alpha, test, significant`` (param → factors), ``p_values`` (param →
    factor → {welch, mannwhitney}, NaN as null), ``untested`` (param → factors without a
    Welch p, merged by default), ``n_scenes_total, n_scenes_kept``,
    ``empty_cells`` (readable names, as :meth:`ReferenceMemory.lookup` prints them),
    ``empty_cell_missing`` (name → parameters without a usable scene) and ``dropped_scenes``.
    Empty cells are omitted, so ``lookup`` on them raises ``KeyError``. Everything is plain
    Python, so ``save()`` / ``load()`` round-trips. ``untestable``: see :func:`factor_tests`
    (pooled over every cell). ``Q``: the fixed speed weight the fits used (SPEC §6: 1).
    """
    _check_test(test)
    tests = factor_tests(df, untestable)
    merged = merged_cells(df, tests, alpha, test)
    cells: dict[Cell, DrivingParams] = {}
    extra: dict[Cell, dict] = {}
    for cell in CELLS:
        if cell in merged["missing"]:
            continue
        per = merged["cells"][cell]
        th = DrivingParams(N=int(per["N"]["value"]), Q=float(Q), R=float(per["R"]["value"]),
                           Q_h=float(per["Q_h"]["value"]), v_d=float(per["v_d"]["value"]),
                           h_d=float(per["h_d"]["value"]))
        cells[cell] = th.validated()
        extra[cell] = {
            "n_scenes": int(merged["n_scenes"][cell]),
            "n_pooled": {p: int(per[p]["n"]) for p in PARAMS},
            "std": {p: _yaml_float(per[p]["std"]) for p in PARAMS},
            "pooled_over": {p: [str(f) for f in per[p]["pooled_over"]] for p in PARAMS},
            "N_mean": float(per["N"]["mean"]),
        }
    p_values: dict[str, dict[str, dict[str, float | None]]] = {}
    for _, r in tests.iterrows():
        p_values.setdefault(str(r["param"]), {})[str(r["factor"])] = {
            "welch": _yaml_float(r["welch_p"]), "mannwhitney": _yaml_float(r["mwu_p"])}
    d = _prepare(df)
    meta = {
        "dataset": str(dataset), "config_hash": str(config_hash), "alpha": float(alpha),
        "test": str(test),
        "significant": {p: [str(f) for f in fs] for p, fs in merged["significant"].items()},
        "p_values": p_values,
        # (param, factor) pairs without a p-value (n < 2 on a side): merged like a
        # non-significant factor, which is a default, not evidence
        "untested": {p: fs for p in PARAMS
                     if (fs := [f for f in FACTORS if p_values.get(p, {}).get(f, {})
                                .get("welch") is None])},
        "n_scenes_total": int(len(d)), "n_scenes_kept": int(d["kept"].sum()),
        "empty_cells": [_cell_name(c) for c in merged["empty_cells"]],
        "empty_cell_missing": {_cell_name(c): [str(p) for p in ps]
                               for c, ps in merged["missing"].items()},
        "dropped_scenes": [str(s) for s in dropped],
    }
    return ReferenceMemory(name, cells, source=source, extra=extra, meta=meta)


# --------------------------------------------------------------------------- figures

def _stars(p: float, alpha: float) -> str:
    if not np.isfinite(p):
        return ""
    return "***" if p < alpha / 50 else "**" if p < alpha / 5 else "*" if p < alpha else ""


def _fmt_p(p: float) -> str:
    if p == 0:
        return "0"
    return f"{p:.1e}" if p < 1e-3 else f"{p:.3f}"


def plot_pvalue_heatmap(tests: pd.DataFrame, path: str | Path, *, alpha: float = 0.05, Q: float = 1.0) -> Path:
    """Paper Fig. 4: p-values of each parameter (rows; Q greyed, "fixed at 1") against each
    factor (columns), Welch t | Mann–Whitney U side by side. Colour is log10 p (small p dark),
    each cell shows p and asterisks (* < α, ** < α/5, *** < α/50); a missing p is hatched grey
    with "n/a". Returns ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from matplotlib.patches import Rectangle

    rows = ["N", "Q", "R", "Q_h", "v_d", "h_d"]
    lo = -4.0
    norm = Normalize(vmin=lo, vmax=0.0)
    cmap = plt.get_cmap("YlOrRd_r")
    fig, axes = plt.subplots(1, 2, figsize=(9.4, 4.9), layout="constrained", sharey=True)
    lookup = {(str(r["param"]), str(r["factor"])): r for _, r in tests.iterrows()}
    for ax, (col, title) in zip(axes, (("welch_p", "Welch t test"),
                                       ("mwu_p", "Mann–Whitney U test"))):
        for i, p in enumerate(rows):
            for j, f in enumerate(FACTORS):
                if p == "Q":
                    ax.add_patch(Rectangle((j, i), 1, 1, fc="0.88", ec="white", lw=2))
                    continue
                r = lookup.get((p, f))
                pv = float(r[col]) if r is not None else math.nan
                if not np.isfinite(pv):
                    ax.add_patch(Rectangle((j, i), 1, 1, fc="0.8", ec="white", lw=2,
                                           hatch="///", fill=True))
                    ax.text(j + 0.5, i + 0.5, "n/a", ha="center", va="center", fontsize=10,
                            color="0.25", bbox={"fc": "0.8", "ec": "none", "pad": 1})
                    continue
                lv = max(math.log10(pv), lo) if pv > 0 else lo
                rgba = cmap(norm(lv))
                ax.add_patch(Rectangle((j, i), 1, 1, fc=rgba, ec="white", lw=2))
                lum = 0.299 * rgba[0] + 0.587 * rgba[1] + 0.114 * rgba[2]
                txt = _fmt_p(pv) + ("\n" + _stars(pv, alpha) if _stars(pv, alpha) else "")
                ax.text(j + 0.5, i + 0.5, txt, ha="center", va="center", fontsize=10,
                        color="white" if lum < 0.5 else "black",
                        fontweight="bold" if pv < alpha else "normal")
            if p == "Q":
                ax.text(len(FACTORS) / 2, i + 0.5, f"fixed at {Q:g} (not tested)", ha="center",
                        va="center", fontsize=9.5, color="0.35", style="italic")
        ax.set_xlim(0, len(FACTORS))
        ax.set_ylim(len(rows), 0)
        ax.set_xticks(np.arange(len(FACTORS)) + 0.5, FACTORS)
        ax.set_yticks(np.arange(len(rows)) + 0.5, [PARAM_LABELS[p] for p in rows])
        ax.tick_params(length=0)
        for s in ax.spines.values():
            s.set_visible(False)
        ax.set_title(title, fontsize=11)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    cb = fig.colorbar(sm, ax=list(axes), shrink=0.85, pad=0.02)
    la = math.log10(alpha) if alpha > 0 else lo
    std_ticks = {-4.0: "≤1e-4", -3.0: "0.001", -2.0: "0.01", -1.0: "0.1", 0.0: "1"}
    ticks = {t: lab for t, lab in std_ticks.items() if abs(t - la) > 0.15}
    ticks[la] = f"α={alpha:g}"
    cb.set_ticks(sorted(ticks), labels=[ticks[t] for t in sorted(ticks)])
    cb.ax.axhline(la, color="black", lw=1.2)
    cb.set_label("p-value (log scale)")
    fig.suptitle(f"p-values of the MPC parameters between the two sides of each factor\n"
                 f"* p < {alpha:g}   ** p < {alpha / 5:g}   *** p < {alpha / 50:g}   "
                 f"n/a: fewer than 2 usable scenes on a side", fontsize=11)
    path = Path(path)
    save_figure(fig, path, dpi=130)
    return path


def _bins(values: np.ndarray, integer: bool) -> np.ndarray:
    if integer:
        lo, hi = (math.floor(values.min()), math.ceil(values.max())) if len(values) else (0, 1)
        return np.arange(lo - 0.5, hi + 1.5, 1.0)
    if not len(values):
        return np.linspace(0.0, 1.0, 6)
    lo, hi = float(values.min()), float(values.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    k = int(np.clip(math.ceil(math.sqrt(len(values))), 4, 15))
    return np.linspace(lo, hi, k + 1)


def _cell_ranges(idx: list[int]) -> str:
    """[1, 2, 3, 5] → "S1–S3, S5"; all eight → "all cells"."""
    if len(idx) == len(CELLS):
        return "all cells"
    parts, start = [], idx[0]
    for a, b in zip(idx, idx[1:] + [None]):
        if b != a + 1:
            parts.append(f"S{start}" if start == a else f"S{start}–S{a}")
            start = b
    return ", ".join(parts)


def plot_cell_histograms(df: pd.DataFrame, path: str | Path, merged: dict | None = None) -> Path:
    """Histograms of the usable fitted values, one panel per parameter (N, R, Q_h, v_d, h_d),
    stacked with one colour per cell (legend ``S1 000`` … ``S8 111`` = rain/night/intersection,
    with the scene counts). N has one bin per integer, the others √n bins (4–15). With
    ``merged`` (:func:`merged_cells`), each distinct θ̄ is drawn as a dashed line labelled with
    the cells using it. Returns ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    colours = plt.get_cmap("tab10")(np.arange(8))
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.6), layout="constrained")
    flat = axes.ravel()
    d = _prepare(df)
    kept = d[d["kept"]]
    counts = {c: int(np.all([kept[f].to_numpy() == v for f, v in zip(FACTORS, c)], axis=0).sum())
              for c in CELLS}
    for k, p in enumerate(PARAMS):
        ax = flat[k]
        u = usable(d, p)
        vals = u[p].to_numpy(dtype=float)
        bins = _bins(vals, p == "N")
        data, cols = [], []
        for ci, cell in enumerate(CELLS):
            m = np.ones(len(u), dtype=bool)
            for f, v in zip(FACTORS, cell):
                m &= u[f].to_numpy() == v
            data.append(vals[m])
            cols.append(colours[ci])
        if len(vals):
            ax.hist(data, bins=bins, stacked=True, color=cols, edgecolor="white", lw=0.5)
        else:
            ax.text(0.5, 0.5, "no usable scene", transform=ax.transAxes, ha="center",
                    va="center", color="0.4")
        if p == "N":
            ax.set_xticks(np.arange(bins[0] + 0.5, bins[-1], 1.0 if len(bins) < 14 else 2.0))
        ax.yaxis.get_major_locator().set_params(integer=True)
        if merged is not None:
            groups: dict[float, list[int]] = {}
            for ci, cell in enumerate(CELLS):
                v = merged["cells"].get(cell, {}).get(p, {}).get("value", math.nan)
                if v is not None and np.isfinite(v):
                    groups.setdefault(round(float(v), 6), []).append(ci + 1)
            top = ax.get_ylim()[1]
            ax.set_ylim(0, top * (1.12 + 0.08 * min(len(groups), 4)))
            for g, (v, idx) in enumerate(sorted(groups.items())):
                ax.axvline(v, color="black", ls="--", lw=1.2)
                ax.text(v, top * (1.08 + 0.08 * (g % 4)), " θ̄ " + _cell_ranges(idx),
                        fontsize=8, ha="left", va="center",
                        bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.5})
        ax.set_title(f"{PARAM_LABELS[p]}  (n = {len(vals)} usable scenes)", fontsize=11)
        ax.set_xlabel(PARAM_LABELS[p])
        ax.set_ylabel("scenes")
        ax.grid(True, axis="y", color="0.9", lw=0.5)
        ax.set_axisbelow(True)
    leg_ax = flat[-1]
    leg_ax.axis("off")
    handles = [Patch(fc=colours[ci], label=f"{cell_label(c)}   ({counts[c]} kept scenes)")
               for ci, c in enumerate(CELLS)]
    if merged is not None:
        from matplotlib.lines import Line2D
        handles.append(Line2D([], [], color="black", ls="--", label="merged θ̄ (cells using it)"))
    leg_ax.legend(handles=handles, loc="center", title="cell: rain / night / intersection",
                  fontsize=10, title_fontsize=10, frameon=False)
    fig.suptitle("Fitted MPC parameters per scene, by scenario cell (usable scenes only)",
                 fontsize=12)
    path = Path(path)
    save_figure(fig, path, dpi=120)
    return path

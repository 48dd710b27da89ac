"""The paper's tables and Figure 7, from ``metrics.csv`` (SPEC §7).

``metrics.csv`` has one row per scene × controller with at least ``scene_token``,
``scene_name``, ``controller``, the scenario tags ``rain``, ``night``, ``intersection`` (bools)
and the per-run metrics (``min_pet`` — NaN = no car-following —, ``min_headway``,
``pet_paper``, ``rms_acc``, ``collision``, ``solver_failures``, …).

The scenario cells are the paper's: Scenario 1..8 = (rain, night, intersection) read as a
binary number 000, 001, …, 111 plus one, intersection the fastest-changing digit (TABLES 4, 5,
8). :func:`cell_table` aggregates one metric per controller × cell, :func:`to_markdown` prints it
in the paper's layout (three property rows above the controller rows), :func:`paper_numbers`
holds the published values for comparison and :func:`plot_va_distribution` draws Figure 7.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from vlmmpc.fileio import atomic_write_csv, atomic_write_text, save_figure

__all__ = [
    "CELLS", "CELL_COLUMNS", "PAPER_CONTROLLERS", "cell_counts", "cell_number", "cell_table", "format_cell",
    "paper_numbers", "plot_va_distribution", "to_markdown", "write_table",
]

TAGS = ("rain", "night", "intersection")

CELLS: tuple[tuple[bool, bool, bool], ...] = tuple(
    itertools.product((False, True), repeat=3))  # type: ignore[assignment]
"""The 8 scenario cells ``(rain, night, intersection)`` in the paper's order: ``CELLS[k]`` is
Scenario ``k + 1``."""

CELL_COLUMNS = pd.MultiIndex.from_tuples(
    [(k + 1, int(r), int(n), int(i)) for k, (r, n, i) in enumerate(CELLS)],
    names=["Scenario", "Rain", "Night", "Intersection"])
"""Column index of every cell table: one column per scenario, carrying its three properties."""

PAPER_CONTROLLERS = ("Real-world", "MPC", "LLM to Action", "LLM-MPC", "VLM-MPC")
"""Row order of the paper's TABLES 4 and 5."""

DASH = "—"


def cell_number(rain: bool, night: bool, intersection: bool) -> int:
    """Scenario number 1..8 of a cell: ``1 + 4·rain + 2·night + intersection``."""
    return 1 + 4 * int(bool(rain)) + 2 * int(bool(night)) + int(bool(intersection))


def _as_bool(col: pd.Series) -> pd.Series:
    """Tags as bools, whether they came as bools, 0/1 or "True"/"false" strings."""
    if col.dtype == bool:
        return col
    if pd.api.types.is_numeric_dtype(col):
        return col.fillna(0).astype(float) != 0
    low = col.astype(str).str.strip().str.lower()
    bad = ~low.isin(["true", "false", "1", "0", "1.0", "0.0", "yes", "no"])
    if bad.any():
        raise ValueError(f"column {col.name!r} is not boolean: {sorted(set(col[bad]))[:5]}")
    return low.isin(["true", "1", "1.0", "yes"])


def _with_cells(df: pd.DataFrame, need: Sequence[str]) -> pd.DataFrame:
    missing = [c for c in ("controller", *TAGS, *need) if c not in df.columns]
    if missing:
        raise KeyError(f"metrics table lacks column(s) {missing}")
    out = df.copy()
    tags = [_as_bool(out[c]) for c in TAGS]
    out["_cell"] = 1 + 4 * tags[0].astype(int) + 2 * tags[1].astype(int) + tags[2].astype(int)
    return out


def _controllers(df: pd.DataFrame, controllers: Sequence[str] | None) -> list[str]:
    return list(controllers) if controllers is not None else list(pd.unique(df["controller"]))


def cell_table(df: pd.DataFrame, value: str, agg: str | Callable = "min",
               controllers: Sequence[str] | None = None) -> pd.DataFrame:
    """One metric aggregated per controller × scenario cell, as in the paper's TABLES 4 and 5.

    ``df``: the metrics table (one row per scene × controller). ``value``: the column to
    aggregate. ``agg``: a pandas aggregation over the scenes of a cell — ``"min"`` (TABLE 4,
    minimum PET), ``"mean"`` (TABLE 5, mean RMS^a), ``"max"``, ``"median"``, ``"sum"`` (e.g.
    collisions), ``"count"`` or a callable. NaN values are skipped (a scene without
    car-following has no PET), so a cell is NaN — never 0 — when it has no scene or no value.
    ``controllers``: row order (default: order of first appearance); a listed controller
    without rows gives a row of NaN.

    Returns a DataFrame indexed by controller with :data:`CELL_COLUMNS` as columns (Scenario
    number, Rain, Night, Intersection), ``attrs`` holding ``value`` and ``agg``.
    """
    d = _with_cells(df, [value])
    rows = _controllers(d, controllers)
    col = d[value]
    if col.dtype == bool:
        d[value] = col.astype(int)
    grouped = d.groupby(["controller", "_cell"])[value].agg(agg)
    table = grouped.unstack("_cell") if len(grouped) else pd.DataFrame()
    table = table.reindex(index=rows, columns=range(1, 9))
    table.columns = CELL_COLUMNS
    table.index.name = "controller"
    table.attrs.update(value=value, agg=agg if isinstance(agg, str) else getattr(
        agg, "__name__", "agg"))
    return table


def cell_counts(df: pd.DataFrame, value: str | None = None,
                controllers: Sequence[str] | None = None) -> pd.DataFrame:
    """Number of scenes per controller × cell (int, 0 for an empty cell); with ``value``, the
    number of scenes where that column is not NaN (e.g. scenes with car-following for
    ``min_pet``). Same layout as :func:`cell_table`."""
    d = _with_cells(df, [value] if value else [])
    rows = _controllers(d, controllers)
    if value:
        d = d[d[value].notna()]
    counts = d.groupby(["controller", "_cell"]).size()
    table = counts.unstack("_cell") if len(counts) else pd.DataFrame()
    table = table.reindex(index=rows, columns=range(1, 9)).fillna(0).astype(int)
    table.columns = CELL_COLUMNS
    table.index.name = "controller"
    table.attrs.update(value=value or "scenes", agg="count")
    return table


# ---------------------------------------------------------------------------------------------
# Markdown / CSV
# ---------------------------------------------------------------------------------------------


def format_cell(x: object, floatfmt: str) -> str:
    """A table cell: NaN/None "—", a positive (negative) number too small for ``floatfmt``
    "< 0.01" ("> −0.01") rather than "0.00" — a 0.0008 s PET (a near miss) is not printed as the
    0 of an at-fault contact."""
    if x is None:
        return DASH
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        if np.isnan(x):
            return DASH
        if np.isinf(x):
            return "∞" if x > 0 else "−∞"
        text = format(float(x), floatfmt)
        if x != 0 and float(text) == 0 and floatfmt.endswith("f"):
            unit = format(10.0 ** -int(floatfmt[1:-1] or 6), floatfmt)
            return f"< {unit}" if x > 0 else f"> −{unit}"
        return text
    return str(x).replace("|", "\\|")


def _row(cells: Sequence[str]) -> str:
    return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"


def _rule(n: int) -> str:
    return "|" + "|".join(["---"] * n) + "|"


def _is_cell_table(table: pd.DataFrame) -> bool:
    return (isinstance(table.columns, pd.MultiIndex)
            and list(table.columns.names) == list(CELL_COLUMNS.names))


def to_markdown(table: pd.DataFrame, *, title: str, floatfmt: str = ".2f",
                caption: str | None = None, row_label: str | None = None) -> str:
    """A pipe table (no ``tabulate`` needed), NaN printed as "—".

    A :func:`cell_table` is printed in the paper's TABLE 4 layout: a header row with the
    cells (``rni`` codes: the paper's scenario numbers 1–8 in order), the three property rows (Rain/Night/Intersection as 0/1), then one row
    per controller, the first one labelled ``row_label`` (default ``"<agg> <value>"`` from the
    table's ``attrs``). Any other DataFrame is printed as a plain table with its index as the
    first column. ``title`` comes first, ``caption`` (if any) after the table.
    """
    lines = [title, ""]
    if _is_cell_table(table):
        cols = table.columns
        label = row_label or " ".join(
            str(table.attrs[k]) for k in ("agg", "value") if k in table.attrs) or "Value"
        # the cells named one way everywhere (`rni`, `-` for an unset tag); the paper's
        # Scenario 1-8 are the same columns in the same order (S1 `---` ... S8 `rni`)
        from vlmmpc.report import cell_code  # (report imports this module only inside its functions)

        codes = [cell_code(*map(int, vals))
                 for vals in zip(*(cols.get_level_values(k) for k in ("Rain", "Night", "Intersection")))]
        lines.append(_row(["", "Cell", *[f"`{c}`" for c in codes]]))
        lines.append(_rule(2 + len(cols)))
        for k, prop in enumerate(("Rain", "Night", "Intersection")):
            lines.append(_row(["Scenario property" if k == 0 else "", prop,
                               *[str(int(x)) for x in cols.get_level_values(prop)]]))
        for k, (name, vals) in enumerate(table.iterrows()):
            lines.append(_row([label if k == 0 else "", format_cell(name, floatfmt),
                               *[format_cell(x, floatfmt) for x in vals.tolist()]]))
    else:
        cols = [" / ".join(map(str, c)) if isinstance(c, tuple) else str(c)
                for c in table.columns]
        lines.append(_row([str(table.index.name or ""), *cols]))
        lines.append(_rule(1 + len(cols)))
        for name, vals in table.iterrows():
            lines.append(_row([format_cell(name, floatfmt), *[format_cell(x, floatfmt) for x in vals.tolist()]]))
    if caption:
        lines += ["", caption]
    return "\n".join(lines) + "\n"


def write_table(table: pd.DataFrame, out_dir: str | Path, stem: str, title: str,
                **markdown_kwargs) -> tuple[Path, Path]:
    """Write ``out_dir/stem.csv`` (full precision; a cell table has four header rows —
    Scenario, Rain, Night, Intersection — read it back with
    ``pd.read_csv(path, header=[0, 1, 2, 3], index_col=0)``) and ``out_dir/stem.md``
    (:func:`to_markdown`, extra keywords passed on). Returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / f"{stem}.csv", out / f"{stem}.md"
    atomic_write_csv(csv_path, table)
    atomic_write_text(md_path, to_markdown(table, title=title, **markdown_kwargs), encoding="utf-8")
    return csv_path, md_path


# ---------------------------------------------------------------------------------------------
# The paper's published numbers
# ---------------------------------------------------------------------------------------------

_TABLE4 = {  # Minimum PET (s)
    "Real-world": [1.65, 1.53, 1.33, 4.61, 3.15, 2.6, 2.85, 3.56],
    "MPC": [1.12, 1.1, 1.33, 1.26, 1.91, 1.62, 1.65, 1.2],
    "LLM to Action": [0.45, 1.59, 1.26, 1.36, 1.36, 2.65, 0.75, 1.84],
    "LLM-MPC": [1.11, 1.21, 1.34, 1.07, 2.13, 1.19, 3.13, 1.10],
    "VLM-MPC": [1.31, 1.18, 1.97, 1.03, 2.68, 1.36, 3.53, 1.92],
}
_TABLE5 = {  # Smoothness RMS^a (m/s²)
    "Real-world": [0.61, 0.54, 0.63, 0.56, 0.56, 0.51, 0.68, 0.58],
    "MPC": [0.41, 0.44, 0.47, 0.51, 0.4, 0.42, 0.35, 0.46],
    "LLM to Action": [0.43, 0.93, 0.94, 1.41, 2.14, 2.18, 3.13, 1.66],
    "LLM-MPC": [0.35, 0.4, 0.48, 0.5, 0.38, 0.4, 0.33, 0.48],
    "VLM-MPC": [0.33, 0.4, 0.42, 0.43, 0.38, 0.39, 0.34, 0.4],
}
_TABLE8_PET = {
    "VLM-MPC without M": [2.53, 1.36, 1.86, 1.39, 2.14, 2.32, 14.95, 1.20],
    "VLM-MPC without E": [1.66, 1.13, 1.58, 3.70, 2.28, 1.91, 1.65, 1.20],
    "VLM-MPC": [1.31, 1.18, 1.97, 1.03, 2.68, 1.36, 3.53, 1.92],
}
_TABLE8_RMS = {
    "VLM-MPC without M": [0.35, 0.40, 0.41, 0.46, 0.35, 0.30, 0.74, 0.95],
    "VLM-MPC without E": [0.37, 0.40, 0.47, 0.35, 0.36, 0.36, 0.77, 0.91],
    "VLM-MPC": [0.33, 0.4, 0.42, 0.43, 0.38, 0.39, 0.33, 0.4],
}

PAPER_CAVEAT = (
    "Published values of Long et al., VLM-MPC, as printed. Their 'PET' is a centre "
    "time-headway (centre distance / ego forward-difference speed, blind to collisions; our "
    "pet_paper), not a post-encroachment time; their RMS^a divided second differences of "
    "position by dt instead of dt^2 and is half the true value (SPEC §7).")


def _paper_cells(rows: Mapping[str, list[float]], what: str) -> pd.DataFrame:
    t = pd.DataFrame.from_dict(rows, orient="index", columns=CELL_COLUMNS, dtype=float)
    t.index.name = "controller"
    t.attrs.update(source="paper", what=what, caveat=PAPER_CAVEAT)
    return t


def paper_numbers() -> dict[str, pd.DataFrame]:
    """The paper's published tables, transcribed from ``paper/vlm-mpc-paper.md``.

    Keys: ``"table4_min_pet"`` (TABLE 4, minimum "PET", s) and ``"table5_rms_acc"`` (TABLE 5,
    RMS^a, m/s²), rows :data:`PAPER_CONTROLLERS` × :data:`CELL_COLUMNS`; ``"table8_min_pet"``
    and ``"table8_rms_acc"`` (ablations: VLM-MPC without M, without E, VLM-MPC);
    ``"table6_completion"`` and ``"table7_completion"`` (completion rate, %). Every frame's
    ``attrs`` says ``source="paper"`` and carries the caveat below.

    Caveat — these are *their* metrics, not ours, so compare with care (SPEC §7): their "PET"
    is a centre time-headway (centre distance over an ego forward-difference speed with a fixed
    0.5 s step, never 0 and blind to collisions; reproduced by :func:`vlmmpc.metrics.pet_paper`),
    not a post-encroachment time; their RMS^a is half the true value (second differences of
    position divided by dt, not dt²). The paper is not self-consistent either: the TABLE 8
    VLM-MPC RMS^a for Scenario 7 reads 0.33 where TABLE 5 reads 0.34, and the §3.2.1 text
    quotes PET values that are not those of TABLE 4; the tables are transcribed as printed.
    """
    out = {
        "table4_min_pet": _paper_cells(_TABLE4, "TABLE 4 Minimum PET (s)"),
        "table5_rms_acc": _paper_cells(_TABLE5, "TABLE 5 Smoothness RMS^a (m/s²)"),
        "table8_min_pet": _paper_cells(_TABLE8_PET, "TABLE 8 Minimum PET (s)"),
        "table8_rms_acc": _paper_cells(_TABLE8_RMS, "TABLE 8 Smoothness RMS^a (m/s²)"),
    }
    t6 = pd.DataFrame(
        [("LLM-MPC", "Llama-3.1", "7B", 99.7), ("LLM-MPC", "GPT-3.5-turbo", "175B", 100.0),
         ("LLM to Action", "GPT-3.5-turbo", "175B", 100.0),
         ("VLM-MPC", "Llava-1.6", "7B", 99.7), ("VLM-MPC", "GPT-4-o", "100B~1T", 100.0),
         ("VLM-MPC", "GPT-4-mini", "10B~30B", 100.0)],
        columns=["controller", "fm_model", "fm_parameter_size", "completion_rate_pct"])
    t7 = pd.DataFrame({"completion_rate_pct": [87.5, 99.3, 99.7]},
                      index=pd.Index(["VLM-MPC without E", "VLM-MPC without M", "VLM-MPC"],
                                     name="controller"))
    t6.attrs.update(source="paper", what="TABLE 6 Completion rate of different FM models",
                    caveat=PAPER_CAVEAT)
    t7.attrs.update(source="paper", what="TABLE 7 Completion rate when using Llava-1.6",
                    caveat=PAPER_CAVEAT)
    out["table6_completion"] = t6
    out["table7_completion"] = t7
    return out


# ---------------------------------------------------------------------------------------------
# Figure 7: speed / acceleration distribution
# ---------------------------------------------------------------------------------------------


def _clean_va(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    if len(df) == 0:
        return np.empty(0), np.empty(0)
    v = np.asarray(df["v"], dtype=float)
    a = np.asarray(df["a"], dtype=float)
    ok = np.isfinite(v) & np.isfinite(a)
    return v[ok], a[ok]


def plot_va_distribution(trajectories: Mapping[str, pd.DataFrame], path: str | Path, *,
                         v_lim: tuple[float, float] | None = None,
                         a_lim: tuple[float, float] | None = None,
                         bins: tuple[int, int] = (48, 56), title: str | None = None,
                         ncols: int | None = None) -> Path:
    """Figure 7: distribution of speed and acceleration, one panel per controller (PNG).

    ``trajectories``: controller → DataFrame with columns ``v`` (m/s) and ``a`` (m/s²), the
    control-rate samples of all its scenes concatenated (NaN rows dropped). Each panel is a
    2-D histogram of v (x) against a (y) on shared axes and bins, coloured by the *share* of
    that controller's samples (log scale, one colour bar), with the nuPlan longitudinal comfort
    bounds (−4.05 / 2.40 m/s²) dashed and a box with n, mean |a|, RMS a and the range of a.

    Axis limits default to the 0.1–99.9 % quantiles of all samples (widened to show the comfort
    bounds); samples outside are not drawn but counted in the box, and the true extremes are
    printed there, so an extreme deceleration is never hidden. Returns ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from vlmmpc.metrics import NUPLAN_LON_ACC_MAX, NUPLAN_LON_ACC_MIN

    if not trajectories:
        raise ValueError("plot_va_distribution needs at least one controller")
    data = {name: _clean_va(df) for name, df in trajectories.items()}
    all_v = np.concatenate([v for v, _ in data.values()])
    all_a = np.concatenate([a for _, a in data.values()])
    if v_lim is None:
        hi = float(np.quantile(all_v, 0.999)) if len(all_v) else 1.0
        v_lim = (min(0.0, float(np.min(all_v))) if len(all_v) else 0.0, max(1.05 * hi, 1.0))
    if a_lim is None:
        lo = float(np.quantile(all_a, 0.001)) if len(all_a) else 0.0
        hi = float(np.quantile(all_a, 0.999)) if len(all_a) else 0.0
        a_lim = (min(lo, NUPLAN_LON_ACC_MIN) - 0.5, max(hi, NUPLAN_LON_ACC_MAX) + 0.5)
    v_edges = np.linspace(*v_lim, bins[0] + 1)
    a_edges = np.linspace(*a_lim, bins[1] + 1)

    shares = {}
    for name, (v, a) in data.items():
        h, _, _ = np.histogram2d(v, a, bins=[v_edges, a_edges])
        shares[name] = 100.0 * h / max(len(v), 1)
    pos = np.concatenate([s[s > 0] for s in shares.values()]) if shares else np.empty(0)
    norm = LogNorm(vmin=float(pos.min()) if len(pos) else 1e-3,
                   vmax=float(pos.max()) if len(pos) else 1.0)

    n = len(data)
    ncols = ncols or (n if n <= 3 else 3)
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.3 * ncols + 0.8, 3.6 * nrows + 0.5),
                             sharex=True, sharey=True, squeeze=False, layout="constrained")
    mesh = None
    for k, (name, (v, a)) in enumerate(data.items()):
        ax = axes[k // ncols][k % ncols]
        s = np.ma.masked_equal(shares[name], 0.0)
        mesh = ax.pcolormesh(v_edges, a_edges, s.T, norm=norm, cmap="viridis", shading="flat")
        ax.axhline(0.0, color="0.6", lw=0.6, zorder=0)
        for b in (NUPLAN_LON_ACC_MIN, NUPLAN_LON_ACC_MAX):
            ax.axhline(b, color="tab:red", lw=0.9, ls="--", alpha=0.8)
        ax.set_title(f"({chr(ord('a') + k)}) {name}", fontsize=11)
        ax.set_axisbelow(True)
        ax.grid(True, color="0.88", lw=0.5)
        if len(a):
            out = int(np.sum((v < v_lim[0]) | (v > v_lim[1]) | (a < a_lim[0]) | (a > a_lim[1])))
            text = (f"n = {len(a):,}\nmean |a| = {np.mean(np.abs(a)):.2f} m/s²\n"
                    f"RMS a = {np.sqrt(np.mean(a**2)):.2f} m/s²\n"
                    f"a in [{a.min():.2f}, {a.max():.2f}] m/s²")
            if out:
                text += f"\n{out:,} outside axes"
        else:
            text = "no data"
        ax.text(0.98, 0.97, text, transform=ax.transAxes, ha="right", va="top", fontsize=8,
                bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "0.7", "alpha": 0.85})
    for k in range(n, nrows * ncols):
        axes[k // ncols][k % ncols].set_visible(False)
    for row in axes:
        row[0].set_ylabel("acceleration a (m/s²)")
    # the last row may be partly hidden: label the x axis of the lowest visible panel per column
    for c in range(ncols):
        visible = [r for r in range(nrows) if r * ncols + c < n]
        if visible:
            axes[visible[-1]][c].set_xlabel("speed v (m/s)")
            axes[visible[-1]][c].xaxis.set_tick_params(labelbottom=True)
    axes[0][0].set_xlim(*v_lim)
    axes[0][0].set_ylim(*a_lim)
    if mesh is not None:
        fig.colorbar(mesh, ax=axes, label="share of samples per bin (%)", shrink=0.9,
                     pad=0.01)
    fig.suptitle(title or "Distribution of speed and acceleration (nuPlan comfort bounds dashed)",
                 fontsize=12)
    path = Path(path)
    save_figure(fig, path, dpi=130)
    return path

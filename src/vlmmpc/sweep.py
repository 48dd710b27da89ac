"""The update-rate sweep (the paper's future work): closed-loop results against Δt^u.

A run whose controllers differ only in their upper-layer timing (``sim: {upper_dt, latency}``
per controller, as in ``configs/paper/update_interval.yaml``) gets a table and a figure: per
controller kind, latency mode and Δt^u, the minimum PET over the scenes (s), the mean RMS^a
(m/s²) and the share of upper-layer slots skipped because the previous answer had not arrived
(the upper layer was busy).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Δt^u at or above this is "once per scene" on the plot (a scene is ~20 s)
ONCE = 100.0


def sweep_table(df, manifest: dict):
    """One row per controller with its own ``sim:`` timing: ``controller``, ``kind``,
    ``latency``, ``upper_dt`` (s), ``min_pet`` (s), ``rms_acc`` (m/s²), ``skipped_share``
    (0–1), ``n_scenes``. ``df``: metrics.csv; ``manifest``: the run's. None when no controller
    sets its own timing."""
    import pandas as pd

    cfg = manifest.get("config") or {}
    run_sim = cfg.get("sim") or {}
    rows = []
    for spec in cfg.get("controllers") or []:
        if not spec.get("sim"):
            continue
        label = spec.get("label") or spec["name"]
        sub = df[df["controller"] == label]
        if not len(sub):
            continue
        sim = {**run_sim, **spec["sim"]}
        made = sub["n_calls"].fillna(0).sum() if "n_calls" in sub else 0
        skipped = sub["calls_skipped_busy"].fillna(0).sum() if "calls_skipped_busy" in sub else 0
        slots = made + skipped
        rows.append({"controller": label, "kind": spec["name"], "latency": sim.get("latency", "measured"),
                     "upper_dt": float(sim.get("upper_dt", 5.0)),
                     "min_pet": float(sub["min_pet"].min()) if sub["min_pet"].notna().any() else np.nan,
                     "rms_acc": float(sub["rms_acc"].mean()),
                     "skipped_share": float(skipped / slots) if slots else np.nan, "n_scenes": int(len(sub))})
    if not rows:
        return None
    return pd.DataFrame(rows).sort_values(["kind", "latency", "upper_dt"]).reset_index(drop=True)


def plot_sweep(table, path: str | Path) -> Path:
    """Three panels against Δt^u (log axis; "once" at the right): min PET, mean RMS^a, skipped share."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vlmmpc.fileio import save_figure

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for (kind, lat), g in table.groupby(["kind", "latency"]):
        x = np.minimum(g["upper_dt"].to_numpy(), ONCE)
        for ax, col in zip(axes, ("min_pet", "rms_acc", "skipped_share")):
            ax.plot(x, g[col].to_numpy(), marker="o", label=f"{kind}, latency {lat}")
    for ax, title in zip(axes, ("min PET (s)", "mean RMS^a (m/s²)", "share of calls skipped (busy)")):
        ax.set_xscale("log")
        ticks = sorted(set(np.minimum(table["upper_dt"], ONCE)))
        ax.set_xticks(ticks)
        ax.set_xticklabels(["once" if t >= ONCE else f"{t:g}" for t in ticks])
        ax.set_xlabel("Δt^u (s)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Update-rate sweep")
    fig.tight_layout()
    return save_figure(fig, Path(path), dpi=110)


def update_interval_section(out: Path, df, manifest: dict) -> list[str]:
    """Report lines (table + figure) for a run with per-controller upper-layer timing."""
    from vlmmpc import tables as T

    table = sweep_table(df, manifest)
    if table is None:
        return []
    out = Path(out)
    title = "### Update-rate sweep — min PET, mean RMS^a and skipped calls against Δt^u"
    shown = table.set_index("controller")
    T.write_table(shown, out / "tables", "update_interval", title, floatfmt=".3f")
    fig = plot_sweep(table, out / "figures" / "update_interval.png")
    return ["## Update-rate sweep", "",
            "- each row is the same controller with another Δt^u (`upper_dt`, s; ≥ 100 s = one call at "
            "t = 0) and latency mode; *skipped* counts slots at which the previous answer had not "
            "arrived yet", "",
            T.to_markdown(shown, title=title, floatfmt=".3f"), "",
            f"![update-rate sweep]({fig.relative_to(out)})", ""]

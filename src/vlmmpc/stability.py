"""Response stability (issue #14 item 2; the paper's ablation claim that memory and the
environment encoder stabilise the answers): ``vlmmpc stability --config ... --repeats K``.

The configured run is repeated ``K`` times with sampling — ``vlm.temperature`` > 0 (the
config's when it is > 0, else :data:`DEFAULT_TEMPERATURE`, or ``--temperature``) and seed
``seed0 + r`` for repeat ``r`` (``seed0``: the config's ``vlm.seed`` unless ``--seed``), for
every upper-layer controller (a controller's own ``vlm:`` temperature/seed are overridden too).
Each repeat is a complete ``vlmmpc run`` in ``OUT/r<r>/`` (its own report, influence headline
and resumable results; the response cache keys on temperature and seed, so a re-run replays),
with one model loaded at a time. ``llm_to_action`` is left out (it answers waypoints, not θ); an
``mpc`` baseline is added when the config has none (the closed-loop reference).

Then, per controller (label), from all repeats:

- **spread** per θ component: sample std and IQR over all answers with a valid θ (pooled), and
  over the *same prompt* — the first call of each scene, whose prompt is identical in every
  repeat (later prompts differ as the trajectories diverge): per-scene std / IQR over the
  repeats, averaged over scenes;
- the share of calls whose first answer was **out of bounds** (clamped, or rejected as
  invalid parameters), and of calls with no valid θ after the re-asks;
- the **influence** measures of :mod:`vlmmpc.influence` per repeat (θ ≠ θ̄, took effect,
  scenes equal to mpc);
- the **closed-loop effect**: per scene, the std over repeats of min PET, RMS^a and the minimum
  headway, averaged over scenes, and the mean difference to the ``mpc`` baseline.

Outputs in ``OUT/``: ``seeds.csv`` (repeat, seed, temperature, folder), ``answers.csv``,
``spread.csv``, ``closed_loop.csv``, ``figures/stability_theta.png`` (θ distributions per
controller side by side, the memory θ̄ dashed) and ``stability.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from vlmmpc.influence import FIELDS, answers_table, closed_loop_table, influence_table

DEFAULT_TEMPERATURE = 0.7
NO_THETA = {"llm_to_action"}
METRICS = ("min_pet", "rms_acc", "min_headway")


def repeat_configs(cfg, repeats: int, *, temperature: float | None = None, seed0: int | None = None):
    """``[(r, seed, RunConfig)]`` of the repeats and the temperature used, plus the labels left
    out (no θ). Raises ``ValueError`` for ``repeats < 1``, a temperature ≤ 0 or no upper-layer
    controller."""
    from vlmmpc.experiment import ControllerSpec, RunConfig

    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {repeats}")
    temp = float(temperature) if temperature is not None else (
        cfg.vlm.temperature if cfg.vlm.temperature > 0 else DEFAULT_TEMPERATURE)
    if temp <= 0:
        raise ValueError(f"stability needs sampling: a temperature > 0, got {temp}")
    seed0 = int(cfg.vlm.seed if seed0 is None else seed0)
    kept, left_out = [], []
    for spec in cfg.controllers:
        if spec.name in NO_THETA:
            left_out.append(spec.key)
        else:
            kept.append(spec)
    if not any(s.name not in ("real_world", "mpc") for s in kept):
        raise ValueError("the config has no upper-layer controller with θ answers (vlm_mpc, llm_mpc, "
                         "vlm_mpc_no_memory, vlm_mpc_no_env): nothing to repeat")
    if not any(s.name == "mpc" and not s.mpc for s in kept):
        kept.insert(1 if kept and kept[0].name == "real_world" else 0, ControllerSpec(name="mpc"))
    out = []
    for r in range(repeats):
        seed = seed0 + r
        specs = []
        for s in kept:
            d = s.model_dump()
            if s.name not in ("real_world", "mpc") and s.vlm:
                d["vlm"] = {**s.vlm, "temperature": temp, "seed": seed}
            specs.append(d)
        data = cfg.model_dump()
        data.update(name=f"{cfg.name}_r{r}", controllers=specs,
                    vlm={**data["vlm"], "temperature": temp, "seed": seed})
        out.append((r, seed, RunConfig.model_validate(data)))
    return out, temp, left_out


def run_stability(cfg, out: Path, repeats: int, *, temperature: float | None = None, seed0: int | None = None,
                  scenes=None, force: bool = False,
                  progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Run the repeats (:func:`repeat_configs`) into ``out/r<r>`` and write the analysis
    (:func:`analyse`). ``scenes``: already loaded scenes (else from the config)."""
    from vlmmpc.experiment import run_experiment

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reps, temp, left_out = repeat_configs(cfg, repeats, temperature=temperature, seed0=seed0)
    rows = []
    for r, seed, c in reps:
        run_experiment(c, out / f"r{r}", scenes=scenes, force=force,
                       progress=(lambda d, t, item, r=r: progress(d, t, f"repeat {r + 1}/{repeats} {item}"))
                       if progress else None)
        rows.append({"repeat": r, "seed": seed, "temperature": temp, "run_dir": f"r{r}"})
    pd.DataFrame(rows).to_csv(out / "seeds.csv", index=False)
    res = analyse(out)
    res["left_out"] = left_out
    if left_out:
        with open(out / "stability.md", "a") as f:
            f.write(f"\nLeft out (no θ answers): {', '.join(left_out)}\n")
    return res


def _iqr(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.subtract(*np.percentile(x, [75, 25]))) if len(x) else np.nan


def _std(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.std(x, ddof=1)) if len(x) >= 2 else np.nan


def collect(out: Path) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(answers, closed loop vs mpc, metrics, influence) of every repeat under ``out`` (from
    ``seeds.csv``), each with ``repeat`` and ``seed`` columns."""
    out = Path(out)
    seeds = pd.read_csv(out / "seeds.csv")
    A, C, M, I = [], [], [], []
    for s in seeds.itertuples(index=False):
        d = out / s.run_dir
        metrics = pd.read_csv(d / "metrics.csv")
        extra = {"repeat": int(s.repeat), "seed": int(s.seed)}
        a = answers_table(d, metrics=metrics)
        c = closed_loop_table(d, metrics=metrics)
        i = influence_table(d, answers=a, closed=c)
        for frame, acc in ((a, A), (c, C), (metrics, M), (i, I)):
            if len(frame):
                acc.append(frame.assign(**extra))
    cat = (lambda xs: pd.concat(xs, ignore_index=True) if xs else pd.DataFrame())
    return cat(A), cat(C), cat(M), cat(I)


def spread_table(answers: pd.DataFrame) -> pd.DataFrame:
    """Per controller × θ component: ``answers``, pooled ``std`` and ``iqr``, the same-prompt
    (first call of each scene) ``first_call_std`` / ``first_call_iqr`` averaged over scenes,
    ``share_differs`` from θ̄; per controller: ``share_out_of_bounds`` and ``share_invalid``."""
    rows = []
    for ctl, g in answers.groupby("controller", sort=False):
        v = g[g["valid"]]
        first = v[v["call_index"].astype(int) == 0]
        oob = float(g["first_out_of_bounds"].mean()) if len(g) else np.nan
        inval = float((~g["valid"]).mean()) if len(g) else np.nan
        for f in FIELDS:
            per_scene = first.groupby("scene_name")[f]
            rows.append({"controller": ctl, "component": f, "calls": len(g), "answers": len(v),
                         "mean": float(v[f].mean()) if len(v) else np.nan, "std": _std(v[f]), "iqr": _iqr(v[f]),
                         "first_call_std": float(np.nanmean(per_scene.apply(_std))) if len(first) and
                         per_scene.apply(_std).notna().any() else np.nan,
                         "first_call_iqr": float(np.nanmean(per_scene.apply(_iqr))) if len(first) else np.nan,
                         "share_differs": float(v[f"diff_{f}"].mean()) if len(v) else np.nan,
                         "share_out_of_bounds": oob, "share_invalid": inval})
    return pd.DataFrame(rows)


def closed_loop_effect(metrics: pd.DataFrame, closed: pd.DataFrame) -> pd.DataFrame:
    """Per controller × metric: ``std_over_repeats`` (per scene, averaged over scenes),
    ``mean``, ``mean_d_vs_mpc`` and ``scenes_equal_mpc`` ("n of m" scene-repeats)."""
    rows = []
    for ctl, g in metrics.groupby("controller", sort=False):
        cl = closed[closed["controller"] == ctl] if len(closed) else pd.DataFrame()
        for col in METRICS:
            if col not in g:
                continue
            sd = g.groupby("scene_name")[col].apply(_std)
            rows.append({"controller": ctl, "metric": col,
                         "mean": float(np.nanmean(g[col])) if g[col].notna().any() else np.nan,
                         "std_over_repeats": float(np.nanmean(sd)) if sd.notna().any() else np.nan,
                         "mean_d_vs_mpc": float(np.nanmean(cl[f"d_{col}"])) if len(cl) and cl[f"d_{col}"].notna().any()
                         else np.nan,
                         "scenes_equal_mpc": f"{int(cl['equal'].sum())} of {len(cl)}" if len(cl) else ""})
    return pd.DataFrame(rows)


def plot_theta(answers: pd.DataFrame, path: Path, *, title: str = "") -> Path:
    """θ distributions per controller side by side: one panel per component, a box and the
    answers (jittered) per controller, the memory θ̄ of the answers' scenes as a dashed tick."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    v = answers[answers["valid"]]
    ctls = list(dict.fromkeys(answers["controller"]))
    fig, axes = plt.subplots(1, len(FIELDS), figsize=(3.0 * len(FIELDS), 4.2), layout="constrained")
    rng = np.random.default_rng(0)
    for ax, f in zip(axes, FIELDS):
        data = [v.loc[v["controller"] == c, f].to_numpy(dtype=float) for c in ctls]
        ax.boxplot([d if len(d) else [np.nan] for d in data], widths=0.55, showfliers=False)
        for i, d in enumerate(data):
            ax.plot(i + 1 + rng.uniform(-0.15, 0.15, len(d)), d, ".", ms=4, alpha=0.6, color="tab:blue")
            mem = v.loc[v["controller"] == ctls[i], f"memory_{f}"].to_numpy(dtype=float)
            if len(mem) and np.isfinite(mem).any():
                ax.hlines(np.nanmean(mem), i + 0.65, i + 1.35, colors="k", linestyles="--", lw=1)
        ax.set_xticks(range(1, len(ctls) + 1), ctls, rotation=35, ha="right", fontsize=8)
        ax.set_title(f, fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title or "θ per controller over the repeats (dashed: memory θ̄)", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _md(df: pd.DataFrame, floatfmt: str = ".3g") -> list[str]:
    if not len(df):
        return ["(none)"]
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in df.itertuples(index=False):
        lines.append("| " + " | ".join(format(0.0 if abs(x) < 1e-12 else x, floatfmt) if isinstance(x, float) else str(x)
                                       for x in r) + " |")
    return lines


def analyse(out: Path) -> dict:
    """Write ``answers.csv``, ``spread.csv``, ``closed_loop.csv``, the figure and
    ``stability.md`` under ``out`` (a folder written by :func:`run_stability`)."""
    out = Path(out)
    seeds = pd.read_csv(out / "seeds.csv")
    answers, closed, metrics, infl = collect(out)
    answers.to_csv(out / "answers.csv", index=False)
    spread = spread_table(answers) if len(answers) else pd.DataFrame()
    spread.to_csv(out / "spread.csv", index=False)
    effect = closed_loop_effect(metrics, closed)
    effect.to_csv(out / "closed_loop.csv", index=False)
    fig = plot_theta(answers, out / "figures" / "stability_theta.png") if len(answers) else None
    temp = float(seeds["temperature"].iloc[0])
    lines = [f"# Response stability: {len(seeds)} repeats at temperature {temp:g}, seeds "
             f"{', '.join(str(s) for s in seeds['seed'])}", ""]
    if len(infl):
        for ctl, g in infl.groupby("controller", sort=False):
            eq, n = int(g["scenes_equal"].sum()), int(g["scenes"].sum())
            ch, a = int(g["effective_changes"].sum()), int(g["answers"].sum())
            if n and eq:
                lines.append(f"> **Influence**: `{ctl}`: trajectories equal mpc's on {eq} of {n} scene-repeats; "
                             f"{ch} of {a} answers changed θ from the memory θ̄ and took effect.")
        lines.append("")
    if len(spread):
        order = list(dict.fromkeys(spread["controller"]))
        wide = spread.pivot(index="controller", columns="component", values="std").reindex(index=order, columns=FIELDS)
        lines += ["## Spread of θ (sample std over all answers)", ""]
        lines += _md(wide.reset_index()) + [""]
        first = spread.pivot(index="controller", columns="component", values="first_call_std")
        lines += ["## Same prompt (first call of each scene): std over the repeats, mean over scenes", ""]
        lines += _md(first.reindex(index=order, columns=FIELDS).reset_index()) + [""]
        per = spread.groupby("controller", sort=False).first()[["calls", "answers", "share_out_of_bounds",
                                                                "share_invalid"]].reset_index()
        lines += ["## Out-of-bounds and invalid answers", ""] + _md(per) + [""]
        lines += ["Full table (std, IQR, same-prompt std/IQR, share differing from θ̄ per component): "
                  "`spread.csv`.", ""]
    lines += ["## Closed-loop effect (std over the repeats, per scene, mean over scenes; Δ vs mpc)", ""]
    lines += _md(effect) + [""]
    if fig is not None:
        lines += ["## θ distributions", "", f"![θ per controller]({fig.relative_to(out)})", ""]
    lines += ["Per-repeat runs (each with its report): " + ", ".join(f"`{d}/`" for d in seeds["run_dir"]), ""]
    (out / "stability.md").write_text("\n".join(lines))
    return {"answers": answers, "spread": spread, "closed_loop": effect, "influence": infl, "figure": fig,
            "report": out / "stability.md"}

"""Influence of the upper layer: did the model change anything? (issue #14 item 2)

For any run directory (``metrics.csv``, ``calls.csv``, ``trajectories/*.parquet``,
``manifest.json``), per upper-layer controller (and its model):

- **θ vs the memory** — the share of answers (calls that returned a valid θ) whose θ differs
  from the memory θ̄ of the scene's cell, per component and for any component, and the mean
  |Δθ| per component. θ̄ is the memory's θ for the scene's (rain, night, intersection) tags —
  what the simulator puts in force before the first answer (``UpperLayerMPC``) — read from the
  run's memory file, else from the ``mpc`` baseline's trajectory.
- **took effect** — the share of answers whose ``t_effective`` (call time + latency) came in
  time to move the closed loop: at or before the last control step whose input still advances
  the plant (the controller's second-to-last trajectory sample; an answer in force only at the
  last sample changes no state); ``effective_changes``: answers that both differ from θ̄ and took
  effect. θ is compared as calls.csv holds it (6 decimals), θ̄ rounded alike.
- **closed loop vs ``mpc``** — per scene, the controller's trajectory against the ``mpc``
  baseline with the *same* lower layer: the ``mpc`` controller whose ``mpc:`` settings equal the
  controller's own (none: the plain ``mpc``); a controller whose settings no baseline shares is
  not compared (a comparison with another MPC would credit the model with the MPC's difference): max
  |Δv| over the common time grid, ΔPET (min PET, controller − mpc) and ΔRMS^a. A scene counts
  as *equal* when max |Δv| ≤ :data:`EQUAL_TOL` m/s.

:func:`influence_headline` turns this into the report's first lines, so that a run whose model
copied the memory says so before any table: "`vlm_mpc`: trajectories equal `mpc`'s on 14 of 16
scenes".
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from vlmmpc.types import DrivingParams

FIELDS = list(DrivingParams.FIELDS)
#: max |Δv| (m/s) below which a controller's trajectory counts as equal to mpc's.
EQUAL_TOL = 1e-6
#: |Δθ| below which a component counts as equal to the memory's.
THETA_TOL = 1e-9
#: decimals of the θ that calls.csv holds (``policies._jnum``)
THETA_DECIMALS = 6
NO_UPPER = {"real_world", "mpc"}


def _manifest(out: Path) -> dict:
    p = Path(out) / "manifest.json"
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return {}


def _kinds(manifest: dict) -> dict[str, str]:
    return {(s.get("label") or s["name"]): s["name"] for s in (manifest.get("config") or {}).get("controllers") or []
            if isinstance(s, dict) and "name" in s}


def _baseline_for(manifest: dict, controller: str, controllers) -> str | None:
    """The ``mpc`` baseline a controller's closed loop is compared with: the ``mpc`` controller
    whose own ``mpc:`` settings are the controller's (a one-sided-gap VLM-MPC against the
    one-sided MPC; a controller without settings of its own against the plain ``mpc``); None
    when the run has no baseline with the controller's settings (a comparison with another
    lower layer would credit the model with the MPC's difference)."""
    specs = [s for s in (manifest.get("config") or {}).get("controllers") or [] if isinstance(s, dict)]
    if not specs:  # a manifest without the controller specs: the plain name
        return "mpc" if "mpc" in controllers else None
    own = next((s for s in specs if (s.get("label") or s.get("name")) == controller), None)
    mine = (own or {}).get("mpc") or {}
    for s in specs:
        lab = s.get("label") or s.get("name")
        if s.get("name") == "mpc" and (s.get("mpc") or {}) == mine and lab in controllers:
            return lab
    return None


def _baseline(manifest: dict, controllers) -> str | None:
    """The ``mpc`` baseline's label: a plain ``mpc`` (no ``mpc:`` override) first."""
    specs = [s for s in (manifest.get("config") or {}).get("controllers") or [] if s.get("name") == "mpc"]
    for s in sorted(specs, key=lambda s: bool(s.get("mpc"))):
        lab = s.get("label") or s["name"]
        if lab in controllers:
            return lab
    return "mpc" if "mpc" in controllers else None


def _trajectories(out: Path, metrics: pd.DataFrame,
                  cols=("scene_name", "controller", "t", "v", *FIELDS)) -> dict[tuple[str, str], pd.DataFrame]:
    """The trajectories of the run's results (``metrics``' scene × controller pairs)."""
    from vlmmpc.runstore import read_trajectory, result_trajectory_paths

    trajs = {}
    for p in result_trajectory_paths(out, metrics):
        try:
            df = pd.read_parquet(p, columns=list(cols))
        except Exception:  # noqa: BLE001  (an older file without some column)
            df = read_trajectory(p)
        if len(df):
            trajs[(str(df["scene_name"].iloc[0]), str(df["controller"].iloc[0]))] = df
    return trajs


def _memory_thetas(out: Path, manifest: dict, metrics: pd.DataFrame, trajs, base: str | None) -> dict[str, np.ndarray]:
    """θ̄ per scene name."""
    th: dict[str, np.ndarray] = {}
    mem = None
    path = manifest.get("memory") or (manifest.get("config") or {}).get("memory")
    if path:
        try:
            from vlmmpc.memory import ReferenceMemory

            mem = ReferenceMemory.load(path)
        except Exception:  # noqa: BLE001  (moved or edited: fall back to the baseline's θ)
            mem = None
    for sc, g in metrics.groupby("scene_name", sort=False):
        r = g.iloc[0]
        if mem is not None and {"rain", "night", "intersection"} <= set(g.columns):
            try:
                cell = (bool(r["rain"]), bool(r["night"]), bool(r["intersection"]))
                th[str(sc)] = np.array(mem.lookup(cell).as_list(), dtype=float)
                continue
            except (KeyError, ValueError, TypeError):
                pass
        tr = trajs.get((str(sc), base)) if base else None
        if tr is not None and set(FIELDS) <= set(tr.columns):
            th[str(sc)] = tr[FIELDS].iloc[0].to_numpy(dtype=float)
    return th


def _theta(s) -> np.ndarray | None:
    if not isinstance(s, str) or not s.strip():
        return None
    try:
        v = json.loads(s)
    except json.JSONDecodeError:
        return None
    return np.array(v, dtype=float) if isinstance(v, list) and len(v) == len(FIELDS) else None


def answers_table(out: Path, *, manifest: dict | None = None, metrics: pd.DataFrame | None = None,
                  trajs=None) -> pd.DataFrame:
    """One row per upper-layer call made: scene, controller, model, call index, ``t_call``,
    ``t_effective``, θ (NaN without a valid θ), θ̄, per-component ``diff_<f>`` (bool),
    ``took_effect`` (bool) and ``first_out_of_bounds`` (the first answer was out of bounds:
    clamped, or rejected as invalid parameters)."""
    out = Path(out)
    manifest = _manifest(out) if manifest is None else manifest
    metrics = pd.read_csv(out / "metrics.csv") if metrics is None else metrics
    trajs = _trajectories(out, metrics) if trajs is None else trajs
    p = out / "calls.csv"
    if not p.is_file():
        return pd.DataFrame()
    calls = pd.read_csv(p, keep_default_na=False, low_memory=False)
    if "skipped" in calls:
        calls = calls[calls["skipped"].astype(str) == ""]
    base = _baseline(manifest, set(metrics["controller"]))
    mem = _memory_thetas(out, manifest, metrics, trajs, base)
    rows = []
    for r in calls.itertuples(index=False):
        d = r._asdict()
        sc, ctl = str(d.get("scene_name")), str(d.get("controller"))
        th = _theta(d.get("theta"))
        bar = mem.get(sc)
        tr = trajs.get((sc, ctl))
        t_end = float(tr["t"].iloc[-1]) if tr is not None else np.nan
        # the last step's input moves no state (the run ends there): an answer in force only from
        # then on took no effect on the closed loop
        t_last_input = float(tr["t"].iloc[-2]) if tr is not None and len(tr) >= 2 else np.nan
        try:
            t_eff = float(d.get("t_effective"))
        except (TypeError, ValueError):
            t_eff = np.nan
        errs = d.get("turn_errors") or "[]"
        try:
            first_err = (json.loads(errs) or [""])[0] or ""
        except (json.JSONDecodeError, TypeError):
            first_err = ""
        row = {"scene_name": sc, "controller": ctl, "model": str(d.get("model", "")),
               "call_index": d.get("call_index"), "t_call": d.get("t_call"), "t_effective": t_eff,
               "t_end": t_end, "valid": th is not None,
               "first_out_of_bounds": bool(str(d.get("clamped") or "").strip()) or "invalid parameters" in str(first_err),
               "took_effect": bool(th is not None and np.isfinite(t_eff) and t_eff <= t_last_input + 1e-9)}
        for i, f in enumerate(FIELDS):
            row[f] = th[i] if th is not None else np.nan
            row[f"memory_{f}"] = bar[i] if bar is not None else np.nan
            # calls.csv holds θ rounded as the log writes it (6 decimals): θ̄ is compared rounded alike
            row[f"diff_{f}"] = bool(th is not None and bar is not None
                                    and abs(th[i] - round(float(bar[i]), THETA_DECIMALS)) > THETA_TOL)
        row["differs"] = any(row[f"diff_{f}"] for f in FIELDS)
        rows.append(row)
    return pd.DataFrame(rows)


def closed_loop_table(out: Path, *, manifest: dict | None = None, metrics: pd.DataFrame | None = None,
                      trajs=None) -> pd.DataFrame:
    """One row per scene × upper-layer controller: ``max_abs_dv`` against the mpc baseline,
    ``equal`` (≤ :data:`EQUAL_TOL`), ``d_min_pet`` and ``d_rms_acc`` (controller − mpc).
    Empty when the run has no mpc baseline."""
    out = Path(out)
    manifest = _manifest(out) if manifest is None else manifest
    metrics = pd.read_csv(out / "metrics.csv") if metrics is None else metrics
    trajs = _trajectories(out, metrics) if trajs is None else trajs
    kinds = _kinds(manifest)
    names = set(metrics["controller"])
    if _baseline(manifest, names) is None:
        return pd.DataFrame()
    m = metrics.set_index(["scene_name", "controller"])
    rows = []
    for (sc, ctl), tr in trajs.items():
        if kinds.get(ctl, ctl) in NO_UPPER:
            continue
        base = _baseline_for(manifest, ctl, names)
        b = trajs.get((sc, base)) if base is not None else None
        if b is None:
            continue
        j = pd.merge(tr[["t", "v"]], b[["t", "v"]], on="t", suffixes=("", "_mpc"))
        dv = float(np.nanmax(np.abs(j["v"] - j["v_mpc"]))) if len(j) else np.nan
        row = {"scene_name": sc, "controller": ctl, "max_abs_dv": dv,
               # one that stopped early (a collision) is never equal
               "equal": bool(np.isfinite(dv) and dv <= EQUAL_TOL and len(tr) == len(b))}
        for col in ("min_pet", "rms_acc", "min_headway"):
            try:
                a, z = float(m.loc[(sc, ctl), col]), float(m.loc[(sc, base), col])
                row[f"d_{col}"] = a - z if np.isfinite(a) and np.isfinite(z) else (0.0 if a == z else np.nan)
            except (KeyError, TypeError, ValueError):
                row[f"d_{col}"] = np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def influence_table(out: Path, *, answers: pd.DataFrame | None = None, closed: pd.DataFrame | None = None,
                    manifest: dict | None = None) -> pd.DataFrame:
    """One row per upper-layer controller: ``model``, ``answers`` (valid θ), ``calls``,
    ``share_differs`` and ``share_differs_<f>``, ``mean_abs_d<f>``, ``share_took_effect``,
    ``effective_changes`` (count), ``scenes``, ``scenes_equal`` (trajectory equal to mpc's),
    ``max_abs_dv``, ``mean_d_min_pet``, ``mean_d_rms_acc``."""
    out = Path(out)
    manifest = _manifest(out) if manifest is None else manifest
    if answers is None or closed is None:
        metrics = pd.read_csv(out / "metrics.csv")
        trajs = _trajectories(out, metrics)
        answers = answers_table(out, manifest=manifest, metrics=metrics, trajs=trajs) if answers is None else answers
        closed = closed_loop_table(out, manifest=manifest, metrics=metrics, trajs=trajs) if closed is None else closed
    order = list(manifest.get("controllers") or [])
    ctls = list(dict.fromkeys([*(answers["controller"] if len(answers) else []),
                               *(closed["controller"] if len(closed) else [])]))
    ctls.sort(key=lambda c: order.index(c) if c in order else len(order))
    rows = []
    for c in ctls:
        a = answers[answers["controller"] == c] if len(answers) else pd.DataFrame()
        v = a[a["valid"]] if len(a) else a
        row = {"controller": c, "kind": _kinds(manifest).get(c, c),
               "model": ", ".join(sorted(set(a["model"]))) if len(a) else "",
               "calls": len(a), "answers": len(v)}
        n = max(len(v), 1)
        row["share_differs"] = float(v["differs"].sum()) / n if len(v) else np.nan
        for f in FIELDS:
            row[f"share_differs_{f}"] = float(v[f"diff_{f}"].sum()) / n if len(v) else np.nan
            row[f"mean_abs_d{f}"] = float(np.nanmean(np.abs(v[f] - v[f"memory_{f}"]))) if len(v) else np.nan
        row["share_took_effect"] = float(v["took_effect"].sum()) / n if len(v) else np.nan
        row["effective_changes"] = int((v["took_effect"] & v["differs"]).sum()) if len(v) else 0
        cl = closed[closed["controller"] == c] if len(closed) else pd.DataFrame()
        row["scenes"] = len(cl)
        row["scenes_equal"] = int(cl["equal"].sum()) if len(cl) else 0
        row["max_abs_dv"] = float(np.nanmax(cl["max_abs_dv"])) if len(cl) and cl["max_abs_dv"].notna().any() else np.nan
        for col in ("min_pet", "rms_acc"):
            row[f"mean_d_{col}"] = float(np.nanmean(cl[f"d_{col}"])) if len(cl) and cl[f"d_{col}"].notna().any() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def _pct(x: float) -> str:
    """A share as a whole percentage, but never 0 % or 100 % for one that is not exactly that
    (1 answer of 320 is "< 1 %", not "0 %")."""
    if not np.isfinite(x):
        return "n/a"
    if 0 < x < 0.005:
        return "< 1 %"
    if 0.995 <= x < 1:
        return "> 99 %"
    return f"{100 * x:.0f} %"


def headline_of(tab: pd.DataFrame, base: str | None) -> list[str]:
    """The report lines of :func:`influence_table`: one per upper-layer controller whose model
    had no or little influence (a trajectory equal to mpc's on some scene, or no answer that
    changed θ and took effect)."""
    lines = []
    for r in tab.itertuples(index=False):
        model = f" ({r.model})" if r.model else ""
        if r.kind == "llm_to_action":  # waypoint plans, no θ
            if r.scenes and r.scenes_equal:
                lines.append(f"> **Influence**: `{r.controller}`{model}: trajectories equal `{base}`'s on "
                             f"{r.scenes_equal} of {r.scenes} scenes (no plan took effect there).")
            continue
        theta = (f"{r.effective_changes} of {r.answers} answers changed θ from the memory θ̄ and took effect"
                 if r.answers else "no answer gave a valid θ")
        if r.answers:
            theta += f" ({_pct(r.share_differs)} differ from θ̄, {_pct(r.share_took_effect)} took effect before the scene ended)"
        if r.scenes and r.scenes_equal:
            strong = r.scenes_equal == r.scenes
            txt = (f"`{r.controller}`{model}: trajectories equal `{base}`'s on {r.scenes_equal} of {r.scenes} scenes"
                   f"{' — the model had no influence on the closed loop' if strong else ''}; {theta}.")
            lines.append(f"> **Influence**: {'**' + txt + '**' if strong else txt}")
        elif r.answers and r.effective_changes == 0:
            lines.append(f"> **Influence**: `{r.controller}`{model}: {theta}.")
    return lines


def influence_headline(out: Path, df: pd.DataFrame | None = None, manifest: dict | None = None) -> list[str]:
    """The report's influence lines (see :func:`headline_of`); also writes
    ``tables/influence.csv`` (per controller) and ``tables/influence_scenes.csv`` (per scene vs
    mpc). Never raises: a run it cannot read gets one line saying why."""
    out = Path(out)
    try:
        manifest = _manifest(out) if manifest is None else manifest
        metrics = df if df is not None else pd.read_csv(out / "metrics.csv")
        if not (set(_kinds(manifest).values()) - NO_UPPER) and not (out / "calls.csv").is_file():
            return []
        trajs = _trajectories(out, metrics)
        answers = answers_table(out, manifest=manifest, metrics=metrics, trajs=trajs)
        closed = closed_loop_table(out, manifest=manifest, metrics=metrics, trajs=trajs)
        tab = influence_table(out, answers=answers, closed=closed, manifest=manifest)
        if not len(tab):
            return []
        (out / "tables").mkdir(parents=True, exist_ok=True)
        tab.to_csv(out / "tables" / "influence.csv", index=False)
        if len(closed):
            closed.to_csv(out / "tables" / "influence_scenes.csv", index=False)
        base = _baseline(manifest, set(metrics["controller"]))
        lines = headline_of(tab, base or "mpc")
        if base is None:
            lines.append("> **Influence**: no `mpc` baseline in this run — the closed-loop effect of the model "
                         "(trajectories equal to mpc's or not) is not measured; add `{name: mpc}` to the controllers.")
        return lines + [""] if lines else []
    except Exception as exc:  # noqa: BLE001  (the report must still be written)
        return [f"> influence not computed: {type(exc).__name__}: {exc}", ""]

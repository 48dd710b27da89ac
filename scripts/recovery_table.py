"""Does calibration + statistics recover factors that are known to exist (issue #16)?

The synthetic generator drives each logged ego by a known constant-time-headway law whose v_d and
h_d depend on the scene's cell (``synthetic_ground_truth.json``). After ``vlmmpc build-memory`` on
that set, this script puts, per cell and parameter, the generator's truth beside the fitted mean
and its 95 % interval over the kept scenes whose fit identified that parameter, and the factors
the statistics found significant beside those the generator planted.

    vlmmpc build-memory --set scenes.synthetic.n_scenes=303 --set scenes.synthetic.images=false \\
        --out-dir runs/bm303 --out runs/bm303/memory.yaml
    python scripts/recovery_table.py runs/bm303 ~/.cache/vlmmpc/synthetic/<the set>   # → recovery.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from scipy import stats

PARAMS = ("v_d", "h_d")
TAGS = ("rain", "night", "intersection")


def cell_code(r: bool, n: bool, i: bool) -> str:
    return ("r" if r else "-") + ("n" if n else "-") + ("i" if i else "-")


def planted_factors(truth: pd.DataFrame, p: str) -> list[str]:
    """Tags whose two sides have different generator values of ``p`` (the law is per cell); the
    law has no N, R or Q_h, so nothing is planted for them."""
    if p not in truth:
        return []
    out = []
    for t in TAGS:
        a = truth.loc[truth[t], p].mean()
        b = truth.loc[~truth[t], p].mean()
        if abs(a - b) > 1e-9:
            out.append(t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("calibration_dir", type=Path, help="--out-dir of vlmmpc build-memory")
    ap.add_argument("dataroot", type=Path, help="the synthetic set (holds synthetic_ground_truth.json)")
    ap.add_argument("--memory", type=Path, default=None, help="memory YAML (default <calibration_dir>/memory.yaml)")
    args = ap.parse_args()
    cal = pd.read_csv(args.calibration_dir / "calibration.csv")
    gt = json.loads((args.dataroot / "synthetic_ground_truth.json").read_text())["scenes"]
    truth = pd.DataFrame([{"scene_token": s["token"], **{t: bool(s[t]) for t in TAGS},
                           "scenario": s["scenario"], **{p: s["law"][p] for p in PARAMS}} for s in gt])
    mem = yaml.safe_load((args.memory or args.calibration_dir / "memory.yaml").read_text())
    found = mem.get("significant", {})
    df = cal.merge(truth[["scene_token", "scenario", *PARAMS]], on="scene_token", suffixes=("", "_true"))
    kept = df[df["kept"].astype(bool)]
    rows = []
    for (r, n, i), g in kept.groupby(list(TAGS)):
        t_cell = truth[(truth.rain == r) & (truth.night == n) & (truth.intersection == i)]
        for p in PARAMS:
            ident = g[g[f"identified_{p}"].astype(bool)][p]
            m = float(ident.mean()) if len(ident) else np.nan
            half = (float(stats.t.ppf(0.975, len(ident) - 1) * ident.std(ddof=1) / np.sqrt(len(ident)))
                    if len(ident) > 1 else np.nan)
            tv = sorted(set(t_cell[p].round(3)))
            rows.append({"cell": cell_code(r, n, i), "parameter": p,
                         "truth": tv[0] if len(tv) == 1 else f"{min(tv)}–{max(tv)}",
                         "fitted mean": round(m, 2), "95 % interval": f"[{m - half:.2f}, {m + half:.2f}]",
                         "scenes (identified / kept)": f"{len(ident)} / {len(g)}",
                         "truth inside": bool(len(tv) == 1 and abs(m - tv[0]) <= half)})
    table = pd.DataFrame(rows)
    fac = pd.DataFrame([{"parameter": p, "planted": ", ".join(planted_factors(truth, p)) or "none",
                         "found significant": ", ".join(found.get(p, [])) or "none"}
                        for p in ("N", "R", "Q_h", *PARAMS)])
    lines = [f"# Recovery: {len(kept)} of {len(cal)} scenes kept", "",
             "| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(index=False)]
    lines += ["", "| parameter | planted factors | found significant |", "|---|---|---|"]
    lines += [f"| {r.parameter} | {r.planted} | {r._2} |" for r in fac.itertuples(index=False)]
    text = "\n".join(lines) + "\n"
    (args.calibration_dir / "recovery.md").write_text(text)
    table.to_csv(args.calibration_dir / "recovery.csv", index=False)
    print(text)


if __name__ == "__main__":
    main()

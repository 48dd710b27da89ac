"""Benchmark of `vlmmpc build-memory`: seconds per scene at the default budget with the QP
backend on one core, and the projected wall time for all 850 nuScenes trainval scenes.

    .venv/bin/python scripts/bench_calibration.py [--dataroot data/synthetic] [--scenes 4]

Runs `fit_scene` serially (one core) on the first scenes of the synthetic set with the default
`configs/build_memory.yaml` settings; the projection assumes the same per-scene cost (20 s scenes)
and 2 workers in the process executor.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from vlmmpc.calibrate import BuildMemoryConfig, fit_scene
from vlmmpc.config import load_config
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", type=Path, default=Path("data/synthetic"))
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--config", type=Path, default=Path("configs/build_memory.yaml"))
    args = ap.parse_args()
    if not (args.dataroot / "v1.0-mini" / "scene.json").is_file():
        generate(args.dataroot)
    cfg = load_config(args.config, BuildMemoryConfig)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_scenes(args.dataroot)[: args.scenes]
    secs, evals = [], []
    for sc in scenes:
        t0 = time.perf_counter()
        row = fit_scene(sc, cfg)
        secs.append(time.perf_counter() - t0)
        evals.append(row["evaluations"])
        print(f"{sc.name}: {secs[-1]:.1f} s, {row['evaluations']} closed-loop evaluations, "
              f"rmse_s {row['rmse_s']:.2f} m")
    per = float(np.mean(secs))
    print(f"backend {cfg.mpc.backend}, budget {cfg.calibration.budget} DE evaluations (+ probes): "
          f"{per:.1f} s per scene on one core ({per / np.mean(evals) * 1e3:.1f} ms per evaluation)")
    for n in (303, 850):
        print(f"projected for {n} scenes on 2 workers: {n * per / 2 / 3600:.2f} h")


if __name__ == "__main__":
    main()

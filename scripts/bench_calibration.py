"""Benchmark of `vlmmpc build-memory`: seconds per scene at the default budget, and the projected
wall time for all 850 nuScenes trainval scenes on 2 cores.

    .venv/bin/python scripts/bench_calibration.py [--scenes 4] [--workers 1] [--backend daqp]
        [--compare-backend qpoases --compare-scenes 2] [--config configs/build_memory.yaml]
        [--set calibration.early_stop=false] [--baseline]

``--scenes N`` ≤ 16: the first N scenes of ``data/synthetic``; N > 16: N *distinct* synthetic
scenes generated once into ``data/synthetic-scale-N`` (the same set as scripts/bench_scale.py).
``--workers 1`` runs `fit_scene` serially in this process (one core); ``--workers W > 1`` runs
`calibrate` with the process executor and W workers (what `build-memory` does), wall time
including the workers' start. The projection for 303 and 850 scenes is linear, from the measured
wall time (one worker: divided by 2, as if two such workers ran without contention; W workers:
as measured) and from the CPU time (``process_time``; the workers' ``RUSAGE_CHILDREN``), which on
a shared, loaded machine is what the code costs (the wall time there counts the other jobs too). ``--compare-backend B`` also fits the first ``--compare-scenes`` scenes with
backend B at the same seed and prints the largest difference of the fitted θ and loss.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from vlmmpc.calibrate import FIT_PARAMS, BuildMemoryConfig, calibrate, fit_scene
from vlmmpc.config import load_config
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate


def _scenes(n: int) -> list:
    if n <= 16:
        root = Path("data/synthetic")
        if not (root / "v1.0-mini" / "scene.json").is_file():
            generate(root)
    else:
        root = Path(f"data/synthetic-scale-{n}")
        if not (root / "v1.0-mini" / "scene.json").is_file():
            print(f"generating {n} distinct synthetic scenes (no images) into {root}", flush=True)
            generate(root, n_scenes=n, seed=0, images=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_scenes(root)[:n]
    if len(scenes) != n:
        raise SystemExit(f"{root} holds {len(scenes)} scenes, not {n}")
    return scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--backend", default=None, help="override the config's mpc.backend")
    ap.add_argument("--compare-backend", default=None, help="also fit with this backend and compare")
    ap.add_argument("--compare-scenes", type=int, default=2)
    ap.add_argument("--config", type=Path, default=Path("configs/build_memory.yaml"))
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value (as vlmmpc's --set), repeatable")
    ap.add_argument("--baseline", action="store_true",
                    help="(one worker) also fit every scene, right after, with the scheme of memories built "
                         "before 2026-12-18 (calibration.updating=immediate, popsize 8, maxiter 8: the same "
                         "360-replay budget, one replay at a time) and compare CPU time and loss")
    args = ap.parse_args()
    sets = ([f"mpc.backend={args.backend}"] if args.backend else []) + args.sets
    cfg = load_config(args.config, BuildMemoryConfig, sets)
    scenes = _scenes(args.scenes)
    load = os.getloadavg()
    print(f"{len(scenes)} scenes, backend {cfg.mpc.backend}, budget popsize {cfg.calibration.popsize} × 5 × "
          f"(maxiter {cfg.calibration.maxiter} + 1) DE evaluations (+ probes), {args.workers} worker(s); "
          f"load average {load[0]:.1f}", flush=True)
    fits: dict[str, dict] = {}
    base_cfg = load_config(args.config, BuildMemoryConfig, sets + [
        "calibration.updating=immediate", "calibration.popsize=8", "calibration.maxiter=8"]) if args.baseline else None
    if args.workers <= 1:
        secs, cpus, evals, base_cpus, base_loss = [], [], [], [], []
        for sc in scenes:
            t0, c0 = time.perf_counter(), time.process_time()
            row = fit_scene(sc, cfg)
            secs.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            evals.append(row["evaluations"])
            fits[sc.name] = row
            line = (f"{sc.name}: {secs[-1]:.2f} s wall, {cpus[-1]:.2f} s CPU, {row['evaluations']} closed-loop "
                    f"evaluations ({row.get('stopped_early', 0)} stopped early, "
                    f"{100 * row.get('replay_steps_skipped', 0):.0f} % of the steps), rmse {row['rmse']:.3f}")
            if args.baseline:
                c0 = time.process_time()
                b = fit_scene(sc, base_cfg)
                base_cpus.append(time.process_time() - c0)
                base_loss.append(b["rmse"])
                line += f" | baseline {base_cpus[-1]:.2f} s CPU, rmse {b['rmse']:.3f}"
            print(line, flush=True)
        per, per_cpu = float(np.mean(secs)), float(np.mean(cpus))
        print(f"per scene on one core: {per:.2f} s wall, {per_cpu:.2f} s CPU "
              f"({per_cpu / np.mean(evals) * 1e3:.1f} ms CPU per evaluation)")
        if args.baseline:
            new_loss = np.array([fits[sc.name]["rmse"] for sc in scenes])
            old = np.array(base_loss)
            print(f"baseline (immediate, popsize 8, maxiter 8): {np.mean(base_cpus):.2f} s CPU per scene — "
                  f"{np.mean(base_cpus) / per_cpu:.2f}× the CPU of {cfg.calibration.updating}; loss mean "
                  f"{old.mean():.4f} vs {new_loss.mean():.4f}, median ratio new/old "
                  f"{np.median(new_loss / old):.4f}, new lower on {(new_loss < old - 1e-12).sum()} and higher on "
                  f"{(new_loss > old + 1e-12).sum()} of {len(old)} scenes; above max_rmse "
                  f"{cfg.calibration.max_rmse}: {(old > cfg.calibration.max_rmse).sum()} vs "
                  f"{(new_loss > cfg.calibration.max_rmse).sum()}")
        per_pair, per_pair_cpu = per / 2, per_cpu / 2
    else:
        cfg = cfg.model_copy(update={"executor": cfg.executor.model_copy(update={"kind": "process",
                                                                               "workers": args.workers})})
        with tempfile.TemporaryDirectory() as tmp:
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            df = calibrate(cfg, scenes, Path(tmp), force=True)
            wall = time.perf_counter() - t0
            ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the workers, reaped at pool shutdown
        cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
        fits = {r["scene_name"]: r for r in df.to_dict("records")}
        per = float(df["fit_seconds"].mean())
        print(f"{len(scenes)} scenes on {args.workers} workers: wall {wall:.1f} s ({wall / len(scenes):.2f} s per "
              f"scene); the workers' CPU {cpu:.1f} s ({cpu / len(scenes):.2f} s per scene, "
              f"{cpu / df['evaluations'].sum() * 1e3:.1f} ms per evaluation); {per:.2f} s wall per scene "
              f"inside a worker")
        per_pair, per_pair_cpu = wall / len(scenes), cpu / len(scenes) / 2
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.1f}")
    for n in (303, 850):
        print(f"projected for {n} scenes on 2 cores: {n * per_pair / 60:.1f} min from the wall time, "
              f"{n * per_pair_cpu / 60:.1f} min from the CPU time (two cores to ourselves)")
    if args.compare_backend:
        other = cfg.model_copy(update={"mpc": cfg.mpc.model_copy(update={"backend": args.compare_backend})})
        worst_theta, worst_loss = 0.0, 0.0
        for sc in scenes[: args.compare_scenes]:
            a = fits[sc.name]
            b = fit_scene(sc, other)
            d = max(abs(float(a[p]) - float(b[p])) for p in FIT_PARAMS)
            worst_theta, worst_loss = max(worst_theta, d), max(worst_loss, abs(a["rmse"] - b["rmse"]))
            print(f"{sc.name}: {cfg.mpc.backend} θ {[round(float(a[p]), 4) for p in FIT_PARAMS]} loss "
                  f"{a['rmse']:.6f} | {args.compare_backend} θ {[round(float(b[p]), 4) for p in FIT_PARAMS]} "
                  f"loss {b['rmse']:.6f} | max |Δθ| {d:.3g}", flush=True)
        print(f"{cfg.mpc.backend} vs {args.compare_backend}: max |Δθ| {worst_theta:.3g}, max |Δloss| {worst_loss:.3g}")


if __name__ == "__main__":
    main()

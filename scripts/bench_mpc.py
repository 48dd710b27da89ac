"""Benchmark of the lower layer: per-step MPC solve time per backend (median and p95), and the
MPC baseline's wall time over the whole synthetic set.

    .venv/bin/python scripts/bench_mpc.py [--dataroot data/synthetic] [--repeat 3]
        [--backends daqp,qpoases,osqp,ipopt] [--gap-cost two_sided|one_sided|both]

Per-step time = one `LongitudinalMPC.solve` call as the simulator makes it: parameter packing,
warm start from the shifted previous solution (DAQP: from the previous working set), the solver,
unpacking (time.perf_counter). The closed loop replays every synthetic scene with its memory θ̄
(TABLE 2 parameters), ≈ 3100 steps in all; the wall time is the best of ``--repeat`` passes of
the whole simulator (obstacle selection, plant, trajectory), not only the solver; "CPU s" the
same pass in this process's CPU time (``process_time``), so "runs/CPU-s" is scene-runs per
second of one core, which a shared, loaded machine inflates less than the wall time. All backends
run in one process, one after the other, so their ratios are comparable (the machine is noisy).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from vlmmpc.control.mpc import BACKENDS, MPCBank, MPCConfig
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate
from vlmmpc.memory import ReferenceMemory
from vlmmpc.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", type=Path, default=Path("data/synthetic"))
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop passes per backend")
    ap.add_argument("--backends", default="daqp,qpoases,osqp,ipopt",
                    help=f"comma-separated, of {', '.join(BACKENDS)}")
    ap.add_argument("--gap-cost", choices=("two_sided", "one_sided", "both"), default="both")
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    bad = [b for b in backends if b not in BACKENDS]
    if bad:
        ap.error(f"unknown backend(s) {bad}; use {', '.join(BACKENDS)}")
    if not (args.dataroot / "v1.0-mini" / "scene.json").is_file():
        generate(args.dataroot)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_scenes(args.dataroot)
    mem = ReferenceMemory.load()
    gap_costs = ["two_sided", "one_sided"] if args.gap_cost == "both" else [args.gap_cost]
    print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"{len(scenes)} scenes, best of {args.repeat} passes; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'gap_cost':10s} {'backend':9s} {'steps':>6s} {'median µs':>10s} {'p95 µs':>8s} {'max µs':>9s} "
          f"{'baseline wall s':>16s} {'scene-runs/s':>13s} {'CPU s':>7s} {'runs/CPU-s':>13s}")
    for gap_cost in gap_costs:
        for backend in backends:
            bank = MPCBank(MPCConfig(backend=backend, gap_cost=gap_cost))
            # warm-up: build the horizon-9 problem once (built once per N, then cached)
            simulate(scenes[0], mem.lookup(scenes[0].tags), mpc=bank.cfg, bank=bank)
            times, walls, cpus = [], [], []
            for _ in range(args.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                for sc in scenes:
                    tr = simulate(sc, mem.lookup(sc.tags), mpc=bank.cfg, bank=bank).trajectory
                    times.append(tr["solve_time_ms"].to_numpy())
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            st = np.concatenate(times) * 1e3  # µs
            st = st[np.isfinite(st)]
            wall, cpu = min(walls), min(cpus)
            print(f"{gap_cost:10s} {backend:9s} {len(st) // args.repeat:6d} {np.median(st):10.1f} "
                  f"{np.percentile(st, 95):8.1f} {st.max():9.0f} {wall:16.2f} {len(scenes) / wall:13.1f} "
                  f"{cpu:7.2f} {len(scenes) / cpu:13.1f}", flush=True)
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()

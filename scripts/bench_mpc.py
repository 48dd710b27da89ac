"""Benchmark of the lower layer: per-step MPC solve time per backend, and the MPC baseline's
wall time over the whole synthetic set.

    .venv/bin/python scripts/bench_mpc.py [--dataroot data/synthetic] [--repeat 3]

Per-step time = one `LongitudinalMPC.solve` call as the simulator makes it: parameter packing,
warm start from the shifted previous solution, the solver, unpacking (time.perf_counter). The
closed loop replays every synthetic scene with TABLE 2 parameters (≈ 3100 steps in all).
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from vlmmpc.control.mpc import MPCBank, MPCConfig
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate
from vlmmpc.memory import ReferenceMemory
from vlmmpc.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", type=Path, default=Path("data/synthetic"))
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop passes per backend")
    args = ap.parse_args()
    if not (args.dataroot / "v1.0-mini" / "scene.json").is_file():
        generate(args.dataroot)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_scenes(args.dataroot)
    mem = ReferenceMemory.load()
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}, "
          f"{len(scenes)} scenes")
    print(f"{'backend':9s} {'steps':>6s} {'median ms':>10s} {'p95 ms':>8s} {'max ms':>8s} "
          f"{'baseline wall s':>16s}")
    for backend in ("qpoases", "osqp", "ipopt"):
        bank = MPCBank(MPCConfig(backend=backend))
        # warm-up: build the horizon-9 problem once (built once per N, then cached)
        simulate(scenes[0], mem.lookup(scenes[0].tags), mpc=bank.cfg, bank=bank)
        times, walls = [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            for sc in scenes:
                tr = simulate(sc, mem.lookup(sc.tags), mpc=bank.cfg, bank=bank).trajectory
                times.append(tr["solve_time_ms"].to_numpy())
            walls.append(time.perf_counter() - t0)
        st = np.concatenate(times)
        print(f"{backend:9s} {len(st) // args.repeat:6d} {np.median(st):10.3f} {np.percentile(st, 95):8.3f} "
              f"{st.max():8.2f} {min(walls):16.2f}")


if __name__ == "__main__":
    main()

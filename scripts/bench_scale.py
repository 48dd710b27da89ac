"""Scale benchmark of `vlmmpc run`: scenes per second for the MPC baseline under each executor
(serial, process and Ray, 1 and 2 workers), peak memory per worker, and the projected wall time
for 303 and 850 scenes.

    .venv/bin/python scripts/bench_scale.py [--config configs/mpc.yaml] [--scenes 64]
                                            [--backend qpoases] [--rows serial:1,process:2,...]

Scenes: ``--scenes N`` *distinct* synthetic scenes (the default set, then the default mix:
``vlmmpc synth --scenes N --no-images``), generated once into ``data/synthetic-scale-N`` when
missing, so that there is enough work to amortise worker start-up and no scene repeats another
(no cache or identical-work effect). ``--scenes 0`` runs the config's own scenes instead. The
MPC backend is the config's unless ``--backend`` overrides it.

Every row runs in a fresh Python process of its own (so one row's memory peak, caches or Ray
session cannot leak into the next), which loads the scenes and then times exactly one
``run_experiment(cfg, tmpdir, scenes=..., force=True)``: wall time includes the executor's start
(spawning workers, which re-import vlmmpc; starting and stopping a local Ray), writing every
result, metrics.csv, the tables, Fig. 7 and the report. Then, outside that timing, a probe
measures the executor's fixed start-up alone: a pool of the same workers running a task that
only imports ``vlmmpc.experiment`` (process), or ``ray.init`` + the same task on every worker +
``ray.shutdown`` (Ray). Projection for N scenes = start-up + N × (wall − start-up) / scenes,
i.e. everything but start-up (the report included) taken as linear in N.

Memory: RSS, sampled every 0.1 s with psutil (Ray's vendored copy when psutil is not installed)
over this row's descendants; "per worker" is the highest peak of any one worker process
(multiprocessing ``spawn_main`` workers; Ray ``ray::`` worker processes). For process rows also
``getrusage(RUSAGE_CHILDREN).ru_maxrss`` (exact, the max over all reaped children, the workers
being the largest). For in-process rows the worker is the driver: its peak RSS (VmHWM, reset
just before the run) and the growth over its RSS before the run. Ray worker RSS counts the
object-store pages they touched (shared memory); Ray's own daemons are reported separately.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

ROWS = "serial:1,process:1,process:2,ray:1,ray:2"


# ---------------------------------------------------------------- machine and memory helpers

def machine_facts() -> dict:
    model = ""
    try:
        m = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.M)
        model = m.group(1).strip() if m else ""
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    mem_gb = None
    try:
        m = re.search(r"^MemTotal:\s+(\d+) kB", Path("/proc/meminfo").read_text(), re.M)
        mem_gb = int(m.group(1)) / 2**20 if m else None
    except OSError:
        pass
    return {"cpu_model": model or platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "cpus_usable": usable, "mem_gb": mem_gb, "python": platform.python_version(),
            "platform": platform.platform()}


def _psutil():
    """psutil, or the copy Ray vendors (ray/thirdparty_files), or None."""
    try:
        import psutil

        return psutil
    except ImportError:
        spec = importlib.util.find_spec("ray")
        if spec is None or not spec.submodule_search_locations:
            return None
        third = Path(list(spec.submodule_search_locations)[0]) / "thirdparty_files"
        if not (third / "psutil").is_dir():
            return None
        sys.path.append(str(third))
        try:
            import psutil

            return psutil
        except ImportError:
            return None


def _status_kb(field: str) -> int | None:
    m = re.search(rf"^{field}:\s+(\d+) kB", Path("/proc/self/status").read_text(), re.M)
    return int(m.group(1)) if m else None


def _reset_peak_rss() -> bool:
    """Reset this process's VmHWM (Linux ≥ 4.0), so the peak read after the run is the run's."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


class MemSampler(threading.Thread):
    """Polls this process's descendants; per-pid peak RSS of the executor's worker processes
    and the peak summed RSS of the other descendants (Ray's daemons)."""

    def __init__(self, psutil, interval: float = 0.1):
        super().__init__(daemon=True)
        self.ps, self.interval = psutil, interval
        self.me = psutil.Process()
        self.stop_ev = threading.Event()
        self.worker_peak: dict[int, int] = {}
        self.kind: dict[int, str] = {}
        self.other_peak = 0
        self.samples = 0

    def _classify(self, p) -> str:
        try:
            cmd = " ".join(p.cmdline())
        except (self.ps.NoSuchProcess, self.ps.AccessDenied, self.ps.ZombieProcess):
            return "gone"
        if "spawn_main" in cmd:
            return "mp_worker"
        if cmd.startswith("ray::") or "default_worker.py" in cmd:
            return "ray_worker"
        return "other"

    def run(self) -> None:
        while not self.stop_ev.is_set():
            other = 0
            try:
                kids = self.me.children(recursive=True)
            except self.ps.Error:
                kids = []
            for p in kids:
                try:
                    rss = p.memory_info().rss
                except self.ps.Error:
                    continue
                k = self.kind.get(p.pid)
                if k is None or k == "other":  # a Ray worker's title is set after it starts
                    k = self.kind[p.pid] = self._classify(p)
                if k in ("mp_worker", "ray_worker"):
                    self.worker_peak[p.pid] = max(self.worker_peak.get(p.pid, 0), rss)
                elif k == "other":
                    other += rss
            self.other_peak = max(self.other_peak, other)
            self.samples += 1
            self.stop_ev.wait(self.interval)

    def stop(self) -> dict:
        self.stop_ev.set()
        self.join()
        peaks = sorted(self.worker_peak.values(), reverse=True)
        return {"worker_pids": len(peaks), "worker_peak_mb": peaks[0] / 2**20 if peaks else None,
                "worker_peaks_mb": [round(x / 2**20, 1) for x in peaks],
                "other_peak_mb": self.other_peak / 2**20, "samples": self.samples}


# ---------------------------------------------------------------- start-up probes

def _warm_task(_: int) -> int:
    """What a fresh worker pays before its first scene: importing vlmmpc's experiment module
    (pandas, CasADi, ...), as unpickling ``_scene_task`` does."""
    import vlmmpc.experiment  # noqa: F401

    return os.getpid()


def probe_process(workers: int) -> dict:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        pids = set(pool.map(_warm_task, range(workers)))
    return {"startup_s": time.perf_counter() - t0, "probe_pids": len(pids)}


def probe_ray(workers: int) -> dict:
    import logging

    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    remote = ray.remote(_warm_task).options(num_cpus=1)
    pids = set(ray.get([remote.remote(i) for i in range(workers)]))
    t_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    ray.shutdown()
    t_down = time.perf_counter() - t0
    return {"startup_s": t_init + t_warm + t_down, "ray_init_s": t_init,
            "ray_first_tasks_s": t_warm, "ray_shutdown_s": t_down, "probe_pids": len(pids)}


# ---------------------------------------------------------------- one row (child process)

def load_run(args) -> tuple:
    from vlmmpc.config import load_config
    from vlmmpc.data.sources import load_configured_scenes
    from vlmmpc.experiment import RunConfig

    sets = [f"mpc.backend={args.backend}"] if args.backend else []
    if args.scenes:
        root = Path(f"data/synthetic-scale-{args.scenes}").resolve()
        if not (root / "v1.0-mini" / "scene.json").is_file():
            from vlmmpc.data.synthetic import generate

            print(f"generating {args.scenes} distinct synthetic scenes (no images) into {root}", flush=True)
            generate(root, n_scenes=args.scenes, seed=0, images=False)
        sets += ["scenes.source=synthetic", f"scenes.dataroot={root}", "scenes.version=v1.0-mini",
                 "scenes.names=[]", f"scenes.synthetic.n_scenes={args.scenes}", "scenes.synthetic.seed=0",
                 "scenes.synthetic.images=false"]
    cfg = load_config(args.config, RunConfig, sets)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = list(load_configured_scenes(cfg.scenes))
    if args.scenes and len(scenes) != args.scenes:
        raise SystemExit(f"data/synthetic-scale-{args.scenes} holds {len(scenes)} scenes, not "
                         f"{args.scenes}: delete it to regenerate")
    if len({s.token for s in scenes}) != len(scenes):
        raise SystemExit("scene tokens repeat: the benchmark needs distinct scenes")
    return cfg, scenes, scenes


def run_row(args, kind: str, workers: int) -> dict:
    from vlmmpc.experiment import executor_plan, run_experiment

    cfg, base, scenes = load_run(args)
    cfg = cfg.model_copy(update={"executor": cfg.executor.model_copy(update={"kind": kind, "workers": workers})})
    plan = executor_plan(cfg)
    # run_tasks runs a process "pool" of one worker in this process (kind serial or workers <= 1)
    in_process = plan.kind == "serial" or (plan.kind in ("thread", "process") and plan.workers <= 1)
    ps = _psutil()
    rss_before = _status_kb("VmRSS")
    hwm_reset = _reset_peak_rss()
    sampler = MemSampler(ps) if ps is not None else None
    if sampler is not None:
        sampler.start()
    marks: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        t0 = time.perf_counter()
        df = run_experiment(cfg, Path(tmp) / "run", scenes=scenes, force=True,
                            progress=lambda done, total, msg: marks.append(time.perf_counter()))
        wall = time.perf_counter() - t0
    mem = sampler.stop() if sampler is not None else {}
    children_maxrss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # kB on Linux
    driver_peak_kb = _status_kb("VmHWM") if hwm_reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    row = {"executor": kind, "workers": workers, "plan": plan.as_dict(), "in_process": in_process,
           "backend": cfg.mpc.backend, "scenes": len(scenes), "base_scenes": len(base),
           "results": len(df), "controllers": sorted(set(df["controller"])), "wall_s": wall,
           "last_result_s": (marks[-1] - t0) if len(marks) > 1 else None,
           "first_result_s": (marks[1] - t0) if len(marks) > 1 else None,
           "driver_rss_before_mb": rss_before / 1024, "driver_peak_mb": driver_peak_kb / 1024,
           "driver_peak_is_run_only": hwm_reset, "children_maxrss_mb": children_maxrss_mb,
           "psutil": ps is not None, **mem}
    row["startup_s"] = 0.0
    if not in_process:
        row.update(probe_process(workers) if kind == "process" else probe_ray(workers))
    return row


# ---------------------------------------------------------------- driver

def _fmt(x, nd=1) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=Path("configs/mpc.yaml"))
    ap.add_argument("--scenes", type=int, default=64,
                    help="distinct synthetic scenes to run (0 = the config's own scenes)")
    ap.add_argument("--backend", choices=("daqp", "ipopt", "qpoases", "osqp"), default=None,
                    help="override mpc.backend (default: the config's)")
    ap.add_argument("--rows", default=ROWS, help=f"executor:workers list (default {ROWS})")
    ap.add_argument("--project", default="303,850", help="scene counts to project the wall time for")
    ap.add_argument("--_row", help=argparse.SUPPRESS)
    ap.add_argument("--_json", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.scenes < 0:
        ap.error("--scenes must be >= 0")

    if args._row:  # child: one row, its numbers as JSON
        kind, workers = args._row.split(":")
        row = run_row(args, kind, int(workers))
        args._json.write_text(json.dumps(row))
        return

    rows_spec = [(k, int(w)) for k, w in (r.split(":") for r in args.rows.split(","))]
    facts = machine_facts()
    # load (and generate, if missing) once here, so no row pays for generating the data set
    cfg, base, scenes = load_run(args)
    n_ctl = len({c.key for c in cfg.controllers} | {"real_world"})
    load0 = os.getloadavg()
    print(f"machine: {facts['cpu_model']}, {facts['cpus']} CPUs ({facts['cpus_usable']} usable), "
          f"{_fmt(facts['mem_gb'])} GiB RAM, Python {facts['python']}, {facts['platform']}")
    print(f"config {args.config}, backend {cfg.mpc.backend}, {len(scenes)} distinct scenes, "
          f"{n_ctl} controllers each")
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}", flush=True)

    rows = []
    for kind, workers in rows_spec:
        la = os.getloadavg()[0]
        with tempfile.TemporaryDirectory(prefix="bench_scale_row_") as tmp:
            out = Path(tmp) / "row.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--config", str(args.config),
                   "--scenes", str(args.scenes), "--_row", f"{kind}:{workers}", "--_json", str(out)]
            if args.backend:
                cmd += ["--backend", args.backend]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0 or not out.is_file():
                print(f"{kind}({workers}) FAILED (rc {proc.returncode}):\n{proc.stderr[-3000:]}", flush=True)
                continue
            row = json.loads(out.read_text())
        row["load1_at_start"] = la
        row["child_total_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"  {kind}({workers}): {row['wall_s']:.1f} s for {row['scenes']} scenes "
              f"({row['scenes'] / row['wall_s']:.2f} scenes/s), start-up {row['startup_s']:.1f} s, "
              f"row process {row['child_total_s']:.0f} s, 1-min load at start {la:.2f}", flush=True)
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if not rows:
        sys.exit(1)

    targets = [int(x) for x in args.project.split(",") if x]
    print()
    print(f"`.venv/bin/python scripts/bench_scale.py --config {args.config} --scenes {args.scenes}"
          + (f" --backend {args.backend}" if args.backend else "") + "`: "
          + f"{facts['cpu_model']}, {facts['cpus_usable']} cores, Python {facts['python']}; MPC baseline "
          + f"(backend {cfg.mpc.backend}), {len(scenes)} distinct scenes × "
          + f"{n_ctl} controllers; load average {load0[0]:.2f} before, {load1[0]:.2f} after.")
    print()
    head = ["executor", "workers", "wall (s)", "results/s", "scenes/s", "start-up (s)", "after last result (s)",
            "peak RSS / worker (MB)", "driver peak (MB)"] + [f"{n} scenes (min)" for n in targets]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for r in rows:
        n, wall, su = r["scenes"], r["wall_s"], r["startup_s"]
        report = wall - r["last_result_s"] if r["last_result_s"] is not None else None
        if r["in_process"]:
            worker = f"{r['driver_peak_mb'] - r['driver_rss_before_mb']:.0f} growth (in-process)"
        elif r["executor"] == "process":
            worker = f"{_fmt(r.get('worker_peak_mb'), 0)} (getrusage {r['children_maxrss_mb']:.0f})"
        else:
            worker = f"{_fmt(r.get('worker_peak_mb'), 0)} (+ Ray daemons {_fmt(r.get('other_peak_mb'), 0)})"
        name = r["executor"] + ("†" if r["in_process"] and r["executor"] != "serial" else "")
        proj = [(su + m * (wall - su) / n) / 60 for m in targets]
        cells = [name, str(r["workers"]), f"{wall:.1f}", f"{r['results'] / wall:.2f}", f"{n / wall:.2f}",
                 f"{su:.1f}", _fmt(report), worker, f"{r['driver_peak_mb']:.0f}"] + [f"{p:.1f}" for p in proj]
        print("| " + " | ".join(cells) + " |")
    print()
    # the scene phase (start-up to the last result): what the workers share; its speed-up over the
    # in-process row is the executor's scaling without the fixed start-up and report
    phase = {(r["executor"], r["workers"]): r["last_result_s"] - r["startup_s"] for r in rows
             if r["last_result_s"] is not None}
    ref = phase.get(("serial", 1))
    for (kind, w), sec in phase.items():
        if ref and (kind, w) != ("serial", 1):
            print(f"scene phase {kind}({w}): {sec:.1f} s vs serial(1) {ref:.1f} s = {ref / sec:.2f}× "
                  f"({len(scenes) / sec:.1f} vs {len(scenes) / ref:.1f} scenes/s)")
    print()
    notes = [
        "wall = one `run_experiment` (executor start, every result written, metrics.csv, tables, Fig. 7, "
        "report); scene loading is not timed; each row in a fresh Python process.",
        "start-up = measured separately after the run: process = spawning the pool and importing "
        "`vlmmpc.experiment` in each worker; Ray = `ray.init` + that import on each worker + `ray.shutdown`. "
        "after last result = from the last result written to the end: stopping the pool or Ray, then "
        "metrics.csv, tables, Fig. 7 and report.md/html, serially in the driver for every executor.",
        "projection = start-up + N × (wall − start-up) / scenes (the report taken as linear in N too).",
        "peak RSS / worker: the highest peak RSS of any one worker process, sampled every 0.1 s; "
        "`getrusage` = RUSAGE_CHILDREN ru_maxrss, exact, max over all children; Ray daemons = peak summed "
        "RSS of gcs_server, raylet and Ray's other helper processes; Ray worker RSS includes object-store "
        "pages they touched. driver peak = the `vlmmpc run` process's own peak RSS during the run (VmHWM).",
    ]
    if any(r["in_process"] and r["executor"] != "serial" for r in rows):
        notes.append("† `process` with 1 worker runs in the driver process: `run_tasks` falls back to "
                     "serial for workers ≤ 1, so it spawns nothing and matches serial.")
    for r in rows:
        if r["executor"] == "ray" and "ray_init_s" in r:
            notes.append(f"ray({r['workers']}) start-up: `ray.init` {r['ray_init_s']:.1f} s, a first task on "
                         f"each of {r['probe_pids']} worker(s) {r['ray_first_tasks_s']:.1f} s, "
                         f"`ray.shutdown` {r['ray_shutdown_s']:.1f} s.")
    if not all(r["psutil"] for r in rows):
        notes.append("psutil unavailable: no sampled worker RSS.")
    for note in notes:
        print(f"- {note}")


if __name__ == "__main__":
    main()

"""Reference-memory calibration (``vlmmpc build-memory``, SPEC §6).

Per scene, θ = [N, Q = 1, R, Q_h, v_d, h_d] is fitted so that the closed-loop MPC replay of the
scene (the same simulator as ``vlmmpc run``) reproduces the logged ego: the loss is
``w_s · RMSE(s) + w_v · RMSE(v)`` over the keyframes, minimised by seeded SciPy differential
evolution (N integer) with a fixed budget of ``popsize · 5 · (maxiter + 1)`` evaluations. After
the fit each parameter is probed at ±``ident_delta`` of its range: a parameter whose moves change
the loss by less than ``ident_tol`` is *insensitive*; a parameter is *identified* from a scene
only when it is sensitive and the log excites it for at least ``min_excitation_s``: v_d while the
driver is free (with an obstacle ahead the MPC's headway term and v_d trade off, so a v_d fitted
there is biased), h_d and Q_h while it follows a moving vehicle. Unidentified parameters are
reported as such (not given fake precision) and left out of that parameter's statistics. Scenes whose fit is worse than
``max_rmse`` are dropped and listed. The statistics and the memory itself come from
:mod:`vlmmpc.calibration_stats`.
"""

from __future__ import annotations

from contextlib import closing

import json
import math
import time
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import pandas as pd
from pydantic import Field, model_validator

from vlmmpc.config import ScenesConfig, _Model
from vlmmpc.control.mpc import MPCBank, MPCConfig
from vlmmpc.data.authors_csv import is_untagged
from vlmmpc.executors import TaskError, run_tasks
from vlmmpc.fileio import atomic_write_csv, atomic_write_text
from vlmmpc.experiment import ExecutorSection, MPCSection, SimSection, git_sha, versions
from vlmmpc.runstore import _json_default, package_version, scene_fingerprint, write_manifest
from vlmmpc.sim import SceneTracks, SimConfig, _grid, replay_log, simulate
from vlmmpc.sim.batch import KeyframeLoss, batch_supported, simulate_states_batch
from vlmmpc.types import DrivingParams, InvalidParamsError, Scene

FIT_PARAMS = ("N", "R", "Q_h", "v_d", "h_d")

#: The authors' calibration history beside each of their scene folders (last row: their best θ).
AUTHORS_BEST_FILE = "best_MPC_parameter.csv"


class NoUsableSceneError(RuntimeError):
    """``build-memory`` dropped every scene: there is nothing to build a memory from, so none is
    written. ``calibration`` (the per-scene fits, also in calibration.csv), ``dropped`` (one
    "scene: reason" per scene) and ``authors`` (authors_comparison, or None) are kept for
    diagnosis."""

    def __init__(self, message: str, calibration: pd.DataFrame, dropped: list[str],
                 authors: pd.DataFrame | None = None):
        super().__init__(message)
        self.calibration, self.dropped, self.authors = calibration, dropped, authors


class CalibrationSection(_Model):
    """Fit settings. Bounds per SPEC §6; weights in 1/m and s/m; budget via popsize/maxiter."""

    bounds: dict[str, tuple[float, float]] = Field(default_factory=lambda: {
        "N": (5, 15), "R": (0.1, 5.0), "Q_h": (0.1, 5.0), "v_d": (0.5, 15.0), "h_d": (0.5, 4.0)})
    Q: float = Field(1.0, gt=0)
    weight_s: float = Field(1.0, ge=0)
    weight_v: float = Field(1.0, ge=0)
    popsize: int = Field(4, ge=2)
    maxiter: int = Field(17, ge=1)
    #: SciPy's DE update scheme. ``deferred`` (default): each generation's trial vectors are
    #: scored together, their replays batched (several times faster); ``immediate``: one trial
    #: at a time, the population updated after each (the scheme of memories built before
    #: 2026-12-18: the same seed gives those fits again). Same budget either way.
    updating: Literal["deferred", "immediate"] = "deferred"
    #: (deferred only) stop a trial's replay once its loss is surely above the population
    #: member it competes with: the same fit, fewer replay steps (tested equal)
    early_stop: bool = True
    seed: int = 0
    max_rmse: float = Field(1.5, gt=0)
    ident_delta: float = Field(0.15, gt=0, le=0.5)
    ident_tol: float = Field(0.02, ge=0)
    min_excitation_s: float = Field(4.0, ge=0)

    @model_validator(mode="after")
    def _check_bounds(self):
        missing = [p for p in FIT_PARAMS if p not in self.bounds]
        extra = [p for p in self.bounds if p not in FIT_PARAMS]
        if missing or extra:
            raise ValueError(f"calibration.bounds needs exactly {FIT_PARAMS}; missing {missing}, unknown {extra}")
        for p, (lo, hi) in self.bounds.items():
            if not lo < hi:
                raise ValueError(f"calibration.bounds.{p}: lower {lo} must be below upper {hi}")
        probe = DrivingParams(N=int(self.bounds["N"][0]), Q=self.Q, R=self.bounds["R"][0],
                              Q_h=self.bounds["Q_h"][0], v_d=self.bounds["v_d"][0], h_d=self.bounds["h_d"][0])
        hi = DrivingParams(N=int(self.bounds["N"][1]), Q=self.Q, R=self.bounds["R"][1],
                           Q_h=self.bounds["Q_h"][1], v_d=self.bounds["v_d"][1], h_d=self.bounds["h_d"][1])
        probs = probe.problems() + hi.problems()
        if probs:
            raise ValueError("calibration.bounds outside the MPC's admissible θ: " + "; ".join(probs))
        return self

    @property
    def budget(self) -> int:
        return self.popsize * len(FIT_PARAMS) * (self.maxiter + 1)


class StatisticsSection(_Model):
    alpha: float = Field(0.05, gt=0, lt=1)
    test: Literal["welch", "mannwhitney", "either", "both"] = "welch"


class BuildMemoryConfig(_Model):
    """``vlmmpc build-memory`` config."""

    name: str = "memory"
    scenes: ScenesConfig = ScenesConfig()
    mpc: MPCSection = MPCSection(backend="daqp")
    sim: SimSection = SimSection()
    calibration: CalibrationSection = CalibrationSection()
    statistics: StatisticsSection = StatisticsSection()
    executor: ExecutorSection = ExecutorSection()
    out_dir: Path | None = None

    def mpc_config(self) -> MPCConfig:
        return MPCConfig(dt=self.sim.dt, front_offset=self.scenes.ego.rear_axle_to_front, **self.mpc.model_dump())

    def sim_config(self) -> SimConfig:
        return self.sim.to_config(self.scenes.build.corridor_half_width)

    def config_hash(self) -> str:
        import hashlib

        blob = self.model_dump_json(exclude={"out_dir", "executor"})
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


class SceneObjective:
    """Loss of θ on one scene: closed-loop replay vs the log at the keyframes."""

    def __init__(self, scene: Scene, mpc: MPCConfig, sim: SimConfig, cal: CalibrationSection):
        self.scene, self.sim, self.cal = scene, sim, cal
        self.bank = MPCBank(mpc)
        self.grid = _grid(scene, sim.dt)
        self.tracks = SceneTracks(scene, self.grid)
        self.keep = scene.t <= self.grid[-1] + 1e-9
        self.evaluations = 0
        #: replays stopped once surely worse than their DE target, and the control steps skipped
        self.stopped_early = self.steps_skipped = self.steps_total = 0
        #: why the replays cannot run batched ("" when they can)
        self.batch_reason = batch_supported(mpc, sim)

    def theta(self, x: np.ndarray) -> DrivingParams:
        return DrivingParams(N=int(round(x[0])), Q=self.cal.Q, R=float(x[1]), Q_h=float(x[2]),
                             v_d=float(x[3]), h_d=float(x[4]))

    def errors(self, theta: DrivingParams, *, states_only: bool = False) -> tuple[float, float, int]:
        """(RMSE of s in m, RMSE of v in m/s, collisions) of the replay with θ. ``states_only``:
        the same replay without the contact test (collisions reported as 0), for the loss."""
        res = simulate(self.scene, theta, mpc=self.bank.cfg, cfg=self.sim, bank=self.bank, tracks=self.tracks,
                       states_only=states_only)
        tr = res.trajectory
        rs, rv = self._rmse(tr["t"].to_numpy(), tr["s"].to_numpy(), tr["v"].to_numpy())
        return rs, rv, len(res.collisions)

    def _rmse(self, t_traj: np.ndarray, s_traj: np.ndarray, v_traj: np.ndarray) -> tuple[float, float]:
        """(RMSE of s in m, RMSE of v in m/s) of a replayed trajectory against the logged keyframes."""
        t = self.scene.t[self.keep]
        s = np.interp(t, t_traj, s_traj)
        v = np.interp(t, t_traj, v_traj)
        rs = float(np.sqrt(np.mean((s - self.scene.ego_s[self.keep]) ** 2)))
        rv = float(np.sqrt(np.mean((v - self.scene.ego_v[self.keep]) ** 2)))
        return rs, rv

    def _loss(self, rs: float, rv: float) -> float:
        return self.cal.weight_s * rs + self.cal.weight_v * rv

    def __call__(self, x: np.ndarray) -> float:
        self.evaluations += 1
        rs, rv, _ = self.errors(self.theta(x), states_only=True)
        return self._loss(rs, rv)

    def many(self, xs: np.ndarray, targets: np.ndarray | None = None) -> np.ndarray:
        """The loss of each column of ``xs`` (5, S) — SciPy's vectorised layout, always: a list of
        θ rows must be passed transposed (a (5, 5) array is ambiguous otherwise) — or of one θ
        (a 1-D ``xs``): the S replays run in lock step (:func:`~vlmmpc.sim.batch.simulate_states_batch`,
        the same numbers as :meth:`__call__` one by one) where the setup allows, else one by one.

        ``targets`` (S,): the loss each trial must not exceed to be kept (its DE population
        member's). A replay whose loss is surely above its target is stopped early and reported
        with the lower bound reached (still above the target, so rejected just the same)."""
        xs = np.asarray(xs, dtype=float)
        if xs.ndim == 2 and xs.shape[0] != len(FIT_PARAMS):
            raise ValueError(f"SceneObjective.many: expected ({len(FIT_PARAMS)}, S) columns, got shape {xs.shape}")
        cols = xs.T if xs.ndim == 2 else np.atleast_2d(xs)
        if self.batch_reason:
            return np.array([self(x) for x in cols])
        thetas = [self.theta(x) for x in cols]
        stop = None
        if targets is not None:
            k = self.keep
            stop = KeyframeLoss(t=self.scene.t[k], s=self.scene.ego_s[k], v=self.scene.ego_v[k],
                                w_s=self.cal.weight_s, w_v=self.cal.weight_v, targets=np.asarray(targets, float))
        states = simulate_states_batch(self.scene, thetas, mpc=self.bank.cfg, cfg=self.sim, tracks=self.tracks,
                                       early_stop=stop)
        self.evaluations += len(thetas)
        out = np.empty(len(thetas))
        for i, st in enumerate(states):
            if stop is not None and np.isfinite(stop.bounds[i]):
                out[i] = stop.bounds[i]
                self.stopped_early += 1
                self.steps_skipped += int(np.isnan(st[:, 0]).sum())
            else:
                out[i] = self._loss(*self._rmse(self.grid, st[:, 0], st[:, 1]))
        self.steps_total += states.shape[0] * states.shape[1]
        return out


def fit_scene(scene: Scene, cfg: BuildMemoryConfig) -> dict:
    """Fit θ on one scene; returns one calibration.csv row (see the module docstring)."""
    from scipy.optimize import differential_evolution

    t0 = time.perf_counter()
    cal = cfg.calibration
    obj = SceneObjective(scene, cfg.mpc_config(), cfg.sim_config(), cal)
    bounds = [tuple(map(float, cal.bounds[p])) for p in FIT_PARAMS]
    kw = dict(integrality=[True, False, False, False, False], popsize=cal.popsize, maxiter=cal.maxiter,
              tol=0.0, atol=0.0, polish=False, init="latinhypercube", updating=cal.updating)
    if cal.updating == "immediate":
        res = differential_evolution(obj, bounds, seed=cal.seed, **kw)
    else:
        res = _deferred_fit(obj, bounds, cal, kw)
    x = np.asarray(res.x, dtype=float)
    best = float(res.fun)
    n_fit = obj.evaluations
    # probes: each parameter at ±ident_delta of its range (all replays at once)
    probes, owner = [], []
    for i, p in enumerate(FIT_PARAMS):
        lo, hi = bounds[i]
        step = cal.ident_delta * (hi - lo)
        if p == "N":
            step = max(1.0, round(step))
        for sgn in (-1, 1):
            xx = x.copy()
            xx[i] = float(np.clip(x[i] + sgn * step, lo, hi))
            if xx[i] != x[i]:
                probes.append(xx)
                owner.append(p)
    losses = obj.many(np.array(probes).T) if probes else np.zeros(0)  # one column per probe
    identified = {}
    for p in FIT_PARAMS:
        mine = [float(v) for v, o in zip(losses, owner) if o == p]
        identified[p] = bool(mine) and min(mine) - best > cal.ident_tol
    # excitation from the log: v_d shows only while the driver is free, h_d / Q_h only while it
    # follows a moving vehicle (with an obstacle ahead the MPC's gap term and v_d trade off)
    log = replay_log(scene, obj.sim).trajectory
    dt = obj.sim.dt
    free_time = float((log["obstacle_kind"] == "").sum() * dt)
    follow_time = float(((log["obstacle_kind"] == "vehicle") & (log["obstacle_v"] > 1.0)).sum() * dt)
    sensitive = dict(identified)
    need = cal.min_excitation_s
    identified["v_d"] = identified["v_d"] and free_time >= need
    identified["h_d"] = identified["h_d"] and follow_time >= need
    identified["Q_h"] = identified["Q_h"] and follow_time >= need
    theta = obj.theta(x)
    rs, rv, n_coll = obj.errors(theta)
    row = {"scene_token": scene.token, "scene_name": scene.name, "source": scene.source,
           **{k: bool(v) for k, v in scene.tags.as_dict().items()}, **theta.as_dict(),
           "rmse": best, "rmse_s": rs, "rmse_v": rv, "mse_s": rs * rs, "collisions": n_coll,
           "evaluations": obj.evaluations, "fit_evaluations": n_fit, "stopped_early": obj.stopped_early,
           "replay_steps_skipped": round(obj.steps_skipped / max(obj.steps_total, 1), 4),
           **{f"identified_{p}": identified[p] for p in FIT_PARAMS},
           **{f"sensitive_{p}": sensitive[p] for p in FIT_PARAMS},
           "identified_any": any(identified.values()), "free_time": free_time,
           "following_time": follow_time, "fit_seconds": time.perf_counter() - t0,
           "leaders": len(scene.leader_ids), "binding_stop_lines": sum(s.binds for s in scene.stop_lines)}
    return row


def _deferred_fit(obj: SceneObjective, bounds: list, cal: CalibrationSection, kw: dict):
    """Differential evolution with ``updating="deferred"``: each generation's trials scored by
    :meth:`SceneObjective.many`. With ``early_stop``, SciPy's own solver loop (what
    ``differential_evolution`` runs; an int seed seeds it as ``differential_evolution``'s does) with
    a callback that hands each generation's population losses to the objective as the next trials'
    targets; without it — or where this SciPy's solver class is not reachable — the public
    function (the same fit, as early stopping never changes one)."""
    from scipy.optimize import differential_evolution

    try:
        from scipy.optimize._differentialevolution import DifferentialEvolutionSolver
    except ImportError:  # pragma: no cover - a SciPy that moved its private class
        DifferentialEvolutionSolver = None
    if not cal.early_stop or DifferentialEvolutionSolver is None:
        return differential_evolution(obj.many, bounds, seed=cal.seed, vectorized=True, **kw)
    state: dict = {"targets": None, "solver": None}

    def func(xs):
        return obj.many(xs, targets=state["targets"])

    def after_generation(*_args, **_kwargs):  # called once per generation, old or new callback API
        energies = getattr(state["solver"], "population_energies", None)
        state["targets"] = None if energies is None else np.array(energies, dtype=float)

    common = dict(vectorized=True, callback=after_generation, **kw)
    try:
        solver = DifferentialEvolutionSolver(func, bounds, rng=cal.seed, **common)
    except TypeError:  # SciPy < 1.15 names it seed
        solver = DifferentialEvolutionSolver(func, bounds, seed=cal.seed, **common)
    state["solver"] = solver
    with solver:
        return solver.solve()


def fit_fingerprint(scene: Scene) -> str:
    """The scene data a fit depends on (:func:`~vlmmpc.runstore.scene_fingerprint` without the
    tags, which only the statistics use: a retagged scene keeps its fit)."""
    import dataclasses

    from vlmmpc.types import SceneTags

    return scene_fingerprint(dataclasses.replace(scene, tags=SceneTags()))


def _fit_task(args: tuple[Scene, BuildMemoryConfig]) -> dict:
    return fit_scene(*args)


def calibrate(cfg: BuildMemoryConfig, scenes: list[Scene], out: Path, *,
              progress: Callable[[int, int, str], None] | None = None, force: bool = False) -> pd.DataFrame:
    """Fit every scene (resuming from per-scene results of the same config), in parallel per
    ``cfg.executor``; each result is written to ``out/calibration/<scene>.json`` as it finishes."""
    out = Path(out)
    cdir = out / "calibration"
    cdir.mkdir(parents=True, exist_ok=True)
    h = cfg.config_hash()
    # a fit is reused only for the same config, the same scene data (an edited or replaced log
    # is fitted again) and the same code (as `vlmmpc run` does with its results)
    code = package_version()
    rows: dict[str, dict] = {}
    todo = []
    fingerprints = {sc.token: fit_fingerprint(sc) for sc in scenes}  # once a scene: resume check and write
    for sc in scenes:
        p = cdir / f"{sc.name}.json"
        if p.is_file() and not force:
            try:
                rec = json.loads(p.read_text())
            except json.JSONDecodeError:
                rec = {}
            if (rec.get("config_hash") == h and rec.get("scene_token") == sc.token
                    and rec.get("scene_fingerprint") == fingerprints[sc.token] and rec.get("code") == code):
                # the fit does not depend on the tags, the statistics do: take today's (the
                # authors' tags table is user-editable)
                rows[sc.token] = {**rec, **{k: bool(v) for k, v in sc.tags.as_dict().items()}}
                continue
        todo.append(sc)
    done = len(rows)
    if progress is not None:
        progress(done, len(scenes), "resumed" if done else "")
    errors = []
    with closing(run_tasks(_fit_task, [(sc, cfg) for sc in todo], kind=cfg.executor.kind,
                           workers=cfg.executor.workers, address=cfg.executor.address)) as stream:
        for i, result in stream:
            sc = todo[i]
            if isinstance(result, TaskError):
                errors.append(f"{sc.name}: {result.message}")
            else:
                result["config_hash"] = h
                result["scene_fingerprint"] = fingerprints[sc.token]
                result["code"] = code
                atomic_write_text(cdir / f"{sc.name}.json", json.dumps(result, default=_json_default))
                rows[sc.token] = result
            done += 1
            if progress is not None:
                progress(done, len(scenes), sc.name)
    if errors:
        raise RuntimeError("calibration failed for: " + "; ".join(errors))
    df = pd.DataFrame([rows[sc.token] for sc in scenes])
    # an untagged scene (no row in the authors' tags table) has an unknown cell: fitted and listed,
    # but not counted in any cell or factor test as if it were a clear-day, non-intersection scene
    df["tagged"] = [not is_untagged(sc) for sc in scenes]
    max_rmse = cfg.calibration.max_rmse
    df["kept"] = (df["rmse"] <= max_rmse) & df["identified_any"] & df["tagged"]
    how = {sc.token: ("give it tags (scenes.tags_table) to use its fit" if sc.source == "authors_csv" else
                      "write its conditions into scene.description (e.g. 'Night, rain') to use its fit")
           for sc in scenes}
    df["drop_reason"] = [
        (f"untagged: its memory cell is unknown — {how[tok]}" if not tagged else
         f"our fit's loss {r:.2f} > max_rmse {max_rmse} (the optimiser's best within "
         f"calibration.popsize/maxiter: a better θ may exist, or the closed loop cannot follow this log)"
         if r > max_rmse else "no parameter identifiable from this scene" if not ident else
         "the fit's loss is not a number (NaN/inf: the closed loop or the log gave no finite error)"
         if not np.isfinite(r) else "")
        for tok, tagged, r, ident in zip(df["scene_token"], df["tagged"], df["rmse"], df["identified_any"])]
    return df


def authors_best_theta(path: Path) -> list[float]:
    """The last row of an authors' ``best_MPC_parameter.csv`` — their best
    ``[N, Q, R, Q_h, v_d, h_d]`` (header row ``0,…,5``, one random-search step per row)."""
    try:
        tab = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} cannot be read as CSV ({exc})") from exc
    if tab.shape[1] != 6 or not len(tab):
        raise ValueError(f"{path}: expected rows of 6 values [N, Q, R, Q_h, v_d, h_d], got shape {tab.shape}")
    return [float(v) for v in tab.iloc[-1].to_numpy(dtype=float)]


def authors_comparison(df: pd.DataFrame, scenes_dir: Path, scenes: list[Scene] | None = None,
                       cfg: "BuildMemoryConfig | None" = None) -> pd.DataFrame | None:
    """Our fit beside the authors' best θ (last row of ``best_MPC_parameter.csv`` in each scene
    folder), both scored the same way: their θ is *replayed in our closed loop* (same scene,
    simulator, MPC and loss as our fit; ``scenes`` and ``cfg`` needed, else their columns are
    NaN). Their own fit quality came from a straight-line simulation we do not have, so it is
    not quoted. Columns: ``scene``, ``theirs_theta``, ``theirs_loss`` (w_s·RMSE(s) + w_v·RMSE(v)),
    ``theirs_mse_m2`` (MSE of s, m²), ``theirs_collisions``, ``theirs_note`` (why their θ could
    not be replayed, e.g. outside the MPC's bounds), ``ours_theta``, ``ours_loss``,
    ``ours_mse_m2``, ``ours_collisions``. None when no scene has the file."""
    by_token = {sc.token: sc for sc in scenes or []}
    rows = []
    for r in df.itertuples():
        f = Path(scenes_dir) / r.scene_token / AUTHORS_BEST_FILE
        if not f.is_file() and Path(scenes_dir).name == r.scene_token:
            f = Path(scenes_dir) / AUTHORS_BEST_FILE  # dataroot is the scene folder itself
        if not f.is_file():
            continue
        loss = mse = math.nan
        coll: float | int = math.nan
        note = ""
        try:
            best = authors_best_theta(f)
            theta = DrivingParams.from_list([int(round(best[0])), *best[1:]])
            probs = theta.problems(cfg.mpc.v_max if cfg is not None else 20.0)
        except (ValueError, InvalidParamsError) as exc:
            best, probs, note = [], [], str(exc)
        if probs:
            note = "not replayable: " + "; ".join(probs)
        elif best and (cfg is None or r.scene_token not in by_token):
            note = "not replayed (no scene or config given)"
        elif best:
            obj = SceneObjective(by_token[r.scene_token], cfg.mpc_config(), cfg.sim_config(), cfg.calibration)
            rs, rv, coll = obj.errors(theta)
            loss = obj._loss(rs, rv)
            mse = rs * rs
        rows.append({"scene": r.scene_token, "theirs_theta": [round(float(v), 3) for v in best],
                     "theirs_loss": round(loss, 4), "theirs_mse_m2": round(mse, 3), "theirs_collisions": coll,
                     "theirs_note": note,
                     "ours_theta": [r.N, r.Q, round(r.R, 3), round(r.Q_h, 3), round(r.v_d, 3), round(r.h_d, 3)],
                     "ours_loss": round(float(r.rmse), 4), "ours_mse_m2": round(float(r.mse_s), 3),
                     "ours_collisions": int(r.collisions)})
    return pd.DataFrame(rows) if rows else None


def _write_authors_comparison(cfg: BuildMemoryConfig, df: pd.DataFrame, scenes: list[Scene],
                              out: Path) -> pd.DataFrame | None:
    if cfg.scenes.source != "authors":
        return None
    comp = authors_comparison(df, cfg.scenes.resolved_dataroot(), scenes=scenes, cfg=cfg)
    if comp is not None:
        atomic_write_csv(out / "authors_comparison.csv", comp, index=False)
    return comp


def _no_usable_scene(cfg: BuildMemoryConfig, df: pd.DataFrame, scenes: list[Scene], out: Path,
                     memory_path: Path | None) -> None:
    """Every scene was dropped: keep calibration.csv (and authors_comparison.csv) for
    diagnosis, write no memory, raise :class:`NoUsableSceneError` naming each scene's reason."""
    dropped = [f"{r.scene_name}: {r.drop_reason}" for r in df.itertuples()]
    comp = _write_authors_comparison(cfg, df, scenes, out)
    target = memory_path or out / "memory.yaml"
    stale = (f" (the {target} already there is from an earlier build, not from these scenes)"
             if Path(target).exists() else "")
    shown = "; ".join(dropped[:20]) + (f"; … {len(dropped) - 20} more" if len(dropped) > 20 else "")
    raise NoUsableSceneError(
        f"every scene was dropped ({len(dropped)} of {len(df)}), so no memory was written{stale}: {shown}. "
        f"The fits are in {out / 'calibration.csv'}"
        + (f" (the authors' θ replayed beside ours: {out / 'authors_comparison.csv'})" if comp is not None else "")
        + f". Loosen calibration.max_rmse "
        f"(now {cfg.calibration.max_rmse}), raise the budget (calibration.popsize/maxiter), or add scenes "
        f"that excite the parameters (free driving for v_d, following a moving vehicle for h_d and Q_h)",
        df, dropped, comp)


def unidentified_note(kept: pd.DataFrame, p: str, cal: CalibrationSection) -> str:
    """Why no kept scene identifies parameter ``p`` and what the memory holds for it instead (the
    mean of all kept fits, in every cell): the loss is flat in it everywhere, or — on the scenes
    whose loss reacts to it — the log does not excite it (v_d needs free driving, h_d and Q_h
    following a moving vehicle, each for ``min_excitation_s``), so their values are biased by
    the scene (a slow approach to a stopped car sets v_d low)."""
    n = len(kept)
    col = f"sensitive_{p}"
    n_sens = int(kept[col].astype(bool).sum()) if col in kept else 0
    text = (f"no kept scene identifies it: the mean of all {n} kept fits, in every cell (not tested: its "
            f"rows of factor_tests.csv hold counts and means only)")
    if n_sens:
        what = "free driving" if p == "v_d" else "following a moving vehicle"
        text += (f"; the loss reacts to it on {n_sens} of them, but none has {cal.min_excitation_s:g} s of {what} "
                 f"to excite it, so those values are set by the scene (biased), not by the driver's preference")
        if n_sens < n:
            text += f"; flat in it on the other {n - n_sens}"
    else:
        text += "; the loss is flat in it on every kept scene (any value fits as well)"
    return text


def build_memory(cfg: BuildMemoryConfig, out: Path, *, memory_path: Path | None = None,
                 progress: Callable[[int, int, str], None] | None = None, force: bool = False,
                 scenes: list[Scene] | None = None) -> dict:
    """The whole command: calibrate, test, merge, write memory + calibration.csv + figures."""
    from vlmmpc import calibration_stats as CS
    from vlmmpc.data.sources import load_configured_scenes

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scenes = scenes if scenes is not None else load_configured_scenes(cfg.scenes)
    df = calibrate(cfg, scenes, out, progress=progress, force=force)
    atomic_write_csv(out / "calibration.csv", df, index=False)
    if not df["kept"].any():
        _no_usable_scene(cfg, df, scenes, out, memory_path)  # raises: no memory from nothing
    # A parameter that no kept scene identifies (typically N: the closed loop barely reacts to
    # it) would leave every cell empty although any value fits equally well: pool all kept fits
    # for it instead, and say so in the memory.
    stats_df = df.copy()
    unidentified = []
    for p in FIT_PARAMS:
        col = f"identified_{p}"
        if not (stats_df["kept"] & stats_df[col]).any() and stats_df["kept"].any():
            stats_df[col] = True
            unidentified.append(p)
    tests = CS.factor_tests(stats_df, unidentified)  # arbitrary values: not tested, pooled everywhere
    atomic_write_csv(out / "factor_tests.csv", tests, index=False)
    dropped = [f"{r.scene_name}: {r.drop_reason}" for r in df.itertuples() if not r.kept]
    dataset = f"{cfg.scenes.source}:{cfg.scenes.resolved_dataroot()}:{cfg.scenes.version}"
    memory = CS.build_memory(stats_df, alpha=cfg.statistics.alpha, test=cfg.statistics.test, name=cfg.name,
                             source=f"vlmmpc build-memory (git {git_sha()})", dataset=dataset,
                             config_hash=cfg.config_hash(), dropped=dropped, untestable=unidentified,
                             Q=cfg.calibration.Q)
    # the lower layer the fits hold for (a memory fitted with one gap cost is not the other's)
    memory.meta["fitted_with_mpc"] = {"gap_cost": cfg.mpc.gap_cost, "min_time_headway": cfg.mpc.min_time_headway,
                                      "soft_min_gap": cfg.mpc.soft_min_gap}
    if unidentified:
        memory.meta["identified_by_no_scene"] = {p: unidentified_note(df[df["kept"]], p, cfg.calibration)
                                                 for p in unidentified}
    mem_path = memory.save(memory_path or out / "memory.yaml")
    figs = out / "figures"
    CS.plot_pvalue_heatmap(tests, figs / "fig4_pvalues.png", alpha=cfg.statistics.alpha, Q=cfg.calibration.Q)
    # the scenes the tests and the memory use (an unidentified parameter pooled from every kept fit)
    CS.plot_cell_histograms(stats_df, figs / "cell_histograms.png",
                            merged=CS.merged_cells(stats_df, tests, cfg.statistics.alpha, cfg.statistics.test))
    comp = _write_authors_comparison(cfg, df, scenes, out)
    manifest = {"name": cfg.name, "config_hash": cfg.config_hash(), "config": json.loads(cfg.model_dump_json()),
                "versions": versions(), "git_sha": git_sha(), "wall_s": round(time.perf_counter() - t0, 2),
                "budget_per_scene": cfg.calibration.budget, "memory": str(mem_path), "n_scenes": len(scenes),
                "dropped": dropped}
    write_manifest(out, manifest)
    return {"calibration": df, "tests": tests, "memory": memory, "memory_path": mem_path,
            "dropped": dropped, "authors": comp}

"""Many closed-loop replays of one scene at once, each with its own fixed θ (calibration).

``vlmmpc build-memory`` scores hundreds of candidate θ per scene, each by a whole closed-loop
replay (:func:`~vlmmpc.sim.loop.simulate` with ``states_only``). Run one at a time, a replay step
is mostly Python overhead around a ≈ 10 µs QP: the obstacle selection, the plant, the packing of
the QP data. :func:`simulate_states_batch` runs P replays in lock step instead: per step, the
selection (with each run's own :class:`~vlmmpc.sim.obstacles.SelectionMemory`), the yield
look-ahead, the obstacle prediction x⁻¹ and the plant are computed for all P runs with one NumPy
operation each; only the QP is solved per run (DAQP, each run with its own warm start).

It is the *same* closed loop, operation for operation: the same selection rules (a road user
coming from behind is never followed, one that was ahead and has been reached stays an obstacle,
crossing traffic within the look-ahead, binding stop lines), the same MPC (the
:class:`~vlmmpc.control.daqp_backend.DaqpMPC` problem data and warm start of a fresh run), the same
failure fallbacks as :class:`~vlmmpc.control.mpc.MPCBank` (shifted plan, maximum braking, coast)
and the same plant. The floating-point operations are the same too (stacked ``matmul`` where the
serial loop uses a matrix–vector product: NumPy evaluates each stacked item the same way), so the
states equal :func:`simulate`'s bit for bit — tested over scenes, seeds and random θ
(tests/test_sim_batch.py).

Scope: fixed θ per run (no upper layer), the ``daqp`` backend, replayed traffic
(``agents: replay``), no ``stop_on_collision``; anything else raises :class:`ValueError` (use
:func:`simulate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vlmmpc.control.daqp_backend import DaqpMPC, WarmQP
from vlmmpc.control.mpc import MPCConfig, solver_weights
from vlmmpc.control.plant import discretize
from vlmmpc.interrupts import check_stop
from vlmmpc.sim.loop import _grid, check_mpc_geometry
from vlmmpc.sim.obstacles import LOOK_AHEAD_MARGIN, SceneTracks, _step_times, _view
from vlmmpc.types import DrivingParams, Scene


def batch_supported(mpc: MPCConfig, cfg) -> str:
    """Why :func:`simulate_states_batch` cannot run this setup ("" when it can)."""
    if mpc.backend != "daqp":
        return f"mpc.backend is {mpc.backend!r} (the batched replay solves with daqp)"
    if cfg.agents != "replay":
        return f"sim.agents is {cfg.agents!r} (the batched replay replays the logged traffic)"
    if cfg.stop_on_collision:
        return "sim.stop_on_collision is on (the batched replay has no contact test)"
    if abs(mpc.dt - cfg.dt) > 1e-12:
        return f"mpc.dt ({mpc.dt}) differs from sim.dt ({cfg.dt})"
    return ""


@dataclass
class KeyframeLoss:
    """Stop a replay as soon as its loss ``w_s·RMSE(s) + w_v·RMSE(v)`` against the logged
    keyframes (times ``t`` s, positions ``s`` m, speeds ``v`` m/s) is surely above ``targets[p]``.

    The loss only grows as keyframes are passed (the RMSEs share the denominator, the number of
    keyframes), so the part summed so far is a lower bound; a replay is stopped once that bound
    exceeds its target by 1e-9 (relative, and absolute). Differential evolution compares a trial
    only with its own population member and keeps it only when it is not worse, so a trial
    stopped this way is rejected exactly as the full replay would have been. After the call,
    ``bounds[p]`` is the bound at which run p stopped (NaN: it ran to the end)."""

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    w_s: float
    w_v: float
    targets: np.ndarray
    bounds: np.ndarray = field(default_factory=lambda: np.zeros(0))


class _KeyframeBound:
    """The running lower bound of :class:`KeyframeLoss` during one batch (internal run order)."""

    def __init__(self, spec: KeyframeLoss, grid: np.ndarray, order: list[int]):
        n = len(grid)
        self.spec = spec
        self.targets = np.asarray(spec.targets, dtype=float)[order]
        self.limit = self.targets + 1e-9 * (1.0 + np.abs(self.targets))
        self.K = max(len(spec.t), 1)
        self.ss_s = np.zeros(len(order))
        self.ss_v = np.zeros(len(order))
        self.bound = np.full(len(order), np.nan)
        # keyframe j is interpolated between grid i and i + 1: final once step i + 1 is known
        i = np.clip(np.searchsorted(grid, spec.t, side="right") - 1, 0, max(n - 2, 0))
        self.at_step: dict[int, list[int]] = {}
        for j, ij in enumerate(i.tolist()):
            self.at_step.setdefault(min(ij + 1, n - 1), []).append(j)
        span = grid[np.minimum(i + 1, n - 1)] - grid[i]
        self.lo, self.w = i, (spec.t - grid[i]) / np.where(span > 0, span, 1.0)

    def step(self, k: int, out: np.ndarray) -> np.ndarray | None:
        """Runs (mask) whose bound passed their target once the states of step ``k`` are in
        (runs already stopped excluded)."""
        js = self.at_step.get(k)
        if js is None:
            return None
        sp = self.spec
        for j in js:
            i, w = self.lo[j], self.w[j]
            a, b = out[:, i], out[:, min(i + 1, out.shape[1] - 1)]
            es = a[:, 0] + w * (b[:, 0] - a[:, 0]) - sp.s[j]
            ev = a[:, 1] + w * (b[:, 1] - a[:, 1]) - sp.v[j]
            self.ss_s += es * es
            self.ss_v += ev * ev
        bound = sp.w_s * np.sqrt(self.ss_s / self.K) + sp.w_v * np.sqrt(self.ss_v / self.K)
        over = np.isnan(self.bound) & (bound > self.limit)
        if over.any():
            self.bound[over] = bound[over]
            return over
        return None


class _Run:
    """One replay's solver state: its θ's two QPs (with / without an obstacle), warm start and
    the MPCBank fallback state (last plan, its age)."""

    __slots__ = ("N", "parts", "keys", "qp", "ns", "plan", "plan_age", "done")

    def __init__(self, theta: DrivingParams, mpc: DaqpMPC):
        self.N = theta.N
        base = (*solver_weights(theta), theta.h_d)
        self.keys = (base + (False,), base + (True,))
        self.parts = (mpc._parts(*self.keys[0]), mpc._parts(*self.keys[1]))
        self.qp = WarmQP()
        self.ns = mpc.n_slack
        self.plan: np.ndarray | None = None
        self.plan_age = 0
        self.done = False  # stopped early (KeyframeLoss)


class _Horizon:
    """The runs ``lo:hi`` (all with horizon N), stacked: per step one ``matmul`` per variant
    (without / with an obstacle) writes every run's [f; b_l; b_u] = M q + c into a buffer of
    which each run's f, b_l, b_u are fixed views."""

    def __init__(self, N: int, lo: int, hi: int, runs: list[_Run], v_d: np.ndarray, nq: int):
        self.N, self.lo, self.hi = N, lo, hi
        self.runs = runs[lo:hi]
        self.M = [np.stack([r.parts[ho].M for r in self.runs]) for ho in (0, 1)]
        self.c = [np.stack([r.parts[ho].c for r in self.runs]) for ho in (0, 1)]
        self.q = np.zeros((hi - lo, nq, 1))
        self.q[:, 3, 0] = v_d[lo:hi]
        self.q[:, -1, 0] = 1.0
        p = self.runs[0].parts[0]
        nz, m = p.nf, p.m
        self.buf = [np.empty(M.shape[:2] + (1,)) for M in self.M]
        #: per variant, per run: (f, b_l, b_u) views into buf
        self.views = [[(v[:nz, 0], v[nz:nz + m, 0], v[nz + m:, 0]) for v in buf] for buf in self.buf]

    def update(self, x: np.ndarray, limit0: np.ndarray, free: bool, obs: bool) -> None:
        """Fill the buffers from the states ``x`` (P, 3) and the obstacle predictions ``limit0``
        (P, n_max; 0 where a run has no obstacle); ``free``/``obs``: whether any run of this
        horizon has no obstacle / one."""
        q, lo, hi = self.q, self.lo, self.hi
        q[:, 0:3, 0] = x[lo:hi]
        q[:, 4:4 + self.N, 0] = limit0[lo:hi, :self.N]
        for h, use in ((0, free), (1, obs)):
            if use:
                np.matmul(self.M[h], q, out=self.buf[h])  # per run the product M @ q
                self.buf[h][:, :, 0] += self.c[h]


def simulate_states_batch(scene: Scene, thetas: list[DrivingParams], *, mpc: MPCConfig, cfg,
                          tracks: SceneTracks | None = None, early_stop: KeyframeLoss | None = None) -> np.ndarray:
    """States ``[s, v, a]`` (m, m/s, m/s²), shape (P, n_steps, 3), of P closed-loop replays of
    ``scene`` with the fixed parameters ``thetas`` (one per replay, each validated), on the
    control grid of :func:`~vlmmpc.sim.loop.simulate` — its ``trajectory[["s", "v", "a"]]`` with
    ``states_only=True``, for each θ. ``cfg``: the :class:`~vlmmpc.sim.loop.SimConfig`;
    ``tracks``: the scene's tracks on that grid, reused across calls. ``early_stop``: stop each
    run once its keyframe loss is surely above its target (:class:`KeyframeLoss`); the states of
    a stopped run are NaN from the step after its stop."""
    why = batch_supported(mpc, cfg)
    if why:
        raise ValueError(f"simulate_states_batch: {why}; use vlmmpc.sim.simulate")
    check_mpc_geometry(mpc, scene)
    thetas = [th.validated(mpc.v_max) for th in thetas]
    P = len(thetas)
    grid = _grid(scene, cfg.dt)
    n = len(grid)
    if tracks is None or tracks.s.shape[1:] != (n,):
        tracks = SceneTracks(scene, grid)
    out = np.empty((P, n, 3))
    if P == 0:
        return out
    # the runs ordered by horizon (each horizon a contiguous block); ``out`` in the caller's order
    order = sorted(range(P), key=lambda i: thetas[i].N)
    thetas = [thetas[i] for i in order]
    mpcs: dict[int, DaqpMPC] = {}
    runs = []
    for th in thetas:
        if th.N not in mpcs:
            mpcs[th.N] = DaqpMPC(th.N, mpc)
        runs.append(_Run(th, mpcs[th.N]))
    v_d = np.array([th.v_d for th in thetas], dtype=float)
    horizons, lo = [], 0
    for i in range(1, P + 1):
        if i == P or runs[i].N != runs[lo].N:
            horizons.append(_Horizon(runs[lo].N, lo, i, runs, v_d, mpcs[runs[lo].N].nq))
            lo = i
    n_max = max(r.N for r in runs)
    dt = cfg.dt
    kdt = _step_times(n_max, dt)
    a_mat, b_vec = discretize(mpc.tau, dt)
    a_stack = a_mat[None]
    front_offset = scene.ego.rear_axle_to_front
    chw = cfg.corridor_half_width
    look_min, brake, tau = float(cfg.look_ahead), max(abs(mpc.u_min), 1e-6), float(mpc.tau)
    u_min, d0 = mpc.u_min, mpc.d0
    n_obj = len(tracks)
    vw = _view(tracks, chw, cfg.crossing_angle_deg, 0.5 * scene.ego.width) if n_obj else None
    centre_back = 0.5 * scene.ego.length  # the ego's centre lies this far behind its front bumper
    was_ahead = np.zeros((P, n_obj), dtype=bool)
    from_behind = np.zeros((P, n_obj), dtype=bool)
    passed = np.zeros((P, n_obj), dtype=bool)
    binding = [sl for sl in scene.stop_lines if sl.binds]
    lin17 = np.arange(17, dtype=float)
    x = np.tile(np.array([scene.ego_s[0], scene.ego_v[0], scene.ego_a[0]], dtype=float), (P, 1))
    u = np.zeros(P)
    inf = math.inf
    bound = _KeyframeBound(early_stop, grid, order) if early_stop is not None else None
    stopped_at: dict[int, int] = {}  # run -> the step at which it stopped
    for k, t in enumerate(grid.tolist()):
        check_stop()
        out[:, k] = x
        if bound is not None:
            over = bound.step(k, out)
            if over is not None:
                for p in np.flatnonzero(over).tolist():
                    runs[p].done = True
                    stopped_at[p] = k
                if len(stopped_at) == P:
                    break
        front = x[:, 0] + front_offset
        limit = np.full((P, n_max), inf)
        nearest = np.full(P, inf)  # smallest rear edge / stop line of the selected obstacles (m)
        if n_obj and vw.any_seen[k]:
            s_k, hp_k = vw.s[k], vw.half_par[k]
            rear = s_k - hp_k
            gt = rear[None, :] > front[:, None]
            ahead = vw.seen[k] & gt
            behind = vw.lane[k] & ~gt
            # as select_obstacle_tuples (vlmmpc.sim.obstacles): the same rules, per run
            from_behind |= behind & ~was_ahead & (s_k[None, :] < (front - centre_back)[:, None])
            passed |= from_behind & ahead
            unfollowed = from_behind & ~passed if cfg.follow_overtakers else from_behind
            reached = behind & ~unfollowed & ((s_k + hp_k)[None, :] > front[:, None]) & vw.body[k]
            cand = (ahead & vw.relevant[k] & ~unfollowed) | reached
            was_ahead |= ahead
            crossing_k = vw.crossing[k]
            cross = cand & crossing_k
            if cross.any():
                for i in np.flatnonzero(cross.any(axis=0)).tolist():
                    if vw.inside[k, i]:
                        continue  # in the corridor: an obstacle at its crossing point
                    rows = cross[:, i]
                    d, dd = tracks.d[i, k], tracks.ddot[i, k]
                    if cfg.crossing_yield and d * dd < 0:  # moving towards the path
                        v_r = x[rows, 1]
                        look = np.maximum(look_min, v_r / brake + tau + LOOK_AHEAD_MARGIN)
                        fut_t = lin17[None, :] * (look / 16.0)[:, None]  # = np.linspace(0, look, 17)
                        fut_t += 0.0
                        fut_t[:, -1] = look
                        fut = d + dd * fut_t
                        cand[rows, i] = np.any(np.abs(fut) - tracks.half_perp[i, k] < chw, axis=1)
                    else:
                        cand[rows, i] = False
            if cand.any():
                speed = np.where(crossing_k, 0.0, np.maximum(tracks.v[:, k], 0.0))
                pred = rear[:, None] + speed[:, None] * kdt[None, :]  # (n_obj, n_max)
                limit = np.where(cand[:, :, None], pred[None], inf).min(axis=1)
                nearest = np.where(cand, rear[None, :], inf).min(axis=1)
        for sl in binding:
            if sl.binding_at(t):
                ahead_sl = (sl.s > front) | (sl.overrun_s > front)  # as stop_line_holds
                if ahead_sl.any():
                    s_sl = float(sl.s)
                    limit[ahead_sl] = np.minimum(limit[ahead_sl], s_sl)
                    nearest[ahead_sl] = np.minimum(nearest[ahead_sl], s_sl)
        has_obs = nearest < inf
        limit[~has_obs] = 0.0  # the q of a run without an obstacle holds zeros there
        ho_list = has_obs.tolist()
        for hz in horizons:
            hz_ho = ho_list[hz.lo:hz.hi]
            hz.update(x, limit, not all(hz_ho), any(hz_ho))
            views = hz.views
            for j, r in enumerate(hz.runs):
                if r.done:
                    continue
                p = hz.lo + j
                ho = hz_ho[j]
                f, bl, bu = views[ho][j]
                z, flag = r.qp.run(r.parts[ho], r.keys[ho], f, bl, bu)
                if z is not None and flag > 0:
                    z = np.asarray(z, dtype=float)
                    if math.isfinite(z.sum()):  # every element finite (as DaqpMPC.solve checks)
                        r.plan, r.plan_age = z[r.ns:], 0
                        u0 = float(z[r.ns])
                        u[p] = 1e3 if u0 > 1e3 else -1e3 if u0 < -1e3 else u0
                        continue
                if z is not None:
                    r.qp.model = None  # as DaqpMPC.solve: the next solve starts from scratch
                # MPCBank.control's fallbacks
                r.plan_age += 1
                if r.plan is not None and r.plan_age < len(r.plan):
                    u[p] = float(r.plan[r.plan_age])
                    continue
                v = float(x[p, 1])
                stopping = v * v / (2 * abs(u_min)) + d0
                gap0 = float(nearest[p] - front[p]) if ho else math.nan
                u[p] = u_min if (math.isfinite(gap0) and gap0 < stopping + v * tau) else 0.0
        if k < n - 1:
            nxt = np.matmul(a_stack, x[:, :, None])[:, :, 0]  # per run the product a @ x
            nxt += b_vec[None, :] * u[:, None]
            stop = nxt[:, 1] < 0.0
            if stop.any():  # Plant.advance: it stops within this step and stays there
                for p in np.flatnonzero(stop).tolist():
                    xp, nx = x[p], nxt[p]
                    nx[0] = min(max(nx[0], xp[0]), xp[0] + max(xp[1], 0.0) * dt)
                    nx[1] = 0.0
                    nx[2] = max(nx[2], 0.0)
            x = nxt
    for p, k in stopped_at.items():
        out[p, k + 1:] = np.nan
    result = np.empty_like(out)
    result[order] = out
    if bound is not None:
        early_stop.bounds = np.empty(P)
        early_stop.bounds[order] = bound.bound
    return result

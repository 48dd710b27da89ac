"""The MPC of :mod:`vlmmpc.control.mpc` as a condensed QP solved directly by DAQP (``mpc.backend: daqp``).

Same problem, same optimum as the CasADi backends (SPEC §3; every variant: ``gap_cost``
two_sided / one_sided, soft ``min_time_headway``, ``soft_min_gap``, soft v/u bounds), written out
by hand instead of through CasADi:

* The states are eliminated (condensing): with the exact ZOH plant x_{k+1} = A x_k + B u_k,
  s = P_s x_0 + G_s u and v = P_v x_0 + G_v u for the predicted x_1…x_N.
* Variables z = [slacks, u]: the scalar slacks ε_v, ε_u [, ε_g] [, ε_h], then σ_0…σ_{N−1}
  (one_sided only), then u_0…u_{N−1}. The slacks come first because DAQP takes simple bounds
  (here slack ≥ 0) on the leading variables.
* Cost ½ zᵀHz + fᵀz = J (the CasADi cost, up to a constant). H and the constraint matrix depend on
  θ = (Q, R, Q_h, h_d) and on whether an obstacle is present; they are built once per
  (θ, has_obs) and cached (a small LRU). Everything that depends on the step — x_0, v_d and the
  obstacle prediction x⁻¹ — enters f and the bounds affinely: one matrix–vector product per step
  gives [f; b_lower; b_upper] from q = [x_0, v_d, x⁻¹, 1].
* One ``daqp.Model`` per horizon: a step only updates f and the bounds (the LDP factorisation of
  H is kept), and DAQP starts from the previous working set (warm start). A change of θ updates
  H and A as well.

DAQP is an exact dual active-set method, so the solution does not depend on the warm start (one
iteration per step on average in the closed loop); its primal tolerance is 1e-10. In the
closed-loop tests u₀ matches qpOASES to 1e-12 and IPOPT to 3e-7 (IPOPT at tol 1e-12: at its
default 1e-9 IPOPT is itself up to 5e-6 off the optimum where the soft minimum gap binds).
"""

from __future__ import annotations

import time
from collections import OrderedDict

import daqp
import numpy as np

from vlmmpc.control.mpc import SIGMA_MIN_WEIGHT, solver_weights
from vlmmpc.control.plant import discretize

#: DAQP exit flags (DAQP docs, "parameters")
EXITFLAGS = {1: "optimal", 2: "soft_optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
             -4: "iteration_limit", -5: "nonconvex", -6: "overdetermined_initial_active_set"}
_INF = 1e30  # DAQP's infinity
_CACHE_SIZE = 32
_SETTINGS = {"primal_tol": 1e-10, "dual_tol": 1e-12, "iter_limit": 1000}


def prediction_matrices(N: int, tau: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(P_s, P_v, G_s, G_v)``: s_{1..N} = P_s x_0 + G_s u, v_{1..N} = P_v x_0 + G_v u."""
    a, b = discretize(tau, dt)
    P = np.empty((N, 3, 3))
    G = np.zeros((N, 3, N))
    ak = np.eye(3)
    impulse = []  # A^j B, j = 0…N−1
    ab = b.copy()
    for k in range(N):
        ak = a @ ak
        P[k] = ak
        impulse.append(ab)
        ab = a @ ab
    for k in range(N):
        for j in range(k + 1):
            G[k, :, j] = impulse[k - j]
    return P[:, 0, :], P[:, 1, :], G[:, 0, :], G[:, 1, :]


class _Parts:
    """H, A and the affine maps of one (θ, has_obs): [f; b_l; b_u] = M q + c."""

    __slots__ = ("H", "A", "M", "c", "nf", "m")

    def __init__(self, H, A, M, c, nf, m):
        self.H, self.A, self.M, self.c, self.nf, self.m = H, A, M, c, nf, m


class WarmQP:
    """One ``daqp.Model`` reused across the solves of one closed-loop run: a solve with the same
    (θ, has_obs) ``key`` as the last one updates only f and the bounds (DAQP keeps the LDP
    factorisation of H and starts from the previous working set); another key updates H and A
    too. ``model`` None: the next solve sets up from scratch."""

    __slots__ = ("model", "key")

    def __init__(self) -> None:
        self.model: daqp.Model | None = None
        self.key: tuple | None = None

    def run(self, parts: _Parts, key: tuple, f: np.ndarray, bl: np.ndarray,
            bu: np.ndarray) -> tuple[np.ndarray | None, int]:
        """``(z, exitflag)`` of the QP ``parts`` with linear term ``f`` and bounds ``bl ≤ Az ≤ bu``
        (slack bounds first); ``(None, flag)`` when the setup itself failed."""
        model = self.model
        if model is None:
            model = daqp.Model()
            flag = model.setup(parts.H, f, parts.A, bu, bl)
            flag = flag[0] if isinstance(flag, tuple) else flag
            model.settings = _SETTINGS
            self.model, self.key = model, key
            if flag < 0:
                self.model = None
                return None, flag
        elif key != self.key:
            model.update(H=parts.H, A=parts.A, f=f, bupper=bu, blower=bl)
            self.key = key
        else:
            model.update(f=f, bupper=bu, blower=bl)
        z, _, exitflag, _ = model.solve()
        return z, exitflag


class DaqpMPC:
    """The parametric problem for one horizon ``N`` (interface of
    :class:`~vlmmpc.control.mpc.LongitudinalMPC`: :meth:`solve`, :meth:`reset`)."""

    def __init__(self, N: int, cfg):
        self.N, self.cfg = int(N), cfg
        n = self.N
        self._Ps, self._Pv, self._Gs, self._Gv = prediction_matrices(n, cfg.tau, cfg.dt)
        self.n_eps = cfg.n_eps
        self.one_sided = cfg.gap_cost == "one_sided"
        self.n_sigma = n if self.one_sided else 0
        self.n_slack = self.n_eps + self.n_sigma
        self.nz = self.n_slack + n
        self.nq = n + 5  # x0 (3), v_d, x⁻¹ (N), 1
        self._cache: OrderedDict[tuple, _Parts] = OrderedDict()
        self._rows: dict[tuple, tuple] = {}
        self._qp = WarmQP()
        self._q = np.zeros(self.nq)
        self._q[-1] = 1.0
        from vlmmpc.control.mpc import MPCResult  # (mpc imports this module lazily)

        self._result = MPCResult

    # -- problem data -------------------------------------------------------------------------

    def _parts(self, Q: float, R: float, Qh: float, hd: float, has_obs: bool) -> _Parts:
        key = (Q, R, Qh, hd, has_obs)
        parts = self._cache.get(key)
        if parts is not None:
            self._cache.move_to_end(key)
            return parts
        cfg, n = self.cfg, self.N
        Ps, Pv, Gs, Gv = self._Ps, self._Pv, self._Gs, self._Gv
        ns, nz, nq = self.n_slack, self.nz, self.nq
        ones = np.ones(n)
        iu = slice(ns, nz)  # u in z
        cx, cvd, cl, c1 = slice(0, 3), 3, slice(4, 4 + n), nq - 1  # columns of q
        # gap_k = x⁻¹_k − front − P_s x0 − G_s u;  Δx_k = gap_k − h_d v_k − d0 = c_e − G_e u
        Ge = Gs + hd * Gv
        Pe = Ps + hd * Pv

        H = np.zeros((nz, nz))
        F = np.zeros((nz, nq))  # f = F q
        Huu = 2 * Q * Gv.T @ Gv + 2 * R * np.eye(n)
        F[iu, cx] = 2 * Q * Gv.T @ Pv
        F[iu, cvd] = -2 * Q * Gv.T @ ones
        if has_obs and not self.one_sided:  # Q_h ‖c_e − G_e u‖², c_e = x⁻¹ − (front + d0) − P_e x0
            Huu += 2 * Qh * Ge.T @ Ge
            F[iu, cx] += 2 * Qh * Ge.T @ Pe
            F[iu, cl] = -2 * Qh * Ge.T
            F[iu, c1] = 2 * Qh * Ge.T @ (ones * (cfg.front_offset + cfg.d0))
        H[iu, iu] = Huu
        w = [cfg.rho, cfg.rho] + ([cfg.rho_gap] if cfg.soft_min_gap else []) \
            + ([cfg.rho_headway] if cfg.headway_on else [])
        H[np.arange(self.n_eps), np.arange(self.n_eps)] = 2 * np.asarray(w, dtype=float)
        if self.one_sided:
            idx = np.arange(self.n_eps, ns)
            H[idx, idx] = 2 * max(Qh, SIGMA_MIN_WEIGHT)  # as the CasADi backends

        A, Bl, Bu, c_bounds, m = self._constraints(hd, has_obs)
        M = np.vstack([F, Bl, Bu])
        c = np.concatenate([np.zeros(nz), c_bounds])
        parts = _Parts(np.ascontiguousarray(H), A, np.ascontiguousarray(M), c, nz, m)
        self._cache[key] = parts
        if len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return parts

    def _constraints(self, hd: float, has_obs: bool) -> tuple:
        """``(A, B_l, B_u, c_bounds, m)``: the general rows A z ∈ [b_l, b_u] with b = B q + c
        (finite constants in B's column of 1, infinite ones in c_bounds). They do not depend on
        θ — except the one-sided gap rows, on h_d —, so they are built once per (h_d if
        one-sided, has_obs) and shared by every θ."""
        ckey = (hd if self.one_sided else None, has_obs)
        hit = self._rows.get(ckey)
        if hit is not None:
            return hit
        cfg, n = self.cfg, self.N
        Ps, Pv, Gs, Gv = self._Ps, self._Pv, self._Gs, self._Gv
        ns, nz, nq = self.n_slack, self.nz, self.nq
        iu = slice(ns, nz)  # u in z
        cx, cl, c1 = slice(0, 3), slice(4, 4 + n), nq - 1  # columns of q
        # general rows: A z ∈ [b_l, b_u], b = Bq q + bc (infinite sides in bc only)
        rows_A, rows_l, rows_u, lc, uc = [], [], [], [], []

        def add(a_u, a_slack, lq=None, lconst=-_INF, uq=None, uconst=_INF):
            """n rows: a_u on u, ``a_slack`` = (column or slice of z, coefficient)."""
            a = np.zeros((n, nz))
            a[:, iu] = a_u
            a[:, a_slack[0]] = a_slack[1]
            rows_A.append(a)
            rows_l.append(np.zeros((n, nq)) if lq is None else lq)
            rows_u.append(np.zeros((n, nq)) if uq is None else uq)
            lc.append(np.broadcast_to(lconst, (n,)).astype(float))
            uc.append(np.broadcast_to(uconst, (n,)).astype(float))

        def qmap(x0=None, lim=0.0, const=0.0):
            m = np.zeros((n, nq))
            if x0 is not None:
                m[:, cx] = x0
            m[:, cl] = lim * np.eye(n)
            m[:, c1] = const
            return m

        eye = np.eye(n)
        # u_k + ε_u ≥ u_min;  u_k − ε_u ≤ u_max
        add(eye, (1, 1.0), lconst=cfg.u_min)
        add(eye, (1, -1.0), uconst=cfg.u_max)
        # v_k + ε_v ≥ v_min;  v_k − ε_v ≤ v_max   (v_k = P_v x0 + G_v u)
        add(Gv, (0, 1.0), lq=qmap(x0=-Pv), lconst=cfg.v_min)
        add(Gv, (0, -1.0), uq=qmap(x0=-Pv), uconst=cfg.v_max)
        k = 2
        if cfg.soft_min_gap:  # gap_k + ε_g ≥ d_min
            if has_obs:
                add(-Gs, (k, 1.0), lq=qmap(x0=Ps, lim=-1.0), lconst=cfg.d_min + cfg.front_offset)
            else:
                add(-Gs, (k, 1.0))
            k += 1
        if cfg.headway_on:  # gap_k − T v_k + ε_h ≥ 0
            T = float(cfg.min_time_headway)
            if has_obs:
                add(-(Gs + T * Gv), (k, 1.0), lq=qmap(x0=Ps + T * Pv, lim=-1.0), lconst=cfg.front_offset)
            else:
                add(-(Gs + T * Gv), (k, 1.0))
        if self.one_sided:  # Δx_k + σ_k ≥ 0  ⇔  −G_e u + σ_k ≥ −c_e
            Ge = Gs + hd * Gv
            Pe = Ps + hd * Pv
            sig = slice(self.n_eps, ns)
            if has_obs:
                add(-Ge, (sig, eye), lq=qmap(x0=Pe, lim=-1.0), lconst=cfg.front_offset + cfg.d0)
            else:
                add(-Ge, (sig, eye))
        A = np.vstack(rows_A)
        mA = A.shape[0]
        # simple bounds: slacks ≥ 0
        Bl = np.vstack([np.zeros((ns, nq))] + rows_l)
        Bu = np.vstack([np.zeros((ns, nq))] + rows_u)
        bl_c = np.concatenate([np.zeros(ns)] + lc)
        bu_c = np.concatenate([np.full(ns, _INF)] + uc)
        # the finite constants go into the q-column of 1; the infinite ones stay in c
        finite_l, finite_u = np.abs(bl_c) < _INF, np.abs(bu_c) < _INF
        Bl[finite_l, c1] += bl_c[finite_l]
        Bu[finite_u, c1] += bu_c[finite_u]
        m = ns + mA
        hit = (np.ascontiguousarray(A), Bl, Bu,
               np.concatenate([np.where(finite_l, 0.0, bl_c), np.where(finite_u, 0.0, bu_c)]), m)
        if len(self._rows) >= _CACHE_SIZE:
            self._rows.pop(next(iter(self._rows)))
        self._rows[ckey] = hit
        return hit

    # -- solving ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the warm start (new scene)."""
        self._qp = WarmQP()

    def solve(self, x0: np.ndarray, theta, limit: np.ndarray | None):
        MPCResult = self._result
        t0 = time.perf_counter()
        n = self.N
        has_obs = limit is not None
        key = (*solver_weights(theta), theta.h_d, has_obs)
        parts = self._parts(*key)
        q = self._q
        q[0:3] = x0
        q[3] = theta.v_d
        q[4:4 + n] = limit[:n] if has_obs else 0.0
        vec = parts.M @ q
        vec += parts.c
        nz, m = parts.nf, parts.m
        f = vec[:nz]
        bl = vec[nz:nz + m]
        bu = vec[nz + m:]
        z, exitflag = self._qp.run(parts, key, f, bl, bu)
        if z is None:
            return MPCResult(u0=np.nan, plan=np.zeros(0), status=f"daqp setup failed ({exitflag})",
                             success=False, solve_time=time.perf_counter() - t0)
        success = exitflag > 0
        status = EXITFLAGS.get(exitflag, f"exitflag {exitflag}")
        z = np.asarray(z, dtype=float)
        if not success or not np.isfinite(z).all():
            self._qp.model = None  # start the next solve from scratch
            return MPCResult(u0=np.nan, plan=np.zeros(0), status=status, success=False,
                             solve_time=time.perf_counter() - t0)
        ns = self.n_slack
        return MPCResult(u0=float(z[ns]), plan=z[ns:].copy(), status=status, success=True,
                         solve_time=time.perf_counter() - t0, slack=float(z[:self.n_eps].max()))

"""Longitudinal MPC (paper eq. 14–18, SPEC §3), built once per horizon with CasADi.

Decision variables: the inputs u_0…u_{N−1} (m/s²) and non-negative slacks. The states x_1…x_N
follow the exact ZOH plant (:mod:`vlmmpc.control.plant`) from the measured x_0, so the problem
is a convex QP in the inputs. Cost (state terms on the predicted states x_1…x_N; the term of
the fixed x_0 is a constant and omitted):

    J = Σ Q (v_k − v_d)² + Σ R u_k² + has_obs · Σ Q_h (Δx_k)² + ρ (ε_v² + ε_u²) [+ ρ_g ε_g²] [+ ρ_h ε_h²]
    Δx_k = x⁻¹_k − front_k − (h_d v_k + d₀)

``x⁻¹_k`` is the predicted obstacle position (eq. 14: the minimum of the constant-speed
predicted rear bumpers of the obstacles and the binding stop line), passed in as a parameter
vector together with x_0 and θ; without an obstacle the Q_h term is switched off (eq. 16).
Soft bounds: v_min − ε_v ≤ v_k ≤ v_max + ε_v, u_min − ε_u ≤ u_k ≤ u_max + ε_u. The optional
soft minimum gap ``gap_k + ε_g ≥ d_min`` is off by default; its weight must stay below ρ.

Gap cost (``gap_cost``, SPEC §3): ``two_sided`` is eq. 15 as written (the default): it also
penalises a gap *larger* than h_d·v + d₀, so a far or stationary obstacle pulls the ego above
v_d. ``one_sided`` penalises only a gap shorter than that: slacks σ_k ≥ 0 with
``has_obs · Δx_k + σ_k ≥ 0`` and cost Σ Q_h σ_k² in place of Σ Q_h (Δx_k)² (still a QP; without
an obstacle the constraint is void and σ = 0; the weight is at least ``SIGMA_MIN_WEIGHT``, so
σ is unique at Q_h = 0). The optional soft minimum time headway
(``min_time_headway`` T, the authors' code had a hard 1 s) adds
``has_obs · (gap_k − T v_k) + ε_h ≥ 0`` with weight ρ_h (``rho_headway``) below ρ.

Backends: ``ipopt`` (CasADi ``nlpsol``, the reference), ``qpoases`` and ``osqp`` (CasADi
``qpsol``; OSQP with tight 1e-9 tolerances — polishing is off: it prints to stdout on every
solve, and the test agreement with IPOPT holds without it; a solve that reaches OSQP's iteration
limit, or ends "solved inaccurate", is solved again by qpOASES, the status says so), and ``daqp`` (the same QP condensed
by hand and solved by DAQP, :mod:`vlmmpc.control.daqp_backend`). Each call warm-starts from the
shifted previous solution.

A solve the user interrupted (Ctrl-C caught inside IPOPT or OSQP) is not a solver failure: it
raises :class:`KeyboardInterrupt` so the run stops (:data:`INTERRUPTED_STATUSES`).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from vlmmpc.control.plant import discretize
from vlmmpc.interrupts import check_stop, solver_interrupted
from vlmmpc.types import DrivingParams

Backend = Literal["ipopt", "qpoases", "osqp", "daqp"]
BACKENDS = ("ipopt", "qpoases", "osqp", "daqp")
GapCost = Literal["two_sided", "one_sided"]
N_PARAMS_FIXED = 9  # s0, v0, a0, Q, R, Q_h, v_d, h_d, has_obs

#: solver statuses that mean "the user interrupted" (IPOPT: CasADi's KeyboardInterruptException
#: surfaces as NonIpopt_Exception_Thrown — our callbacks are plain SX arithmetic and throw nothing
#: else; Ipopt's own SIGINT handling gives User_Requested_Stop; OSQP: "interrupted"). Never a result.
INTERRUPTED_STATUSES = frozenset({"User_Requested_Stop", "NonIpopt_Exception_Thrown", "interrupted",
                                  "KeyboardInterrupt", "KeyboardInterruptException", "OSQP_SIGINT"})
#: the least weight of the one-sided gap cost's slacks σ_k: at Q_h = 0 (a valid θ, SPEC §4) they
#: would have no curvature and no upper bound, and IPOPT failed on such problems
#: (Restoration_Failed); with this floor σ is unique and u is the same (≤ 3e-7 m/s²)
SIGMA_MIN_WEIGHT = 1e-8

#: OSQP's status at its iteration limit: the ``osqp`` backend then re-solves the QP with qpOASES
OSQP_MAX_ITER = "maximum iterations reached"
#: OSQP statuses re-solved by qpOASES: the iteration limit, and "solved inaccurate" (OSQP's
#: tolerances not met, which CasADi reports as no success: a warm-started one-sided/headway QP with
#: Q_h = 0 at sim.dt 0.2 fell back to the shifted plan 12 times in a scene, Δv 0.18 m/s from the
#: other backends, although its u₀ was within 1e-10 of theirs)
OSQP_RESCUED = frozenset({OSQP_MAX_ITER, "solved inaccurate"})

#: error texts of a CasADi call that mean the same (OSQP returns non-zero from osqp_solve only when
#: interrupted once set up; CasADi's own check raises KeyboardInterruptException).
_INTERRUPTED_ERRORS = ("KeyboardInterrupt", "Problem in osqp_solve", "User_Requested_Stop")


#: the largest cost weight the slack weights are set against: R and Q_h are at most 10 (SPEC §4)
#: while Q has no upper bound; see :func:`solver_weights`
WEIGHT_REF = 10.0


def solver_weights(theta) -> tuple[float, float, float]:
    """``(Q, R, Q_h)`` as the solvers take them: divided by ``max(1, Q / WEIGHT_REF)``. Scaling the
    whole cost does not move its minimum, so this is θ's own cost with the slack weights (ρ,
    ρ_gap, ρ_headway) multiplied by that factor: they stay ≥ ρ / WEIGHT_REF times every tracking
    weight. With ρ fixed, a valid Q of 10⁶ made the input-bound slack cheap against the speed
    term and the MPC commanded −39 m/s² (2·10⁸: −434 / +308 m/s²; audit of 2026-12-25). Every θ
    with Q ≤ 10 — the paper's Q = 1 — is solved exactly as before."""
    k = max(1.0, float(theta.Q) / WEIGHT_REF)
    return (float(theta.Q), float(theta.R), float(theta.Q_h)) if k == 1.0 else \
        (float(theta.Q) / k, float(theta.R) / k, float(theta.Q_h) / k)


def is_interrupted_status(status: str) -> bool:
    """True for a solver status that means the solve was interrupted (Ctrl-C), not that it failed."""
    return status in INTERRUPTED_STATUSES or "interrupt" in status.lower()


@dataclass(frozen=True)
class MPCConfig:
    """Lower-layer constants (SI). ``front_offset``: rear axle (pose) to front bumper, m."""

    backend: Backend = "ipopt"
    dt: float = 0.1
    tau: float = 0.5
    d0: float = 2.0
    v_min: float = 0.0
    v_max: float = 20.0
    u_min: float = -3.5
    u_max: float = 3.0
    rho: float = 1e4
    front_offset: float = 3.8
    soft_min_gap: bool = False
    d_min: float = 1.0
    rho_gap: float = 1e3
    gap_cost: GapCost = "two_sided"
    min_time_headway: float | None = None
    rho_headway: float = 1e3
    osqp_eps: float = 1e-9
    ipopt_tol: float = 1e-9

    def __post_init__(self) -> None:
        if self.soft_min_gap and self.rho_gap >= self.rho:
            raise ValueError("mpc.rho_gap must be below mpc.rho: otherwise the solver trades "
                             "input-bound violations for gap violations (up to −10 m/s²)")
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown MPC backend {self.backend!r}: use {', '.join(BACKENDS)}")
        if not 0.0 <= self.v_min < self.v_max:
            # the plant never reverses (SPEC §2: v ≥ 0): a negative bound plans speeds it cannot
            # drive; one at or above v_max leaves no speed inside the bounds
            raise ValueError(f"mpc.v_min must be in [0, mpc.v_max) = [0, {self.v_max:g}) m/s, got {self.v_min:g}")
        if self.gap_cost not in ("two_sided", "one_sided"):
            raise ValueError(f"unknown mpc.gap_cost {self.gap_cost!r}: use two_sided (eq. 15 as written) "
                             f"or one_sided (penalise only a gap shorter than h_d·v + d0)")
        t = self.min_time_headway
        if t is not None and not (np.isfinite(t) and t >= 0):
            raise ValueError(f"mpc.min_time_headway must be a time in seconds ≥ 0 (0 or null = off), got {t!r}")
        if self.headway_on and not (0 < self.rho_headway < self.rho):
            raise ValueError(f"mpc.rho_headway ({self.rho_headway:g}) must be positive and below mpc.rho "
                             f"({self.rho:g}): otherwise the solver trades input-bound violations for "
                             f"headway violations")

    @property
    def headway_on(self) -> bool:
        """Whether the soft minimum time headway constraint is in the problem."""
        return bool(self.min_time_headway)

    @property
    def n_eps(self) -> int:
        """Scalar slacks: ε_v, ε_u [, ε_g] [, ε_h]."""
        return 2 + int(self.soft_min_gap) + int(self.headway_on)


@dataclass
class MPCResult:
    """One solve: ``u0`` to apply (m/s²), the plan (N,), status text, success and solve time
    (s, including parameter packing and warm start)."""

    u0: float
    plan: np.ndarray
    status: str
    success: bool
    solve_time: float
    slack: float = 0.0


#: serialises what is not thread-safe (``vlmmpc run`` runs scenes in threads for a server
#: upper layer): building a CasADi solver (concurrent builds abort with a double free) and
#: the process-wide stdout redirection of :func:`_quiet_stdout`. Solves of distinct solver
#: objects run concurrently and give the same numbers as serial ones.
_CASADI_LOCK = threading.RLock()


@contextlib.contextmanager
def _quiet_stdout():
    """qpOASES prints a banner from C++ on first use; keep it off the user's terminal. Holds
    ``_CASADI_LOCK`` (re-entrant) while the process's file descriptor 1 is redirected."""
    with _CASADI_LOCK:
        try:
            fd = os.dup(1)
        except OSError:  # no real stdout (e.g. captured): nothing to silence
            yield
            return
        import ctypes

        libc = ctypes.CDLL(None)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 1)
                yield
                libc.fflush(None)  # flush C stdio while it still points at /dev/null
        finally:
            os.dup2(fd, 1)
            os.close(fd)


class LongitudinalMPC:
    """The parametric problem for one horizon ``N``; call :meth:`solve` every control step."""

    def __init__(self, N: int, cfg: MPCConfig):
        self._direct = None
        if cfg.backend == "daqp":  # no CasADi: the condensed QP, built by hand
            from vlmmpc.control.daqp_backend import DaqpMPC

            self.N, self.cfg = int(N), cfg
            self._direct = DaqpMPC(int(N), cfg)
            return
        with _CASADI_LOCK:  # building CasADi solvers from several threads at once crashes
            self._build(N, cfg)

    def _build(self, N: int, cfg: MPCConfig) -> None:
        self.N, self.cfg = int(N), cfg
        a_d, b_d = discretize(cfg.tau, cfg.dt)
        n = self.N
        n_eps = cfg.n_eps
        one_sided = cfg.gap_cost == "one_sided"
        n_sigma = n if one_sided else 0
        n_slack = n_eps + n_sigma
        i_g = 2 if cfg.soft_min_gap else None
        i_h = n_eps - 1 if cfg.headway_on else None
        u = ca.SX.sym("u", n)
        eps = ca.SX.sym("eps", n_eps)
        sigma = ca.SX.sym("sigma", n_sigma)
        p = ca.SX.sym("p", N_PARAMS_FIXED + n)
        s0, v0, a0, Q, R, Qh, vd, hd, has_obs = (p[i] for i in range(N_PARAMS_FIXED))
        limit = p[N_PARAMS_FIXED:]
        A = ca.DM(a_d)
        B = ca.DM(b_d)
        x = ca.vertcat(s0, v0, a0)
        J = 0
        g, lbg, ubg = [], [], []
        for k in range(n):
            J += R * u[k] ** 2
            g += [u[k] + eps[1], u[k] - eps[1]]
            lbg += [cfg.u_min, -ca.inf]
            ubg += [ca.inf, cfg.u_max]
            x = ca.mtimes(A, x) + B * u[k]
            sk, vk = x[0], x[1]
            gap = limit[k] - (sk + cfg.front_offset)
            dx = gap - (hd * vk + cfg.d0)
            J += Q * (vk - vd) ** 2
            if one_sided:  # only a gap shorter than h_d·v + d0 costs: has_obs·Δx_k + σ_k ≥ 0
                J += ca.fmax(Qh, SIGMA_MIN_WEIGHT) * sigma[k] ** 2
                g += [has_obs * dx + sigma[k]]
                lbg += [0.0]
                ubg += [ca.inf]
            else:
                J += has_obs * Qh * dx ** 2
            g += [vk + eps[0], vk - eps[0]]
            lbg += [cfg.v_min, -ca.inf]
            ubg += [ca.inf, cfg.v_max]
            if cfg.soft_min_gap:
                g += [has_obs * gap + (1 - has_obs) * 1e3 + eps[i_g]]
                lbg += [cfg.d_min]
                ubg += [ca.inf]
            if cfg.headway_on:
                g += [has_obs * (gap - cfg.min_time_headway * vk) + eps[i_h]]
                lbg += [0.0]
                ubg += [ca.inf]
        J += cfg.rho * (eps[0] ** 2 + eps[1] ** 2)
        if cfg.soft_min_gap:
            J += cfg.rho_gap * eps[i_g] ** 2
        if cfg.headway_on:
            J += cfg.rho_headway * eps[i_h] ** 2
        z = ca.vertcat(u, eps, sigma)
        prob = {"x": z, "p": p, "f": J, "g": ca.vertcat(*g)}
        self._lbg = np.array(lbg, dtype=float)
        self._ubg = np.array(ubg, dtype=float)
        self._lbx = np.r_[np.full(n, -np.inf), np.zeros(n_slack)]
        self._ubx = np.full(n + n_slack, np.inf)
        self._nz = n + n_slack
        self._n_eps = n_eps
        if cfg.backend == "ipopt":
            opts = {"print_time": False, "error_on_fail": False,
                    "ipopt": {"print_level": 0, "sb": "yes", "tol": cfg.ipopt_tol,
                              "hessian_constant": "yes", "jac_c_constant": "yes",
                              "jac_d_constant": "yes", "warm_start_init_point": "yes",
                              "mu_strategy": "adaptive", "max_iter": 200}}
            self._solver = ca.nlpsol(f"mpc_ipopt_N{n}", "ipopt", prob, opts)
        elif cfg.backend == "qpoases":
            opts = {"printLevel": "none", "error_on_fail": False, "sparse": False}
            with _quiet_stdout():
                self._solver = ca.qpsol(f"mpc_qpoases_N{n}", "qpoases", prob, opts)
        else:
            opts = {"error_on_fail": False, "warm_start_primal": True,
                    "osqp": {"verbose": False, "eps_abs": cfg.osqp_eps, "eps_rel": cfg.osqp_eps,
                             "eps_prim_inf": 1e-9, "eps_dual_inf": 1e-9, "max_iter": 100_000,
                             "polish": False, "adaptive_rho": True}}
            self._solver = ca.qpsol(f"mpc_osqp_N{n}", "osqp", prob, opts)
            self._prob = prob  # for the exact re-solve after OSQP's iteration limit
        self._rescue = None
        self._z_prev: np.ndarray | None = None
        self._lam_g_prev: np.ndarray | None = None
        self._warmed = False

    def reset(self) -> None:
        """Forget the warm start (new scene)."""
        if self._direct is not None:
            self._direct.reset()
            return
        self._z_prev = None
        self._lam_g_prev = None

    def solve(self, x0: np.ndarray, theta: DrivingParams, limit: np.ndarray | None) -> MPCResult:
        """``x0`` = [s, v, a]; ``limit`` (N,): predicted obstacle position x⁻¹_k (m, along the
        path) for the predicted states x_1…x_N, or None when there is no obstacle.
        Raises :class:`KeyboardInterrupt` when the solver reports that it was interrupted."""
        if self._direct is not None:
            return self._direct.solve(x0, theta, limit)
        t0 = time.perf_counter()
        n = self.N
        p = np.empty(N_PARAMS_FIXED + n)
        p[0:3] = x0
        p[3:8] = (*solver_weights(theta), theta.v_d, theta.h_d)
        if limit is None:
            p[8] = 0.0
            p[N_PARAMS_FIXED:] = 0.0
        else:
            p[8] = 1.0
            p[N_PARAMS_FIXED:] = limit[:n]
        args = {"p": p, "lbg": self._lbg, "ubg": self._ubg, "lbx": self._lbx, "ubx": self._ubx}
        if self._z_prev is not None:
            z0 = self._z_prev.copy()
            z0[: n - 1] = self._z_prev[1:n]
            args["x0"] = z0
            if self.cfg.backend == "ipopt" and self._lam_g_prev is not None:
                args["lam_g0"] = self._lam_g_prev
        try:
            if not self._warmed:
                with _quiet_stdout():
                    sol = self._solver(**args)
                self._warmed = True
            else:
                sol = self._solver(**args)
        except RuntimeError as exc:
            if any(m in str(exc) for m in _INTERRUPTED_ERRORS):
                raise solver_interrupted(f"MPC solve interrupted ({self.cfg.backend})") from None
            raise
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        if is_interrupted_status(status):  # Ctrl-C caught inside the solver: stop, never a result
            raise solver_interrupted(f"MPC solve interrupted ({self.cfg.backend}: {status})")
        check_stop()  # a signal whose exception the solver swallowed
        z = np.asarray(sol["x"], dtype=float).ravel()
        success = bool(stats.get("success", False)) and np.all(np.isfinite(z))
        if not success and self.cfg.backend == "osqp" and status in OSQP_RESCUED:
            sol, status, success = self._rescued(args, status)
            z = np.asarray(sol["x"], dtype=float).ravel()
        if success:
            self._z_prev = z
            self._lam_g_prev = np.asarray(sol["lam_g"], dtype=float).ravel()
        return MPCResult(u0=float(z[0]), plan=z[:n].copy(), status=status, success=success,
                         solve_time=time.perf_counter() - t0,
                         slack=float(np.max(z[n:n + self._n_eps])) if success else np.nan)

    def _rescued(self, args: dict, status: str):
        """OSQP stopped at its iteration limit (first-order, 1e-9 tolerances: some valid θ with a
        small R and the soft headway never converge, audit of 2026-12-21) or "solved inaccurate"
        (:data:`OSQP_RESCUED`): the same QP solved
        exactly by qpOASES from the same warm start, its status recorded after OSQP's."""
        if self._rescue is None:
            with _CASADI_LOCK, _quiet_stdout():
                self._rescue = ca.qpsol(f"mpc_osqp_rescue_N{self.N}", "qpoases", self._prob,
                                        {"printLevel": "none", "error_on_fail": False, "sparse": False})
        args = {k: v for k, v in args.items() if k != "lam_g0"}
        with _quiet_stdout():  # qpOASES prints its banner on a first solve
            sol = self._rescue(**args)
        stats = self._rescue.stats()
        z = np.asarray(sol["x"], dtype=float).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(z)))
        return sol, f"{status}; re-solved by qpoases: {stats.get('return_status', 'unknown')}", ok


@dataclass
class ControlOutput:
    """What the lower layer applies at one step, with its provenance."""

    u: float
    status: str
    success: bool
    fallback: str  # "" | "shifted_plan" | "max_brake" | "coast"
    solve_time: float


@dataclass
class MPCBank:
    """One :class:`LongitudinalMPC` per horizon, built on first use and cached; applies the
    failure fallbacks (SPEC §3) and counts them."""

    cfg: MPCConfig = field(default_factory=MPCConfig)
    failures: int = 0

    def __post_init__(self) -> None:
        self._mpcs: dict[int, LongitudinalMPC] = {}
        self._plan: np.ndarray | None = None
        self._plan_age = 0
        self._checked: DrivingParams | None = None  # the θ last validated (θ is frozen)

    def get(self, N: int) -> LongitudinalMPC:
        m = self._mpcs.get(N)
        if m is None:
            m = self._mpcs[N] = LongitudinalMPC(N, self.cfg)
        return m

    def reset(self) -> None:
        for m in self._mpcs.values():
            m.reset()
        self._plan, self._plan_age, self.failures = None, 0, 0

    def control(self, x0: np.ndarray, theta: DrivingParams, limit: np.ndarray | None,
                gap0: float = np.nan) -> ControlOutput:
        """Solve and return the input to apply. ``theta`` is validated first (an invalid θ
        raises :class:`~vlmmpc.types.InvalidParamsError`); ``gap0``: current bumper gap to the
        obstacle (m) for the braking fallback."""
        if theta is not self._checked:  # θ changes only when an answer arrives: validate it once
            theta.validated(self.cfg.v_max)
            self._checked = theta
        try:
            res = self.get(theta.N).solve(x0, theta, limit)
        except RuntimeError as exc:  # CasADi evaluation error: treat as a failed solve
            res = MPCResult(u0=np.nan, plan=np.zeros(0), status=f"error: {exc}", success=False,
                            solve_time=0.0)
        if res.success:
            self._plan, self._plan_age = res.plan, 0
            u = float(res.u0)  # clipped to ±1e3 (as np.clip: NaN stays NaN)
            u = 1e3 if u > 1e3 else -1e3 if u < -1e3 else u
            return ControlOutput(u=u, status=res.status, success=True, fallback="", solve_time=res.solve_time)
        self.failures += 1
        self._plan_age += 1
        if self._plan is not None and self._plan_age < len(self._plan):
            return ControlOutput(u=float(self._plan[self._plan_age]), status=res.status, success=False,
                                 fallback="shifted_plan", solve_time=res.solve_time)
        v = float(x0[1])
        stopping = v * v / (2 * abs(self.cfg.u_min)) + self.cfg.d0
        if np.isfinite(gap0) and gap0 < stopping + v * self.cfg.tau:
            return ControlOutput(u=self.cfg.u_min, status=res.status, success=False,
                                 fallback="max_brake", solve_time=res.solve_time)
        return ControlOutput(u=0.0, status=res.status, success=False, fallback="coast",
                             solve_time=res.solve_time)

"""The closed loop (SPEC §2, §4): a 10 Hz MPC with an asynchronous slow upper layer.

Time is simulated, so runs are deterministic: the upper layer is *called* at 0, Δt^u, 2Δt^u…
on the simulated state, and its answer *takes effect* after its latency (``measured``: the
latency the policy reports — a cached answer replays its recorded latency; ``fixed``: a
constant; ``none``: at once). While an answer is pending the next call is skipped (the upper
layer is busy); until the first answer arrives the MPC uses the reference-memory θ̄.

At every step the obstacles are re-selected against the simulated ego
(:mod:`vlmmpc.sim.obstacles`), contacts are tested on oriented boxes and classified at fault or
not (:mod:`vlmmpc.sim.contacts`); after the run, overruns of binding stop lines and of crossing
points are found by the sign change of the front bumper's position relative to them
(:func:`vlmmpc.metrics.line_crossings`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal, Protocol

import numpy as np
import pandas as pd

from vlmmpc.control.mpc import ControlOutput, MPCBank, MPCConfig
from vlmmpc.control.plant import Plant
from vlmmpc.metrics import line_crossings
from vlmmpc.sim.agents import IDMAgents, IDMParams
from vlmmpc.sim.contacts import ContactMonitor
from vlmmpc.sim.obstacles import (LOOK_AHEAD_MARGIN, ObstacleView, SceneTracks, SelectionMemory, prediction_limit_tuples,
                                  overtakers_ahead, select_obstacle_tuples, select_obstacles, yield_look_ahead)
from vlmmpc.types import DrivingParams, Scene


@dataclass(frozen=True)
class SimConfig:
    """Closed-loop settings. Times in s, distances in m, angles in degrees. ``look_ahead`` is
    the *minimum* crossing-traffic look-ahead: the one used is never shorter than the ego's
    stopping time (:func:`~vlmmpc.sim.obstacles.yield_look_ahead`). ``stop_on_collision`` ends
    the run at the first at-fault contact. ``agents``: ``replay`` (other road users from the
    log) or ``idm`` (the vehicles in the ego's lane react, :mod:`vlmmpc.sim.agents`).
    ``follow_overtakers``: an object that came from behind (a replayed follower that overtakes or
    drives through the ego) is followed once it has been wholly ahead of the front bumper; off by
    default, as SPEC §2 says it is never taken for the leader — then the MPC may run into such a
    car as it slows ahead (an at-fault ``active_front`` contact, counted)."""

    dt: float = 0.1
    upper_dt: float = 5.0
    latency: Literal["measured", "fixed", "none"] = "measured"
    fixed_latency: float = 1.0
    corridor_half_width: float = 1.5
    crossing_yield: bool = True
    crossing_angle_deg: float = 45.0
    look_ahead: float = 2.0
    stop_on_collision: bool = False
    agents: Literal["replay", "idm"] = "replay"
    idm: IDMParams = field(default_factory=IDMParams)
    follow_overtakers: bool = False


@dataclass
class UpperLayerContext:
    """What the upper layer sees at a call: the simulated state and the scene."""

    t: float
    scene: Scene
    history: dict[str, np.ndarray]  # t, s, v, a of the simulated ego so far (control rate)
    lead: "ObstacleView | None"
    stop_line_gap: float  # m to the nearest binding stop line ahead (nan when none)
    theta_prev: DrivingParams
    memory_theta: DrivingParams
    call_index: int
    image: str | None


@dataclass
class UpperLayerAnswer:
    """``theta`` None keeps the parameters in force. ``latency``: measured seconds.
    ``log``: one row of calls.csv (prompt hash, raw text, validity...)."""

    theta: DrivingParams | None
    latency: float = 0.0
    log: dict = field(default_factory=dict)
    plan: tuple[np.ndarray, np.ndarray] | None = None  # LLM-to-Action: (scene times s, path s m)
    #: the memory θ̄ the policy's prompt used (its M(E₀)): in force at once while no answer has
    #: taken effect — with ``memory_key: perceived`` the perceived cell's, not the scene tags'
    memory_theta: DrivingParams | None = None


class UpperLayerPolicy(Protocol):
    """A slow decision maker. ``update_interval``: seconds between calls, ``None`` = one call
    at t = 0, ``0`` = never called (fixed parameters)."""

    name: str
    update_interval: float | None

    def __call__(self, ctx: UpperLayerContext) -> UpperLayerAnswer: ...


@dataclass
class FixedParamsPolicy:
    """No upper layer: the reference-memory θ̄ of the scene's cell for the whole scene."""

    name: str = "fixed"
    update_interval: float | None = 0

    def __call__(self, ctx: UpperLayerContext) -> UpperLayerAnswer:  # pragma: no cover - never called
        return UpperLayerAnswer(theta=None)


@dataclass
class SimResult:
    """A closed-loop run: the trajectory table at control rate plus event lists.

    ``contacts``: every contact event (dicts of :class:`~vlmmpc.sim.contacts.Contact`: object,
    kind, category, t, t_end, speed, object_speed, cls, at_fault); ``collisions``: the at-fault
    ones (the ego's collisions). ``overruns``: ``{"kind": "stop_line" | "crossing", "object",
    "t", "speed"}`` — a binding stop line or the crossing point of a road user still crossing,
    passed by the front bumper."""

    trajectory: pd.DataFrame
    collisions: list[dict]
    solver_failures: int
    calls: list[dict]
    leader_segments: list[tuple[np.ndarray, np.ndarray]]
    wall_time: float
    contacts: list[dict] = field(default_factory=list)
    overruns: list[dict] = field(default_factory=list)
    agents: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def __repr__(self) -> str:  # the trajectory table would flood a notebook
        tr = self.trajectory
        span = f"{float(tr['t'].iloc[-1]):.1f} s" if len(tr) else "empty"
        return (f"SimResult({len(tr)} steps, {span}, {len(self.collisions)} collision(s), {len(self.contacts)} "
                f"contact(s), {len(self.overruns)} overrun(s), {len(self.calls)} upper-layer call(s), "
                f"{self.solver_failures} solver failure(s))")


def _leader_segments(t: np.ndarray, ids: list[str], kinds: list[str], rears: np.ndarray,
                     scene: Scene | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Contiguous stretches with the same followed *road user* (a vehicle, or a pedestrian walking
    along the lane; not a crossing point or a stop line) → (t, rear_s) for PET. With ``scene``
    (replayed traffic), the leader's own keyframes inside a stretch are added to the grid samples:
    its track is linear between keyframes, and the grid's samples alone cut its corners where it
    speeds up or slows down between two steps (PET moved with ``sim.dt``: 10 ms from 0.1 to 0.2 s,
    audit of 2026-12-25)."""
    segs, start = [], None
    users = ("vehicle", "pedestrian")
    by_id = {o.instance_token: o for o in scene.obstacles} if scene is not None else {}
    for k in range(len(t) + 1):
        cur = ids[k] if k < len(t) and kinds[k] in users else None
        prev = ids[k - 1] if k > 0 and kinds[k - 1] in users else None
        if cur != prev:
            if prev is not None and start is not None and k - start >= 2:
                seg = (t[start:k].copy(), rears[start:k].copy())
                segs.append(_with_keyframes(by_id[prev], *seg) if prev in by_id else seg)
            start = k if cur is not None else None
    return segs


def _with_keyframes(o, ts: np.ndarray, rs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(ts, rs)`` with obstacle ``o``'s keyframes strictly inside ``(ts[0], ts[-1])`` and not on
    a grid sample merged in, its rear bumper there computed as :class:`SceneTracks` computes it
    on the grid (centre along the path minus the along-path half extent of the box at its yaw)."""
    if len(o.t) < 2:
        return ts, rs
    inside = (o.t > ts[0] + 1e-9) & (o.t < ts[-1] - 1e-9)
    if inside.any():
        j = np.searchsorted(ts, o.t[inside])
        on_grid = np.abs(ts[np.clip(j, 0, len(ts) - 1)] - o.t[inside]) < 1e-9
        on_grid |= np.abs(ts[np.clip(j - 1, 0, len(ts) - 1)] - o.t[inside]) < 1e-9
        inside[np.flatnonzero(inside)[on_grid]] = False
    if not inside.any():
        return ts, rs
    yaw = np.unwrap(o.yaw_rel)[inside]
    half_par = 0.5 * (o.length * np.abs(np.cos(yaw)) + o.width * np.abs(np.sin(yaw)))
    tt = np.concatenate([ts, o.t[inside]])
    order = np.argsort(tt, kind="stable")
    return tt[order], np.concatenate([rs, o.s[inside] - half_par])[order]


#: obstacles that are places, not road users: headway, TTC and DRAC are to the road user ahead
NOT_ROAD_USERS = ("stop_line", "crossing")


def _lead_of(obstacles, tracks: SceneTracks, k: int, index: dict[str, int]) -> tuple[float, float]:
    """(gap, signed along-path speed) of the nearest road user among ``obstacles`` (tuples
    ``(id, kind, rear, v, gap)``) at grid index ``k``; NaNs when there is none. The speed is the
    track's own, not the selection's (which clamps it at ≥ 0 for the MPC's prediction), so a
    leader rolling back closes in on a stopped ego."""
    best = None
    for o in obstacles:
        if o[1] not in NOT_ROAD_USERS and (best is None or o[4] < best[4]):
            best = o
    if best is None:
        return math.nan, math.nan
    i = index.get(best[0])
    return best[4], float(tracks.v[i, k]) if i is not None else best[3]


def _lead_ahead(obstacles, tracks: SceneTracks, k: int, index: dict[str, int], scene: Scene, cfg: SimConfig,
                memory: SelectionMemory, front: float, v_ego: float) -> tuple[float, float]:
    """:func:`_lead_of` over the selected ``obstacles`` and, unless ``cfg.follow_overtakers`` (then
    they are obstacles already), the overtakers the ego closes in on
    (:func:`~vlmmpc.sim.obstacles.overtakers_ahead`): never followed (SPEC §2), but the road user
    ahead for the headway, TTC and DRAC."""
    if not cfg.follow_overtakers and memory.passed.any():
        obstacles = obstacles + overtakers_ahead(tracks, k, front, v_ego, scene, memory=memory,
                                                 corridor_half_width=cfg.corridor_half_width,
                                                 crossing_angle_deg=cfg.crossing_angle_deg)
    return _lead_of(obstacles, tracks, k, index)


def _grid(scene: Scene, dt: float) -> np.ndarray:
    n = int(math.floor(scene.t[-1] / dt + 1e-9)) + 1
    return np.arange(n) * dt


def check_mpc_geometry(mpc: MPCConfig, scene: Scene) -> None:
    """The MPC's gap is the simulator's: its ``front_offset`` (rear axle to front bumper) must be
    the scene's ego geometry, or it optimises another gap than the one selected, recorded and
    scored (an :class:`MPCConfig` left at its 3.8 m default on a scene of another ego)."""
    if abs(mpc.front_offset - scene.ego.rear_axle_to_front) > 1e-9:
        raise ValueError(
            f"mpc.front_offset ({mpc.front_offset:g} m) differs from the ego geometry of scene "
            f"{scene.name} (rear_axle_to_front {scene.ego.rear_axle_to_front:g} m): the MPC would keep another "
            f"gap than the one simulated and scored; build it with "
            f"MPCConfig(front_offset=scene.ego.rear_axle_to_front, ...) or pass mpc as a dict "
            f"(vlmmpc.simulate takes the scene's)")


def simulate(scene: Scene, memory_theta: DrivingParams, policy: UpperLayerPolicy | None = None, *,
             mpc: MPCConfig | None = None, cfg: SimConfig | None = None,
             bank: MPCBank | None = None, tracks: SceneTracks | None = None,
             on_step: Callable[[int, int], None] | None = None, states_only: bool = False) -> SimResult:
    """Run the closed loop over ``scene`` from the logged initial state to the last keyframe.
    ``tracks``: the scene's obstacles resampled on the control grid, when the caller reuses them
    across many runs of the same scene (calibration). ``states_only``: the same run, but only
    the trajectory's t, s, v, a, u columns and no events (no contact test — unless
    ``stop_on_collision``, which needs it —, no overruns, no leader segments): for objective
    evaluations that read the states alone (calibration)."""
    wall0 = time.perf_counter()
    cfg = cfg or SimConfig()
    mpc = mpc or MPCConfig(dt=cfg.dt, front_offset=scene.ego.rear_axle_to_front)
    if abs(mpc.dt - cfg.dt) > 1e-12:
        raise ValueError(f"mpc.dt ({mpc.dt}) must equal sim.dt ({cfg.dt})")
    check_mpc_geometry(mpc, scene)
    bank = bank or MPCBank(mpc)
    if bank.cfg is not mpc:  # a bank of the caller's solves with its own config
        check_mpc_geometry(bank.cfg, scene)
    bank.reset()
    policy = policy or FixedParamsPolicy()
    grid = _grid(scene, cfg.dt)
    if tracks is None or tracks.s.shape[1:] != (len(grid),) or cfg.agents == "idm":
        tracks = SceneTracks(scene, grid)  # reactive agents write into the run's own tracks
    agents = (IDMAgents(scene, tracks, cfg.idm, corridor_half_width=cfg.corridor_half_width,
                        crossing_angle_deg=cfg.crossing_angle_deg) if cfg.agents == "idm" else None)
    plant = Plant(tau=mpc.tau, dt=cfg.dt, x=np.array([scene.ego_s[0], scene.ego_v[0], scene.ego_a[0]]))
    theta = memory_theta.validated(mpc.v_max)
    answered = False  # whether an answer's θ has taken effect (until then the memory's is in force)
    if policy.update_interval is None:
        call_times = [0.0]
    elif policy.update_interval == 0:
        call_times = []
    else:
        call_times = list(np.arange(0.0, grid[-1] + 1e-9, policy.update_interval))
    pending: tuple[float, DrivingParams | None, object] | None = None
    plan = None  # (t, s) waypoints in force (LLM-to-Action): followed without the MPC
    calls: list[dict] = []
    n = len(grid)
    # per step, plain Python lists (one array per column is built after the run)
    xs: list[np.ndarray] = []  # the state [s, v, a] at each step
    us: list[float] = []
    solve_ms: list[float] = []
    th_at: list[DrivingParams] = []  # θ in force at each step (the same object while unchanged)
    gaps: list[float] = [math.nan] * n
    ob_v: list[float] = [math.nan] * n
    lead_gap: list[float] = [math.nan] * n  # the nearest road user (headway, TTC, DRAC)
    lead_v: list[float] = [math.nan] * n
    index = {tid: i for i, tid in enumerate(tracks.ids)}
    ob_id: list[str] = [""] * n
    ob_kind: list[str] = [""] * n
    status: list[str] = [""] * n
    fallback: list[str] = [""] * n
    ok: list[bool] = [False] * n
    coll = np.zeros(n, dtype=bool)
    rears: list[float] = [math.nan] * n
    seen_before = SelectionMemory.empty(len(tracks))
    contacts = ContactMonitor(scene, tracks, from_behind=seen_before.from_behind, passed=seen_before.passed)
    next_call = 0
    n_calls = len(call_times)
    last = n - 1
    front_offset = scene.ego.rear_axle_to_front
    dt = cfg.dt
    sel = dict(corridor_half_width=cfg.corridor_half_width, crossing_yield=cfg.crossing_yield,
               crossing_angle_deg=cfg.crossing_angle_deg, memory=seen_before,
               follow_overtakers=cfg.follow_overtakers)
    look_min, brake, tau = float(cfg.look_ahead), max(abs(mpc.u_min), 1e-6), float(mpc.tau)
    control, check = bank.control, contacts.check
    check_contacts = not states_only or cfg.stop_on_collision
    for k, t in enumerate(grid.tolist()):
        x = plant.x
        s_ego, v = float(x[0]), float(x[1])
        front = s_ego + front_offset
        obstacles = select_obstacle_tuples(tracks, k, t, front, scene, look_ahead=max(
            look_min, v / brake + tau + LOOK_AHEAD_MARGIN), **sel)  # = yield_look_ahead(v, ...)
        near = None  # the nearest (smallest gap; the first of equals)
        for o in obstacles:
            if near is None or o[4] < near[4]:
                near = o
        # upper layer: answers that have arrived take effect, then a new call if one is due
        if pending is not None and t + 1e-9 >= pending[0]:
            if pending[1] is not None:
                theta, answered = pending[1], True
            if pending[2] is not None:
                plan = pending[2]
            pending = None
        if next_call < n_calls and t + 1e-9 >= call_times[next_call]:
            if pending is None:
                views = [ObstacleView(*o) for o in obstacles]
                hist = np.array(xs, dtype=float).reshape(-1, 3)
                ctx = UpperLayerContext(
                    t=float(t), scene=scene,
                    history={"t": grid[:k + 1], "s": np.r_[hist[:, 0], s_ego],
                             "v": np.r_[hist[:, 1], v], "a": np.r_[hist[:, 2], x[2]]},
                    lead=min((o for o in views if o.kind != "stop_line"), key=lambda o: o.gap,
                             default=None),
                    stop_line_gap=min((o.gap for o in views if o.kind == "stop_line"), default=np.nan),
                    theta_prev=theta, memory_theta=memory_theta, call_index=len(calls),
                    image=_image_at(scene, float(t)))
                ans = policy(ctx)
                if ans.memory_theta is not None and not answered:
                    theta = ans.memory_theta.validated(mpc.v_max)  # SPEC §4: M(E₀) until the first answer
                lat = {"measured": ans.latency, "fixed": cfg.fixed_latency, "none": 0.0}[cfg.latency]
                effective = float(t) + max(lat, 0.0)
                row = {"t_call": float(t), "latency": float(ans.latency), "t_effective": effective, **ans.log}
                new = ans.theta.validated(mpc.v_max) if ans.theta is not None else None
                new_plan = _plan_from(ans.plan, float(t), s_ego)
                if lat <= 0:
                    answered = answered or new is not None
                    theta = new or theta
                    plan = new_plan or plan
                else:
                    pending = (effective, new, new_plan)
                calls.append(row)
            else:
                calls.append({"t_call": float(t), "skipped": "upper layer busy"})
            next_call += 1
        if plan is not None:
            out = _follow_plan(plan, float(t), x, mpc)
        else:
            limit = prediction_limit_tuples(obstacles, theta.N, dt)
            out = control(x, theta, limit, gap0=near[4] if near is not None else np.nan)
        xs.append(x)
        us.append(out.u)
        solve_ms.append(out.solve_time * 1e3)
        th_at.append(theta)
        if near is not None:
            ob_id[k], ob_kind[k], rears[k], ob_v[k], gaps[k] = near
        lead_gap[k], lead_v[k] = _lead_ahead(obstacles, tracks, k, index, scene, cfg, seen_before, front, v)
        status[k], fallback[k], ok[k] = out.status, out.fallback, out.success
        if check_contacts:
            check(k, t, s_ego, v)
            if contacts.in_at_fault_contact:
                coll[k] = True
                if cfg.stop_on_collision:
                    last = k
                    break
        if on_step is not None:
            on_step(k, n)
        if k < n - 1:
            if agents is not None:
                agents.step(k, front, v, dt)
            plant.advance(out.u)
    m = last + 1
    X = np.array(xs, dtype=float).reshape(-1, 3)
    if states_only:
        return SimResult(trajectory=pd.DataFrame({"t": grid[:m], "s": X[:, 0], "v": X[:, 1], "a": X[:, 2],
                                                  "u": np.array(us, dtype=float)}),
                         collisions=[], solver_failures=bank.failures, calls=calls, leader_segments=[],
                         wall_time=time.perf_counter() - wall0)
    th_cols = {f: np.zeros(m) for f in DrivingParams.FIELDS}
    j = 0
    for i in range(1, m + 1):  # θ per step, one slice per stretch with the same θ
        if i == m or th_at[i] is not th_at[j]:
            for f in DrivingParams.FIELDS:
                th_cols[f][j:i] = getattr(th_at[j], f)
            j = i
    rears_a = np.array(rears[:m], dtype=float)
    traj = pd.DataFrame({"t": grid[:m], "s": X[:, 0], "v": X[:, 1], "a": X[:, 2],
                         "u": np.array(us, dtype=float),
                         "front_s": X[:, 0] + scene.ego.rear_axle_to_front,
                         **th_cols,
                         "gap": np.array(gaps[:m], dtype=float), "obstacle_id": ob_id[:m],
                         "obstacle_kind": ob_kind[:m],
                         "obstacle_v": np.array(ob_v[:m], dtype=float),
                         "lead_gap": np.array(lead_gap[:m], dtype=float), "lead_v": np.array(lead_v[:m], dtype=float),
                         "solver_ok": np.array(ok[:m], dtype=bool),
                         "solver_status": status[:m], "fallback": fallback[:m],
                         "solve_time_ms": np.array(solve_ms, dtype=float), "collision": coll[:m]})
    traj["N"] = traj["N"].astype(int)
    segs = _leader_segments(grid[:m], ob_id[:m], ob_kind[:m], rears_a, scene if agents is None else None)
    return SimResult(trajectory=traj, collisions=[e.as_dict() for e in contacts.at_fault],
                     solver_failures=bank.failures, calls=calls, leader_segments=segs,
                     wall_time=time.perf_counter() - wall0,
                     contacts=[e.as_dict() for e in contacts.events],
                     overruns=find_overruns(scene, tracks, grid[:m], traj["front_s"].to_numpy(),
                                            traj["v"].to_numpy(), cfg),
                     agents=agents.trajectories() if agents is not None else {})


def obstacles_at(tracks: SceneTracks, k: int, t: float, front: float, v: float, scene: Scene,
                 cfg: SimConfig, mpc: MPCConfig, memory: SelectionMemory | None = None) -> list[ObstacleView]:
    """:func:`~vlmmpc.sim.obstacles.select_obstacles` with the settings of ``cfg`` and the yield
    look-ahead for ego speed ``v`` (m/s) and the braking limit / engine lag of ``mpc``."""
    return select_obstacles(tracks, k, t, front, scene, corridor_half_width=cfg.corridor_half_width,
                            crossing_yield=cfg.crossing_yield, crossing_angle_deg=cfg.crossing_angle_deg,
                            look_ahead=yield_look_ahead(v, cfg.look_ahead, mpc.u_min, mpc.tau),
                            memory=memory, follow_overtakers=cfg.follow_overtakers)


def find_overruns(scene: Scene, tracks: SceneTracks, t: np.ndarray, front_s: np.ndarray,
                  v: np.ndarray, cfg: SimConfig) -> list[dict]:
    """Overruns of a run (SPEC §7), with the front bumper at ``front_s`` (T,) m at times ``t``
    (T,) s and the speed ``v`` (T,) m/s:

    - ``stop_line``: the front bumper crossed a stop line while it bound (its ``overrun_s``: the
      polygon's exit edge, or the logged driver's stop past it);
    - ``crossing``: the front bumper passed the near edge of a crossing road user (more than
      ``crossing_angle_deg`` off the path heading) that was in the corridor at some moment while
      the ego box still overlapped its along-path extent — the ego took the crossing point of a
      road user still crossing, including one that walked into its side because it did not yield.

    Crossings are found by sign change between steps and interpolated, so they do not depend on
    the speed or on where the grid falls. One entry per stop-line crossing and per crossing object.
    """
    out: list[dict] = []
    m = len(t)
    for sl in scene.stop_lines:
        if not sl.binds:
            continue
        for tc, k in line_crossings(t, front_s, np.full(m, sl.overrun_s)):
            if sl.binding_at(tc):
                out.append({"kind": "stop_line", "object": sl.token, "t": tc, "speed": _speed_at(t, v, tc, k)})
    if len(tracks) and m:
        sin_min = math.sin(math.radians(cfg.crossing_angle_deg))
        crossing = tracks.seen[:, :m] & tracks.valid[:, None] & (np.abs(np.sin(tracks.yaw[:, :m])) > sin_min)
        active = crossing & (np.abs(tracks.d[:, :m]) - tracks.half_perp[:, :m] < cfg.corridor_half_width)
        back_s = front_s - scene.ego.length
        for i in np.flatnonzero(active.any(axis=1)):
            near_edge = tracks.s[i, :m] - tracks.half_par[i, :m]
            far_edge = tracks.s[i, :m] + tracks.half_par[i, :m]
            alongside = (front_s > near_edge) & (back_s < far_edge)
            for tc, k in line_crossings(t, front_s, near_edge):
                j = k + 1
                while j < m and alongside[j] and not active[i, j]:
                    j += 1
                # still crossing when the bumper reaches it: in the corridor at tc itself (its
                # lateral offset interpolated between the steps), not at the step before — one
                # that left between the steps is no overrun, wherever the 10 Hz grid falls
                w = (tc - t[k]) / (t[k + 1] - t[k]) if t[k + 1] > t[k] else 1.0
                d_c = (1.0 - w) * tracks.d[i, k] + w * tracks.d[i, k + 1]
                hp_c = (1.0 - w) * tracks.half_perp[i, k] + w * tracks.half_perp[i, k + 1]
                at_tc = bool((active[i, k] or active[i, k + 1]) and abs(d_c) - hp_c < cfg.corridor_half_width)
                if (at_tc or (j < m and alongside[j] and active[i, j])
                        or any(_enters_while_alongside(tracks, i, q, max(w, 0.0) if q == k else 0.0, front_s, back_s,
                                                       cfg.corridor_half_width) for q in range(k, min(j, m - 1))
                               if crossing[i, q] and crossing[i, q + 1])):
                    out.append({"kind": "crossing", "object": tracks.ids[i], "t": tc, "speed": _speed_at(t, v, tc, k)})
                    break
    return sorted(out, key=lambda o: o["t"])


def _positive_on(a0: float, a1: float, lo: float, hi: float) -> tuple[float, float]:
    """The part of ``[lo, hi]`` (fractions of a step) where ``a0 + (a1 − a0)·w > 0``; empty
    when the returned low end is not below the high end."""
    if a1 == a0:
        return (lo, hi) if a0 > 0 else (1.0, 0.0)
    w0 = a0 / (a0 - a1)  # the zero
    return (max(lo, w0), hi) if a1 > a0 else (lo, min(hi, w0))


def _enters_while_alongside(tracks: SceneTracks, i: int, q: int, w_start: float, front_s: np.ndarray,
                            back_s: np.ndarray, corridor_half_width: float) -> bool:
    """Whether crossing road user ``i`` (seen and crossing at both steps) is in the corridor at
    some moment between steps ``q`` and ``q + 1`` (from the fraction ``w_start`` on) while the ego
    box still overlaps its along-path extent — every quantity linear between the steps, as the
    crossing itself. A car that enters
    the corridor 30 ms before the ego's rear clears it was counted or not as the grid fell (audit
    of 2026-12-25): the steps alone see neither moment."""
    s0, s1 = tracks.s[i, q], tracks.s[i, q + 1]
    hp0, hp1 = tracks.half_par[i, q], tracks.half_par[i, q + 1]
    d0, d1 = tracks.d[i, q], tracks.d[i, q + 1]
    hw0, hw1 = corridor_half_width + tracks.half_perp[i, q], corridor_half_width + tracks.half_perp[i, q + 1]
    lo, hi = w_start, 1.0
    for a0, a1 in ((front_s[q] - (s0 - hp0), front_s[q + 1] - (s1 - hp1)),  # front past its near edge
                   ((s0 + hp0) - back_s[q], (s1 + hp1) - back_s[q + 1]),  # rear short of its far edge
                   (hw0 - d0, hw1 - d1), (hw0 + d0, hw1 + d1)):  # |d| − w⊥/2 below the half-width
        lo, hi = _positive_on(float(a0), float(a1), lo, hi)
        if lo >= hi:
            return False
    return True


def _speed_at(t: np.ndarray, v: np.ndarray, tc: float, k: int) -> float:
    """The speed (m/s) at the crossing time ``tc`` (s) between steps ``k`` and ``k + 1``, interpolated
    like the crossing itself (the step's own speed was up to |a|·Δt off: 0.9 m/s braking at a
    ``sim.dt`` of 0.25 s)."""
    if k + 1 >= len(t) or not t[k + 1] > t[k]:
        return float(v[k])
    w = (tc - t[k]) / (t[k + 1] - t[k])
    return float(v[k] + w * (v[k + 1] - v[k]))


def _plan_from(plan, t_call: float, s_call: float):
    """Waypoints (t, s) of an answer, starting at the ego's state at the call."""
    if plan is None:
        return None
    pt, ps = (np.asarray(a, dtype=float) for a in plan)
    if len(pt) == 0 or not (np.all(np.isfinite(pt)) and np.all(np.isfinite(ps))):
        return None
    return np.r_[t_call, pt], np.r_[s_call, ps]


def _follow_plan(plan, t: float, x: np.ndarray, mpc: MPCConfig, k_s: float = 1.0, k_v: float = 1.8):
    """Kinematic tracking of the planned s(t) (LLM-to-Action, no MPC, no obstacle awareness):
    u = k_s (s_ref − s) + k_v (v_ref − v), clipped to the input bounds; beyond the last waypoint
    the last planned speed is held."""

    pt, ps = plan
    if t <= pt[-1]:
        s_ref = float(np.interp(t, pt, ps))
        k = int(np.clip(np.searchsorted(pt, t, side="right") - 1, 0, len(pt) - 2))
    else:
        k = len(pt) - 2
        s_ref = float(ps[-1] + (ps[-1] - ps[-2]) / max(pt[-1] - pt[-2], 1e-6) * (t - pt[-1]))
    v_ref = max(float((ps[k + 1] - ps[k]) / max(pt[k + 1] - pt[k], 1e-6)), 0.0)
    u = float(np.clip(k_s * (s_ref - x[0]) + k_v * (v_ref - x[1]), mpc.u_min, mpc.u_max))
    return ControlOutput(u=u, status="plan", success=True, fallback="", solve_time=0.0)


def _image_at(scene: Scene, t: float) -> str | None:
    """The latest CAM_FRONT frame at or before ``t``."""
    k = int(np.searchsorted(scene.t, t + 1e-9, side="right") - 1)
    for j in range(max(k, 0), -1, -1):
        if scene.images[j] is not None:
            return scene.images[j]
    return None


def logged_s(scene: Scene, t: np.ndarray) -> np.ndarray:
    """The logged ego rear-axle position (m along the path) at times ``t`` (s): a monotone cubic
    (PCHIP) through the keyframes, as the logged drive is replayed."""
    from scipy.interpolate import PchipInterpolator

    t = np.asarray(t, dtype=float)
    return PchipInterpolator(scene.t, scene.ego_s)(t) if len(scene.t) > 2 else np.interp(t, scene.t, scene.ego_s)


def replay_log(scene: Scene, cfg: SimConfig | None = None, mpc: MPCConfig | None = None) -> SimResult:
    """The logged trajectory (the ``real_world`` controller) on the same 10 Hz grid, with the
    same obstacle selection, contact test and overrun detection, so its metrics compare with the
    simulated controllers'. ``mpc`` only supplies the braking limit and engine lag of the yield
    look-ahead."""
    wall0 = time.perf_counter()
    cfg = cfg or SimConfig()
    mpc = mpc or MPCConfig(dt=cfg.dt, front_offset=scene.ego.rear_axle_to_front)
    grid = _grid(scene, cfg.dt)
    tracks = SceneTracks(scene, grid)
    s = logged_s(scene, grid)
    v = np.interp(grid, scene.t, scene.ego_v)
    a = np.interp(grid, scene.t, scene.ego_a)
    n = len(grid)
    gap, ov, rears = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    lead_gap, lead_v = np.full(n, np.nan), np.full(n, np.nan)
    index = {tid: i for i, tid in enumerate(tracks.ids)}
    ids, kinds = [""] * n, [""] * n
    coll = np.zeros(n, dtype=bool)
    front_s = s + scene.ego.rear_axle_to_front
    seen_before = SelectionMemory.empty(len(tracks))
    contacts = ContactMonitor(scene, tracks, from_behind=seen_before.from_behind, passed=seen_before.passed)
    for k, t in enumerate(grid):
        obs = obstacles_at(tracks, k, float(t), float(front_s[k]), float(v[k]), scene, cfg, mpc, seen_before)
        if obs:
            near = min(obs, key=lambda o: o.gap)
            gap[k], ov[k], rears[k], ids[k], kinds[k] = near.gap, near.v, near.rear, near.id, near.kind
        lead_gap[k], lead_v[k] = _lead_ahead([(o.id, o.kind, o.rear, o.v, o.gap) for o in obs], tracks, k, index,
                                             scene, cfg, seen_before, float(front_s[k]), float(v[k]))
        contacts.check(k, float(t), float(s[k]), float(v[k]))
        coll[k] = contacts.in_at_fault_contact
    traj = pd.DataFrame({"t": grid, "s": s, "v": v, "a": a, "u": np.full(n, np.nan),
                         "front_s": front_s, "gap": gap, "obstacle_id": ids,
                         "obstacle_kind": kinds, "obstacle_v": ov, "lead_gap": lead_gap, "lead_v": lead_v,
                         "collision": coll})
    return SimResult(trajectory=traj, collisions=[e.as_dict() for e in contacts.at_fault],
                     solver_failures=0, calls=[], leader_segments=_leader_segments(grid, ids, kinds, rears, scene),
                     wall_time=time.perf_counter() - wall0,
                     contacts=[e.as_dict() for e in contacts.events],
                     overruns=find_overruns(scene, tracks, grid, front_s, v, cfg))

"""The closed loop (SPEC §2, §4): a 10 Hz MPC with an asynchronous slow upper layer.

Time is simulated, so runs are deterministic: the upper layer is *called* at 0, Δt^u, 2Δt^u…
on the simulated state, and its answer *takes effect* after its latency (``measured``: the
latency the policy reports — a cached answer replays its recorded latency; ``fixed``: a
constant; ``none``: at once). While an answer is pending the next call is skipped (the upper
layer is busy); until the first answer arrives the MPC uses the reference-memory θ̄.

Obstacles are re-selected at every control step against the *simulated* ego: every tracked
object in the corridor ahead (``|d| − w⊥/2`` below the corridor half-width, centre ahead of the
rear axle) with a constant-speed prediction, binding stop lines (released when the logged
driver moved off), and crossing traffic (more than 45° off the path heading, in the corridor or
predicted to enter it within the look-ahead) as a stationary obstacle at its crossing point
until it has left. The MPC's x⁻¹_k is the minimum over all of them (eq. 14).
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
from vlmmpc.types import DrivingParams, Scene


@dataclass(frozen=True)
class SimConfig:
    """Closed-loop settings. Times in s, distances in m, angles in degrees."""

    dt: float = 0.1
    upper_dt: float = 5.0
    latency: Literal["measured", "fixed", "none"] = "measured"
    fixed_latency: float = 1.0
    corridor_half_width: float = 1.5
    crossing_yield: bool = True
    crossing_angle_deg: float = 45.0
    look_ahead: float = 2.0
    stop_on_collision: bool = False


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


@dataclass(frozen=True)
class ObstacleView:
    """An obstacle at one instant: ``rear`` is its near edge along the path (m), ``v`` the speed
    used for prediction (m/s, 0 for stationary), ``gap`` = rear − ego front (m)."""

    id: str
    kind: str  # vehicle | pedestrian | crossing | stop_line
    rear: float
    v: float
    gap: float


class SceneTracks:
    """Obstacle tracks resampled on a time grid, for fast per-step selection."""

    def __init__(self, scene: Scene, t: np.ndarray):
        obs = scene.obstacles
        n, m = len(obs), len(t)
        self.ids = [o.instance_token for o in obs]
        self.kind = np.array(["vehicle" if o.is_vehicle else "pedestrian" if o.is_pedestrian else "other"
                              for o in obs])
        self.length = np.array([o.length for o in obs])
        self.width = np.array([o.width for o in obs])
        self.s = np.zeros((n, m))
        self.d = np.zeros((n, m))
        self.v = np.zeros((n, m))
        self.yaw = np.zeros((n, m))
        self.seen = np.zeros((n, m), dtype=bool)
        for i, o in enumerate(obs):
            self.seen[i] = (t >= o.t[0] - 1e-9) & (t <= o.t[-1] + 1e-9)
            self.s[i] = np.interp(t, o.t, o.s)
            self.d[i] = np.interp(t, o.t, o.d)
            self.v[i] = np.interp(t, o.t, o.v)
            self.yaw[i] = np.interp(t, o.t, np.unwrap(o.yaw_rel)) if len(o.t) > 1 else o.yaw_rel[0]
        c, s_ = np.abs(np.cos(self.yaw)), np.abs(np.sin(self.yaw))
        self.half_par = 0.5 * (self.length[:, None] * c + self.width[:, None] * s_)
        self.half_perp = 0.5 * (self.length[:, None] * s_ + self.width[:, None] * c)
        self.ddot = np.gradient(self.d, t, axis=1) if m > 1 else np.zeros_like(self.d)
        self.valid = self.kind != "other"


def select_obstacles(tracks: SceneTracks, k: int, t: float, s_ego: float, front: float,
                     scene: Scene, cfg: SimConfig) -> list[ObstacleView]:
    """Every obstacle the ego must respect at grid index ``k`` (see the module docstring)."""
    out: list[ObstacleView] = []
    if len(tracks.ids):
        seen = tracks.seen[:, k] & tracks.valid
        s, d, hp, hq = tracks.s[:, k], tracks.d[:, k], tracks.half_par[:, k], tracks.half_perp[:, k]
        inside = np.abs(d) - hq < cfg.corridor_half_width
        ahead = s > s_ego
        crossing = np.abs(np.sin(tracks.yaw[:, k])) > math.sin(math.radians(cfg.crossing_angle_deg))
        for i in np.flatnonzero(seen & ahead):
            rear = float(s[i] - hp[i])
            if crossing[i]:
                if not cfg.crossing_yield:
                    if inside[i]:
                        out.append(ObstacleView(tracks.ids[i], "crossing", rear, 0.0, rear - front))
                    continue
                ent = bool(inside[i])
                if not ent and d[i] * tracks.ddot[i, k] < 0:  # moving towards the path
                    fut = d[i] + tracks.ddot[i, k] * np.linspace(0.0, cfg.look_ahead, 9)
                    ent = bool(np.any(np.abs(fut) - hq[i] < cfg.corridor_half_width))
                if ent:
                    out.append(ObstacleView(tracks.ids[i], "crossing", rear, 0.0, rear - front))
            elif inside[i]:
                out.append(ObstacleView(tracks.ids[i], str(tracks.kind[i]), rear,
                                        float(max(tracks.v[i, k], 0.0)), rear - front))
    for sl in scene.stop_lines:
        if sl.binding_at(t) and sl.s > front - 0.5:
            out.append(ObstacleView(sl.token, "stop_line", float(sl.s), 0.0, float(sl.s) - front))
    return out


def prediction_limit(obstacles: list[ObstacleView], N: int, dt: float) -> np.ndarray | None:
    """x⁻¹_k for the predicted states k = 1…N: min over obstacles of rear + v·k·dt (eq. 14)."""
    if not obstacles:
        return None
    k = np.arange(1, N + 1) * dt
    return np.min(np.array([o.rear + o.v * k for o in obstacles]), axis=0)


def physical_collision(tracks: SceneTracks, k: int, s_ego: float, scene: Scene) -> str | None:
    """Id of an object whose box overlaps the ego box (bumper gap ≤ 0, lateral overlap)."""
    if not len(tracks.ids):
        return None
    front = s_ego + scene.ego.rear_axle_to_front
    back = front - scene.ego.length
    s, d = tracks.s[:, k], tracks.d[:, k]
    hp, hq = tracks.half_par[:, k], tracks.half_perp[:, k]
    hit = (tracks.seen[:, k] & tracks.valid & (s - hp < front) & (s + hp > back)
           & (np.abs(d) - hq < scene.ego.width / 2))
    idx = np.flatnonzero(hit)
    return tracks.ids[idx[0]] if len(idx) else None


@dataclass
class SimResult:
    """A closed-loop run: the trajectory table at control rate plus event lists."""

    trajectory: pd.DataFrame
    collisions: list[dict]
    solver_failures: int
    calls: list[dict]
    leader_segments: list[tuple[np.ndarray, np.ndarray]]
    wall_time: float


def _leader_segments(t: np.ndarray, ids: list[str], kinds: list[str],
                     rears: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Contiguous stretches with the same followed *vehicle* → (t, rear_s) for PET."""
    segs, start = [], None
    for k in range(len(t) + 1):
        cur = ids[k] if k < len(t) and kinds[k] == "vehicle" else None
        prev = ids[k - 1] if k > 0 and kinds[k - 1] == "vehicle" else None
        if cur != prev:
            if prev is not None and start is not None and k - start >= 2:
                segs.append((t[start:k].copy(), rears[start:k].copy()))
            start = k if cur is not None else None
    return segs


def _grid(scene: Scene, dt: float) -> np.ndarray:
    n = int(math.floor(scene.t[-1] / dt + 1e-9)) + 1
    return np.arange(n) * dt


def simulate(scene: Scene, memory_theta: DrivingParams, policy: UpperLayerPolicy | None = None, *,
             mpc: MPCConfig | None = None, cfg: SimConfig | None = None,
             bank: MPCBank | None = None, tracks: SceneTracks | None = None,
             on_step: Callable[[int, int], None] | None = None) -> SimResult:
    """Run the closed loop over ``scene`` from the logged initial state to the last keyframe.
    ``tracks``: the scene's obstacles resampled on the control grid, when the caller reuses them
    across many runs of the same scene (calibration)."""
    wall0 = time.perf_counter()
    cfg = cfg or SimConfig()
    mpc = mpc or MPCConfig(dt=cfg.dt, front_offset=scene.ego.rear_axle_to_front)
    if abs(mpc.dt - cfg.dt) > 1e-12:
        raise ValueError(f"mpc.dt ({mpc.dt}) must equal sim.dt ({cfg.dt})")
    bank = bank or MPCBank(mpc)
    bank.reset()
    policy = policy or FixedParamsPolicy()
    grid = _grid(scene, cfg.dt)
    if tracks is None or tracks.s.shape[1:] != (len(grid),):
        tracks = SceneTracks(scene, grid)
    plant = Plant(tau=mpc.tau, dt=cfg.dt, x=np.array([scene.ego_s[0], scene.ego_v[0], scene.ego_a[0]]))
    theta = memory_theta.validated(mpc.v_max)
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
    cols = {k: np.full(n, np.nan) for k in ("s", "v", "a", "u", "gap", "obstacle_v", "solve_time_ms")}
    th_cols = {k: np.zeros(n) for k in DrivingParams.FIELDS}
    ob_id: list[str] = [""] * n
    ob_kind: list[str] = [""] * n
    status: list[str] = [""] * n
    fallback: list[str] = [""] * n
    ok = np.zeros(n, dtype=bool)
    coll = np.zeros(n, dtype=bool)
    rears = np.full(n, np.nan)
    collisions: list[dict] = []
    next_call = 0
    last = n - 1
    for k, t in enumerate(grid):
        x = plant.x
        s_ego, v = float(x[0]), float(x[1])
        front = s_ego + scene.ego.rear_axle_to_front
        obstacles = select_obstacles(tracks, k, float(t), s_ego, front, scene, cfg)
        near = min(obstacles, key=lambda o: o.gap) if obstacles else None
        # upper layer: answers that have arrived take effect, then a new call if one is due
        if pending is not None and t + 1e-9 >= pending[0]:
            if pending[1] is not None:
                theta = pending[1]
            if pending[2] is not None:
                plan = pending[2]
            pending = None
        if next_call < len(call_times) and t + 1e-9 >= call_times[next_call]:
            if pending is None:
                ctx = UpperLayerContext(
                    t=float(t), scene=scene,
                    history={"t": grid[:k + 1], "s": np.r_[cols["s"][:k], s_ego],
                             "v": np.r_[cols["v"][:k], v], "a": np.r_[cols["a"][:k], x[2]]},
                    lead=min((o for o in obstacles if o.kind != "stop_line"), key=lambda o: o.gap,
                             default=None),
                    stop_line_gap=min((o.gap for o in obstacles if o.kind == "stop_line"), default=np.nan),
                    theta_prev=theta, memory_theta=memory_theta, call_index=len(calls),
                    image=_image_at(scene, float(t)))
                ans = policy(ctx)
                lat = {"measured": ans.latency, "fixed": cfg.fixed_latency, "none": 0.0}[cfg.latency]
                effective = float(t) + max(lat, 0.0)
                row = {"t_call": float(t), "latency": float(ans.latency), "t_effective": effective, **ans.log}
                new = ans.theta.validated(mpc.v_max) if ans.theta is not None else None
                new_plan = _plan_from(ans.plan, float(t), s_ego)
                if lat <= 0:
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
            limit = prediction_limit(obstacles, theta.N, cfg.dt)
            out = bank.control(x, theta, limit, gap0=near.gap if near is not None else np.nan)
        cols["s"][k], cols["v"][k], cols["a"][k] = x
        cols["u"][k] = out.u
        cols["solve_time_ms"][k] = out.solve_time * 1e3
        for f in DrivingParams.FIELDS:
            th_cols[f][k] = getattr(theta, f)
        if near is not None:
            cols["gap"][k], cols["obstacle_v"][k] = near.gap, near.v
            ob_id[k], ob_kind[k], rears[k] = near.id, near.kind, near.rear
        status[k], fallback[k], ok[k] = out.status, out.fallback, out.success
        hit = physical_collision(tracks, k, s_ego, scene)
        if hit is not None:
            coll[k] = True
            if not collisions or collisions[-1]["object"] != hit or collisions[-1]["t_end"] < t - 1.5 * cfg.dt:
                collisions.append({"object": hit, "t": float(t), "speed": v, "t_end": float(t)})
            else:
                collisions[-1]["t_end"] = float(t)
            if cfg.stop_on_collision:
                last = k
                break
        if on_step is not None:
            on_step(k, n)
        if k < n - 1:
            plant.step(out.u)
    m = last + 1
    traj = pd.DataFrame({"t": grid[:m], **{c: cols[c][:m] for c in ("s", "v", "a", "u")},
                         "front_s": cols["s"][:m] + scene.ego.rear_axle_to_front,
                         **{f: th_cols[f][:m] for f in DrivingParams.FIELDS},
                         "gap": cols["gap"][:m], "obstacle_id": ob_id[:m], "obstacle_kind": ob_kind[:m],
                         "obstacle_v": cols["obstacle_v"][:m], "solver_ok": ok[:m],
                         "solver_status": status[:m], "fallback": fallback[:m],
                         "solve_time_ms": cols["solve_time_ms"][:m], "collision": coll[:m]})
    traj["N"] = traj["N"].astype(int)
    segs = _leader_segments(grid[:m], ob_id[:m], ob_kind[:m], rears[:m])
    return SimResult(trajectory=traj, collisions=collisions, solver_failures=bank.failures, calls=calls,
                     leader_segments=segs, wall_time=time.perf_counter() - wall0)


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


def replay_log(scene: Scene, cfg: SimConfig | None = None) -> SimResult:
    """The logged trajectory (the ``real_world`` controller) on the same 10 Hz grid, with the
    same obstacle selection, so its metrics compare with the simulated controllers'."""
    from scipy.interpolate import PchipInterpolator

    wall0 = time.perf_counter()
    cfg = cfg or SimConfig()
    grid = _grid(scene, cfg.dt)
    tracks = SceneTracks(scene, grid)
    s = PchipInterpolator(scene.t, scene.ego_s)(grid) if len(scene.t) > 2 else np.interp(grid, scene.t, scene.ego_s)
    v = np.interp(grid, scene.t, scene.ego_v)
    a = np.interp(grid, scene.t, scene.ego_a)
    n = len(grid)
    gap, ov, rears = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    ids, kinds = [""] * n, [""] * n
    coll = np.zeros(n, dtype=bool)
    collisions: list[dict] = []
    for k, t in enumerate(grid):
        front = s[k] + scene.ego.rear_axle_to_front
        obs = select_obstacles(tracks, k, float(t), float(s[k]), front, scene, cfg)
        if obs:
            near = min(obs, key=lambda o: o.gap)
            gap[k], ov[k], rears[k], ids[k], kinds[k] = near.gap, near.v, near.rear, near.id, near.kind
        hit = physical_collision(tracks, k, float(s[k]), scene)
        if hit is not None:
            coll[k] = True
            if not collisions or collisions[-1]["object"] != hit:
                collisions.append({"object": hit, "t": float(t), "speed": float(v[k]), "t_end": float(t)})
    traj = pd.DataFrame({"t": grid, "s": s, "v": v, "a": a, "u": np.full(n, np.nan),
                         "front_s": s + scene.ego.rear_axle_to_front, "gap": gap, "obstacle_id": ids,
                         "obstacle_kind": kinds, "obstacle_v": ov, "collision": coll})
    return SimResult(trajectory=traj, collisions=collisions, solver_failures=0, calls=[],
                     leader_segments=_leader_segments(grid, ids, kinds, rears),
                     wall_time=time.perf_counter() - wall0)

"""Other road users: replayed from the log (the default) or reactive IDM agents (``sim.agents``).

A log replay cannot react: a follower drives into a slower simulated ego, a car ahead ignores
it. ``idm`` (nuPlan's "reactive agents" idea) makes the **vehicles in the ego's lane** reactive:
every vehicle that is lane-aligned (never more than the crossing angle off the path heading)
and inside the ego corridor at some moment of the log. Each keeps its logged lateral offset and
heading relative to the path (a cut-in still cuts in) and its own log as the plan it would
follow on a free road; longitudinally it is driven by

    a = max(min(a_plan, a_IDM), −b_max),
    a_plan = clip(a_log + k_s (s_log − s) + k_v (v_log − v), −b, a)        (tracks its log)
    a_IDM  = a · (1 − (s*/gap)²),  s* = s₀ + v T + v Δv / (2 √(a b))       (IDM interaction)

where ``gap`` and ``Δv`` are to the nearest vehicle ahead of it in the corridor — the simulated
ego or another vehicle (agents see each other's simulated states). On a free road a_IDM = a ≥
a_plan, so an agent reproduces its logged motion; behind a slower ego it brakes as IDM does.
The interaction term is the Intelligent Driver Model of Treiber, Hennecke & Helbing (2000,
Phys. Rev. E 62, 1805) with their suggested urban values a = 1.0 m/s², b = 1.5 m/s², T = 1.5 s,
s₀ = 2 m, δ = 4 (δ only enters the free-road term, replaced here by the log tracking). Other
objects (pedestrians, crossing and adjacent-lane vehicles) stay replayed. Deterministic:
explicit Euler at the control rate, agents updated after the ego's step from the states of
step k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vlmmpc.sim.obstacles import SceneTracks
from vlmmpc.types import Scene


@dataclass(frozen=True)
class IDMParams:
    """IDM agent settings (SI). ``a``: maximum acceleration, ``b``: comfortable deceleration
    (m/s²); ``T``: desired time headway (s); ``s0``: jam distance (m); ``b_max``: physical
    braking limit (m/s²); ``k_s`` (1/s²), ``k_v`` (1/s): gains of the log tracking."""

    a: float = 1.0
    b: float = 1.5
    T: float = 1.5
    s0: float = 2.0
    b_max: float = 8.0
    k_s: float = 0.25
    k_v: float = 1.0


def lane_vehicles(tracks: SceneTracks, corridor_half_width: float, crossing_angle_deg: float) -> np.ndarray:
    """Indices of the vehicles that become IDM agents (see the module docstring)."""
    if not len(tracks):
        return np.zeros(0, dtype=int)
    seen = tracks.seen
    aligned = ~np.any(seen & (np.abs(np.sin(tracks.yaw)) > math.sin(math.radians(crossing_angle_deg))), axis=1)
    inside = np.any(seen & (np.abs(tracks.d) - tracks.half_perp < corridor_half_width), axis=1)
    return np.flatnonzero((tracks.kind == "vehicle") & aligned & inside & seen.any(axis=1))


class IDMAgents:
    """Drives the lane vehicles of ``tracks`` (a run's own copy: it is written to)."""

    def __init__(self, scene: Scene, tracks: SceneTracks, params: IDMParams, *,
                 corridor_half_width: float, crossing_angle_deg: float):
        self.scene, self.tracks, self.p = scene, tracks, params
        self.chw = corridor_half_width
        self.idx = lane_vehicles(tracks, corridor_half_width, crossing_angle_deg)
        self.s_log = tracks.s[self.idx].copy()
        self.v_log = tracks.v[self.idx].copy()
        t = tracks.t
        self.a_log = np.gradient(self.v_log, t, axis=1) if len(t) > 1 else np.zeros_like(self.v_log)

    def step(self, k: int, ego_front: float, ego_v: float, dt: float) -> None:
        """Advance the agents from grid step ``k`` to ``k + 1`` given the simulated ego at ``k``
        (front bumper ``ego_front`` m along the path, speed ``ego_v`` m/s)."""
        tr, p = self.tracks, self.p
        if k + 1 >= tr.s.shape[1] or not len(self.idx):
            return
        seen = tr.seen[:, k] & tr.valid
        inside = seen & (np.abs(tr.d[:, k]) - tr.half_perp[:, k] < self.chw)
        rear_all = tr.s[:, k] - tr.half_par[:, k]
        ego_rear = ego_front - self.scene.ego.length
        for j, i in enumerate(self.idx):
            if not tr.seen[i, k + 1]:
                continue
            if not tr.seen[i, k]:  # enters the scene: from its log
                tr.set_state(i, k + 1, float(self.s_log[j, k + 1]), float(self.v_log[j, k + 1]))
                continue
            s, v = float(tr.s[i, k]), float(tr.v[i, k])
            front = s + tr.half_par[i, k]
            gap, v_lead = math.inf, 0.0
            if inside[i]:
                if ego_rear > front:
                    gap, v_lead = ego_rear - front, ego_v
                ahead = inside & (rear_all > front)
                ahead[i] = False
                for o in np.flatnonzero(ahead):
                    g = float(rear_all[o] - front)
                    if g < gap:
                        gap, v_lead = g, float(max(tr.v[o, k], 0.0))
            a_plan = (self.a_log[j, k] + p.k_s * (self.s_log[j, k] - s) + p.k_v * (self.v_log[j, k] - v))
            a_plan = min(max(a_plan, -p.b), p.a)
            a = a_plan
            if math.isfinite(gap):
                s_star = p.s0 + max(v * p.T + v * (v - v_lead) / (2 * math.sqrt(p.a * p.b)), 0.0)
                a = min(a, p.a * (1 - (s_star / max(gap, 1e-3)) ** 2))
            a = max(a, -p.b_max)
            v_new = max(v + a * dt, 0.0)
            tr.set_state(i, k + 1, s + 0.5 * (v + v_new) * dt, v_new)

    def trajectories(self) -> dict[str, dict[str, np.ndarray]]:
        """Simulated ``s`` and ``v`` (n_steps,) of each agent by instance token (NaN when unseen)."""
        tr = self.tracks
        out = {}
        for i in self.idx:
            s = np.where(tr.seen[i], tr.s[i], np.nan)
            v = np.where(tr.seen[i], tr.v[i], np.nan)
            out[tr.ids[i]] = {"s": s, "v": v}
        return out

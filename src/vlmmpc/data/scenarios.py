"""Scenario scripts of the synthetic dataset and the car-following law that drives its ego.

Everything here is one-dimensional along the road centreline of a scene (Frenet ``s``, lateral
``d`` left positive, yaw relative to the road heading): objects follow scripted trajectories,
the logged ego is *driven* by :func:`simulate_ego` — a constant-time-headway car-following law
with an engine lag whose parameters (``v_d``, ``h_d``, gains) are known per scenario cell and
recorded in the ground-truth sidecar, plus coloured acceleration noise. ``synthetic.py`` embeds
the result in a 2-D map and writes it in the nuScenes format.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from vlmmpc.types import EgoGeometry

DT = 0.01  # s, integration step of the generator (CAN ms_imu rate)

CELLS: list[tuple[bool, bool, bool]] = [(r, n, i) for r in (False, True) for n in (False, True)
                                        for i in (False, True)]

# (scenario, curved road) for the two scenes of each cell, in CELLS order
CELL_SCENARIOS: dict[tuple[bool, bool, bool], list[tuple[str, bool]]] = {
    (False, False, False): [("leader_brake_accel", False), ("cut_in", True)],
    (False, False, True): [("red_light", False), ("crossing_vehicle", False)],
    (False, True, False): [("stopped_vehicle", True), ("free_road", False)],
    (False, True, True): [("pedestrian_crossing", False), ("red_light", False)],
    (True, False, False): [("cut_out", False), ("leader_brake_accel", True)],
    (True, False, True): [("crossing_vehicle", False), ("red_light", False)],
    (True, True, False): [("stopped_vehicle", False), ("free_road", True)],
    (True, True, True): [("pedestrian_crossing", False), ("leader_green_light", False)],
}


@dataclass(frozen=True)
class LawParams:
    """Parameters of the logged driver's car-following law (ground truth).

    Free road: ``u = k_v (v_d - v)``. Behind a target at bumper gap ``g`` moving at ``v_t``:
    ``u = k_g (g - d0 - h_d v) + k_dv (v_t - v)``; the smaller of the two, clipped to
    ``[u_min, u_max]``. Plant ``ȧ = (u + w - a)/tau`` with ``w`` an Ornstein–Uhlenbeck noise of
    standard deviation ``noise_std`` (m/s²) and correlation time ``noise_tau`` (s).
    Units: m/s, s, m, 1/s, 1/s².
    """

    v_d: float
    h_d: float
    d0: float = 2.0
    k_v: float = 0.4
    k_g: float = 0.23
    k_dv: float = 0.7
    tau: float = 0.5
    u_min: float = -3.5
    u_max: float = 3.0
    noise_std: float = 0.15
    noise_tau: float = 1.0

    def as_dict(self) -> dict:
        return asdict(self)


def cell_law(cell: tuple[bool, bool, bool], noise: float) -> LawParams:
    """Known per-cell law: slower and longer headways in rain, at night, at intersections."""
    rain, night, inter = cell
    v_d = 12.0 - 2.0 * rain - 1.0 * night - 2.5 * inter
    h_d = 1.4 + 0.5 * rain + 0.3 * night + 0.2 * inter
    return LawParams(v_d=round(v_d, 3), h_d=round(h_d, 3), noise_std=0.15 * noise)


@dataclass
class ObjectScript:
    """An object's trajectory on the generator grid: s, d (m), yaw_rel (rad); ``visible`` mask."""

    key: str
    category: str
    length: float
    width: float
    height: float
    s: np.ndarray
    d: np.ndarray
    yaw_rel: np.ndarray
    attribute: str = "vehicle.moving"
    braking: np.ndarray | None = None


@dataclass
class Scenario:
    """One scene's script. Times are on the grid ``t`` (s); lengths in m."""

    name: str
    curved: bool
    t: np.ndarray
    ego_v0: float
    objects: list[ObjectScript] = field(default_factory=list)
    stop_line_s: float | None = None  # entry edge of the stop line, m
    red_until: float | None = None  # traffic light red until this time (s); None = green
    intersection: tuple[float, float] | None = None  # s range of the intersection road segment
    crosswalk_s: float | None = None
    parking_lot: bool = False
    phrases: list[str] = field(default_factory=list)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _integrate_speed(t: np.ndarray, s0: float, v: np.ndarray) -> np.ndarray:
    return s0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])


def _speed_profile(t: np.ndarray, knots: list[tuple[float, float]]) -> np.ndarray:
    """Piecewise-linear speed through (time, speed) knots, held beyond the ends."""
    kt, kv = zip(*knots)
    return np.interp(t, kt, kv)


def _vehicle(key: str, s: np.ndarray, d: np.ndarray | float, *, category: str = "vehicle.car",
             size: tuple[float, float, float] = (4.6, 1.9, 1.6), yaw_rel=None, attribute=None,
             t: np.ndarray | None = None) -> ObjectScript:
    d_arr = np.broadcast_to(np.asarray(d, dtype=float), s.shape).copy()
    if yaw_rel is None:
        ds = np.gradient(s)
        dd = np.gradient(d_arr)
        yaw_rel = np.where(np.abs(ds) + np.abs(dd) > 1e-6, np.arctan2(dd, np.maximum(ds, 1e-9)), 0.0)
        yaw_rel = np.where(ds < -1e-6, np.pi + 0 * yaw_rel, yaw_rel)
    yaw = np.broadcast_to(np.asarray(yaw_rel, dtype=float), s.shape).copy()
    braking = None
    if t is not None:
        v = np.gradient(s, t)
        braking = np.gradient(v, t) < -0.5
    moving = np.ptp(s) > 0.5 or np.ptp(d_arr) > 0.5
    attr = attribute or ("vehicle.moving" if moving else "vehicle.stopped")
    return ObjectScript(key=key, category=category, length=size[0], width=size[1], height=size[2],
                        s=s, d=d_arr, yaw_rel=yaw, attribute=attr, braking=braking)


def _parked(t: np.ndarray, positions: list[float], side: float = -3.7) -> list[ObjectScript]:
    return [_vehicle(f"parked{i}", np.full_like(t, p), side, attribute="vehicle.parked")
            for i, p in enumerate(positions)]


def make_scenario(kind: str, curved: bool, law: LawParams, rng: np.random.Generator,
                  duration: float = 20.0) -> Scenario:
    """The scripted world of one scene (see the module docstring for the kinds)."""
    t = np.arange(-1.0, duration + 1.0 + DT / 2, DT)
    j = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731  small random jitter
    sc = Scenario(name=kind, curved=curved, t=t, ego_v0=law.v_d * j(0.85, 1.0))
    eq_gap = lambda v: law.d0 + law.h_d * v  # noqa: E731
    ego = EgoGeometry()
    if kind in ("leader_brake_accel", "leader_green_light"):
        v1 = law.v_d * j(0.75, 0.88)
        sc.ego_v0 = v1
        low = 0.5 if kind == "leader_brake_accel" else 0.45 * v1
        tb = j(3.5, 5.0)
        v = _speed_profile(t, [(0, v1), (tb, v1), (tb + (v1 - low) / 2.5, low), (tb + 6.5, low),
                               (tb + 6.5 + (v1 - low) / 1.5, v1)])
        s0 = ego.rear_axle_to_front + eq_gap(v1) + 4.6 / 2 + j(0, 4)
        sc.objects.append(_vehicle("leader", _integrate_speed(t, s0, v), 0.0, t=t))
        sc.phrases = ["following a car", "leader brakes and accelerates"]
        if kind == "leader_green_light":
            sl = j(60, 70)
            sc.stop_line_s, sc.red_until, sc.intersection = sl, None, (sl + 3, sl + 25)
            sc.phrases = ["following a car", "green light", "cross intersection"]
    elif kind == "stopped_vehicle":
        s_truck = j(95, 110)
        truck = _vehicle("truck", np.full_like(t, s_truck), j(-0.3, 0.3), category="vehicle.truck",
                         size=(8.0, 2.5, 3.2), attribute="vehicle.stopped")
        sc.objects += [truck, *_parked(t, [s_truck - 40, s_truck - 25, s_truck + 15])]
        sc.phrases = ["stopped truck ahead", "parked cars"]
    elif kind == "cut_in":
        v_far = law.v_d * j(0.9, 0.95)
        far = _vehicle("far_leader", _integrate_speed(t, 60.0, np.full_like(t, v_far)), 0.0, t=t)
        tc = j(5.5, 7.0)
        v_in = law.v_d * j(0.7, 0.78)
        # about 20 m of bumper gap when the lane change starts: a tight but survivable cut-in
        s_in = _integrate_speed(t, 26.0 + (law.v_d - v_in) * tc, np.full_like(t, v_in))
        d_in = 3.5 * (1 - _smoothstep((t - tc) / 3.0))
        sc.objects += [far, _vehicle("cut_in", s_in, d_in, t=t)]
        sc.phrases = ["following a car", "car cuts in from the left"]
    elif kind == "cut_out":
        v1 = law.v_d * j(0.78, 0.85)
        sc.ego_v0 = v1
        s_lead = _integrate_speed(t, ego.rear_axle_to_front + eq_gap(v1) + 2.3, np.full_like(t, v1))
        tc = j(6.0, 7.5)
        d_lead = 3.5 * _smoothstep((t - tc) / 3.0)
        slow = _integrate_speed(t, 70.0, np.full_like(t, law.v_d * j(0.45, 0.55)))
        sc.objects += [_vehicle("leader", s_lead, d_lead, t=t),
                       _vehicle("slow_car", slow, 0.0, category="vehicle.truck",
                                size=(7.5, 2.4, 3.0), t=t)]
        sc.phrases = ["leader changes lanes", "slow truck ahead"]
    elif kind == "red_light":
        sl = j(50, 62)
        sc.stop_line_s, sc.red_until = sl, j(15.5, 17.5)
        sc.intersection = (sl + 3, sl + 25)
        sc.crosswalk_s = sl + 0.5
        sc.objects += _parked(t, [sl - 50, sl - 35])
        sc.phrases = ["red light", "wait at intersection", "parked cars"]
    elif kind == "crossing_vehicle":
        sx = j(95, 105)
        sc.intersection = (sx - 12, sx + 12)
        # arrives at the ego path roughly when the ego would: the ego has to yield
        t_arrive = sx / law.v_d - 1.0 + j(-0.5, 0.5)
        v_c = j(7.0, 9.0)
        c = np.clip(v_c * (t - t_arrive), -120.0, 120.0)  # from the right (d < 0) to the left
        car = _vehicle("crossing_car", np.full_like(t, sx), c, yaw_rel=np.full_like(t, np.pi / 2))
        sc.objects.append(car)
        sc.phrases = ["cross intersection", "car crossing from the right"]
    elif kind == "pedestrian_crossing":
        sx = j(65, 75)
        sc.intersection, sc.crosswalk_s = (sx - 3, sx + 20), sx - 1.0
        t0 = sx / law.v_d - 4.0 + j(-0.5, 0.5)
        v_p = j(1.2, 1.5)
        d_p = np.clip(-7.0 + v_p * (t - t0), -7.0, 9.0)
        ped = ObjectScript(key="pedestrian", category="human.pedestrian.adult", length=0.7,
                           width=0.7, height=1.75, s=np.full_like(t, sx + 1.0), d=d_p,
                           yaw_rel=np.full_like(t, np.pi / 2), attribute="pedestrian.moving")
        sc.objects.append(ped)
        sc.phrases = ["peds crossing crosswalk", "wait for pedestrian"]
    elif kind == "free_road":
        oncoming = _integrate_speed(t, 250.0, np.full_like(t, -j(9, 11)))
        sc.objects += [_vehicle("oncoming", oncoming, 3.5, yaw_rel=np.full_like(t, np.pi), t=t),
                       *_parked(t, [40.0, 55.0, 120.0])]
        sc.phrases = ["free road", "parked cars", "oncoming traffic"]
    else:
        raise ValueError(f"unknown scenario kind {kind!r}")
    return sc


def _perp_extent(ob: ObjectScript, k: int) -> tuple[float, float]:
    """Half extents (along path, across path) of the box at grid index k, m."""
    c, s = abs(np.cos(ob.yaw_rel[k])), abs(np.sin(ob.yaw_rel[k]))
    return 0.5 * (ob.length * c + ob.width * s), 0.5 * (ob.length * s + ob.width * c)


def simulate_ego(sc: Scenario, law: LawParams, rng: np.random.Generator, *,
                 corridor_half_width: float = 1.5, look_ahead: float = 4.0,
                 ego: EgoGeometry | None = None) -> dict[str, np.ndarray]:
    """Drive the logged ego through the script. Returns arrays on ``sc.t``: s, v, a, u, gap
    (bumper gap to the binding target, NaN when free) and the index of the target object
    (-1 free, -2 stop line)."""
    ego = ego or EgoGeometry()
    t = sc.t
    n = len(t)
    s = np.zeros(n)
    v = np.zeros(n)
    a = np.zeros(n)
    u_log = np.zeros(n)
    gap_log = np.full(n, np.nan)
    target = np.full(n, -1)
    v[0] = sc.ego_v0
    w = 0.0
    phi = np.exp(-DT / law.noise_tau)
    ad = np.exp(-DT / law.tau)
    obj_v = [np.gradient(ob.s, t) for ob in sc.objects]
    obj_dd = [np.gradient(ob.d, t) for ob in sc.objects]
    for k in range(n - 1):
        front = s[k] + ego.rear_axle_to_front
        u = law.k_v * (law.v_d - v[k])
        best_gap, best_idx = np.nan, -1
        for i, ob in enumerate(sc.objects):
            half_par, half_perp = _perp_extent(ob, k)
            gap = ob.s[k] - half_par - front
            if gap <= -half_par:
                continue
            crossing = abs(np.sin(ob.yaw_rel[k])) > np.sin(np.pi / 4)
            inside = abs(ob.d[k]) - half_perp < corridor_half_width
            if crossing and not inside:
                # predicted to enter within the look-ahead while moving towards the path
                fut = ob.d[k] + obj_dd[i][k] * np.linspace(0, look_ahead, 9)
                inside = bool(np.any(np.abs(fut) - half_perp < corridor_half_width)) and (
                    ob.d[k] * obj_dd[i][k] < 0)
            if not inside:
                continue
            vt = 0.0 if crossing else obj_v[i][k]
            uf = law.k_g * (gap - law.d0 - law.h_d * v[k]) + law.k_dv * (vt - v[k])
            if uf < u:
                u, best_gap, best_idx = uf, gap, i
        if sc.stop_line_s is not None and sc.red_until is not None and t[k] < sc.red_until:
            gap = sc.stop_line_s - front
            if gap > -0.5:
                uf = law.k_g * (gap - law.d0 - law.h_d * v[k]) + law.k_dv * (0.0 - v[k])
                if uf < u:
                    u, best_gap, best_idx = uf, gap, -2
        u = float(np.clip(u, law.u_min, law.u_max))
        if law.noise_std > 0:
            w = phi * w + np.sqrt(1 - phi**2) * law.noise_std * rng.standard_normal()
        uu = u + w
        u_log[k], gap_log[k], target[k] = u, best_gap, best_idx
        # exact ZOH step of s, v, a under the first-order lag
        a_next = uu + (a[k] - uu) * ad
        v_next = v[k] + uu * DT + (a[k] - uu) * law.tau * (1 - ad)
        s_next = s[k] + v[k] * DT + 0.5 * uu * DT**2 + (a[k] - uu) * law.tau * (
            DT - law.tau * (1 - ad))
        if v_next < 0:  # no reversing
            v_next, a_next = 0.0, max(a_next, 0.0)
            s_next = max(s_next, s[k])
        s[k + 1], v[k + 1], a[k + 1] = s_next, v_next, a_next
    u_log[-1], gap_log[-1], target[-1] = u_log[-2], gap_log[-2], target[-2]
    return {"s": s, "v": v, "a": a, "u": u_log, "gap": gap_log, "target": target}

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
CROSS_ARM = 45.0  # m: the crossing road of an intersection reaches this far either side
FOLLOWER_GAP = (5.0, 8.0)  # m: follower's front bumper to the ego's rear bumper

CELLS: list[tuple[bool, bool, bool]] = [(r, n, i) for r in (False, True) for n in (False, True)
                                        for i in (False, True)]

# Scenario kinds, by where they happen. Every kind in MOVING_LEADER has a moving vehicle ahead
# in the ego's lane that the ego follows (car-following PET is defined).
ROAD_KINDS = ("leader_brake_accel", "cut_in", "cut_out", "follower", "stopped_vehicle", "free_road")
INTERSECTION_KINDS = ("leader_green_light", "red_light_queue", "red_light", "crossing_vehicle",
                      "late_crossing", "pedestrian_crossing")
KINDS = ROAD_KINDS + INTERSECTION_KINDS
MOVING_LEADER = frozenset({"leader_brake_accel", "cut_in", "cut_out", "follower",
                           "leader_green_light", "red_light_queue"})
CURVABLE = frozenset({"leader_brake_accel", "cut_in", "follower", "stopped_vehicle", "free_road"})
PARKING_LOT_KINDS = frozenset({"free_road", "stopped_vehicle", "leader_brake_accel", "follower"})


@dataclass(frozen=True)
class SceneSpec:
    """What one synthetic scene is: its cell (rain, night, intersection), scenario kind, road
    shape (``curved``: an S-bend, ``turn`` = +1 left first, -1 right first) and extras."""

    cell: tuple[bool, bool, bool]
    kind: str
    curved: bool = False
    turn: int = 1
    parking_lot: bool = False
    after_rain: bool = False


def _spec(cell: str, kind: str, **kw) -> SceneSpec:
    return SceneSpec(cell=tuple(c != "-" for c in cell), kind=kind, **kw)  # type: ignore[arg-type]


# The default set (`vlmmpc synth`, 16 scenes): two per cell in CELLS order, every cell with a
# moving leader, and each special case at least once. Positions 0, 2 and 5 (scene-0061 car
# following, scene-0553 red light, scene-0796 free road) are what other tests rely on.
DEFAULT_SET: list[SceneSpec] = [
    _spec("---", "leader_brake_accel"),
    _spec("---", "cut_in", curved=True),
    _spec("--i", "red_light"),
    _spec("--i", "leader_green_light"),
    _spec("-n-", "follower", turn=-1),
    _spec("-n-", "free_road", parking_lot=True, after_rain=True),
    _spec("-ni", "pedestrian_crossing"),
    _spec("-ni", "red_light_queue"),
    _spec("r--", "cut_out"),
    _spec("r--", "leader_brake_accel", curved=True),
    _spec("r-i", "late_crossing"),
    _spec("r-i", "red_light_queue"),
    _spec("rn-", "stopped_vehicle", curved=True, turn=-1),
    _spec("rn-", "follower", curved=True),
    _spec("rni", "crossing_vehicle"),
    _spec("rni", "leader_green_light"),
]

# (scenario, curved road) of the default set's two scenes per cell, in CELLS order
CELL_SCENARIOS: dict[tuple[bool, bool, bool], list[tuple[str, bool]]] = {
    c: [(s.kind, s.curved) for s in DEFAULT_SET if s.cell == c] for c in CELLS}

CELL_KEYS = {c: ("r" if c[0] else "-") + ("n" if c[1] else "-") + ("i" if c[2] else "-")
             for c in CELLS}


@dataclass(frozen=True)
class SynthMix:
    """Cell and scenario mix of a large synthetic set.

    ``cells``: relative weight per cell key (``"---"`` clear day road … ``"rni"`` rain, night,
    intersection; missing keys weigh 0). ``scenarios``: relative weight per kind; a cell draws
    from the kinds that fit it (ROAD_KINDS off intersections, INTERSECTION_KINDS on them).
    ``parking_lot``: fraction of the road scenes of a parking-lot kind placed beside a parking lot;
    ``curved``: fraction of curvable scenes on an S-bend. Counts are allotted by largest
    remainder (exact, not sampled): at N scenes a cell of weight w gets round(w/Σw · N).
    ``default_prefix``: the first scenes are DEFAULT_SET (so any N contains the default set).
    """

    cells: dict = field(default_factory=lambda: {k: 1.0 for k in CELL_KEYS.values()})
    scenarios: dict = field(default_factory=lambda: {
        "leader_brake_accel": 3.0, "cut_in": 1.5, "cut_out": 1.5, "follower": 2.0,
        "stopped_vehicle": 1.0, "free_road": 1.0,
        "leader_green_light": 3.0, "red_light_queue": 2.0, "red_light": 1.0,
        "crossing_vehicle": 1.0, "late_crossing": 1.0, "pedestrian_crossing": 1.0})
    parking_lot: float = 0.15
    curved: float = 0.3
    default_prefix: bool = True

    @classmethod
    def from_dict(cls, data: dict | None) -> "SynthMix":
        """A mix from a mapping (e.g. YAML): ``cells``/``scenarios`` replace the default weights
        wholesale; ``parking_lot``, ``curved``, ``default_prefix`` as in the class."""
        data = dict(data or {})
        bad = set(data) - {"cells", "scenarios", "parking_lot", "curved", "default_prefix"}
        if bad:
            raise ValueError(f"unknown mix key(s) {sorted(bad)}: use cells, scenarios, parking_lot, "
                             f"curved, default_prefix")
        base = cls()
        mix = cls(cells={str(k): float(v) for k, v in (data.get("cells") or base.cells).items()},
                  scenarios={str(k): float(v) for k, v in (data.get("scenarios") or base.scenarios).items()},
                  parking_lot=float(data.get("parking_lot", base.parking_lot)),
                  curved=float(data.get("curved", base.curved)),
                  default_prefix=bool(data.get("default_prefix", base.default_prefix)))
        mix.validate()
        return mix

    @staticmethod
    def parse_weights(text: str) -> dict:
        """``"rni=2,---=1"`` → ``{"rni": 2.0, "---": 1.0}`` (the CLI's weight lists)."""
        out = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, val = part.partition("=")
            try:
                out[key.strip()] = float(val) if sep else 1.0
            except ValueError:
                raise ValueError(f"bad weight {part!r}: write key=number") from None
        return out

    def validate(self) -> None:
        """Raise ValueError on unknown keys, negative weights or a cell nothing can fill."""
        bad = set(self.cells) - set(CELL_KEYS.values())
        if bad:
            raise ValueError(f"unknown cell key(s) {sorted(bad)}: use {sorted(CELL_KEYS.values())} "
                            f"(r = rain, n = night, i = intersection, - = not)")
        bad = set(self.scenarios) - set(KINDS)
        if bad:
            raise ValueError(f"unknown scenario kind(s) {sorted(bad)}: use {list(KINDS)}")
        if any(float(w) < 0 for w in [*self.cells.values(), *self.scenarios.values()]):
            raise ValueError("mix weights must be >= 0")
        if sum(float(w) for w in self.cells.values()) <= 0:
            raise ValueError("the cell mix has no positive weight")
        for c, key in CELL_KEYS.items():
            kinds = INTERSECTION_KINDS if c[2] else ROAD_KINDS
            if float(self.cells.get(key, 0)) > 0 and not any(
                    float(self.scenarios.get(k, 0)) > 0 for k in kinds):
                raise ValueError(f"cell {key!r} has weight but none of its scenario kinds "
                                f"{list(kinds)} has")
        if not (0 <= self.parking_lot <= 1 and 0 <= self.curved <= 1):
            raise ValueError("parking_lot and curved are fractions in [0, 1]")


def _largest_remainder(weights: dict, n: int) -> dict:
    """Integer counts summing to n, proportional to weights (ties broken by key order)."""
    keys = [k for k in weights if float(weights[k]) > 0]
    total = sum(float(weights[k]) for k in keys)
    if n <= 0 or not keys:
        return {k: 0 for k in keys}
    exact = {k: float(weights[k]) / total * n for k in keys}
    out = {k: int(np.floor(exact[k])) for k in keys}
    rest = n - sum(out.values())
    order = sorted(keys, key=lambda k: (-(exact[k] - out[k]), keys.index(k)))
    for k in order[:rest]:
        out[k] += 1
    return out


def plan_scenes(n: int, seed: int, mix: SynthMix | None = None) -> list[SceneSpec]:
    """The specs of an ``n``-scene set: DEFAULT_SET first (when ``mix.default_prefix``), the
    rest allotted to cells and kinds by the mix, in a seeded order. Deterministic per seed."""
    mix = mix or SynthMix()
    mix.validate()
    out = list(DEFAULT_SET[:n]) if mix.default_prefix else []
    m = n - len(out)
    if m <= 0:
        return out
    rng = np.random.default_rng([seed, 0x5C41E])
    per_cell = _largest_remainder({c: mix.cells.get(CELL_KEYS[c], 0.0) for c in CELLS}, m)
    extra: list[SceneSpec] = []
    for c in CELLS:
        kinds = INTERSECTION_KINDS if c[2] else ROAD_KINDS
        counts = _largest_remainder({k: mix.scenarios.get(k, 0.0) for k in kinds}, per_cell.get(c, 0))
        for kind, cnt in counts.items():
            for _ in range(cnt):
                curved = kind in CURVABLE and bool(rng.random() < mix.curved)
                lot = (not c[2]) and kind in PARKING_LOT_KINDS and bool(rng.random() < mix.parking_lot)
                extra.append(SceneSpec(cell=c, kind=kind, curved=curved,
                                       turn=1 if rng.random() < 0.5 else -1, parking_lot=lot,
                                       after_rain=(not c[0]) and bool(rng.random() < 0.1)))
    order = rng.permutation(len(extra))
    return out + [extra[j] for j in order]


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
    max_abs_d: float | None = None  # m: annotated (visible) only while |d| is at most this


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
    follower: bool = False  # a same-lane car behind the ego, attached by attach_follower()
    queue: tuple | None = None  # red_light_queue: the leader's (s0, v1, t_b, t_stop, go_delay, t_acc)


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


def _queue_leader(t: np.ndarray, q: tuple, red_until: float) -> ObjectScript:
    s0, v1, t_b, t_stop, go_delay, t_acc = q
    t_go = red_until + go_delay
    v = _speed_profile(t, [(0, v1), (t_b, v1), (t_stop, 0.0), (t_go, 0.0), (t_go + t_acc, v1)])
    return _vehicle("leader", _integrate_speed(t, s0, v), 0.0, t=t)


def drive(kind: str, curved: bool, law: LawParams, rng: np.random.Generator,
          duration: float = 20.0) -> tuple[Scenario, dict[str, np.ndarray]]:
    """Script a scene and drive its logged ego: :func:`make_scenario`, :func:`simulate_ego`, the
    follower (:func:`attach_follower`); a red-light queue keeps the light red until the queued
    ego has stopped for 1.5 s (its car-following law creeps up slowly on the stopped leader)."""
    sc = make_scenario(kind, curved, law, rng, duration)
    state = rng.bit_generator.state
    sim = simulate_ego(sc, law, rng)
    if sc.queue is not None and sc.red_until is not None:
        stopped = (sc.t > sc.queue[3]) & (sim["v"] < 0.3)
        t_es = float(sc.t[np.argmax(stopped)]) if stopped.any() else sc.red_until
        if t_es + 1.5 > sc.red_until:
            sc.red_until = min(t_es + 1.5, duration - 4.0)
            sc.objects[[o.key for o in sc.objects].index("leader")] = _queue_leader(
                sc.t, sc.queue, sc.red_until)
            rng.bit_generator.state = state
            sim = simulate_ego(sc, law, rng)
    attach_follower(sc, sim, rng)
    return sc, sim


def make_scenario(kind: str, curved: bool, law: LawParams, rng: np.random.Generator,
                  duration: float = 20.0) -> Scenario:
    """The scripted world of one scene. Kinds (KINDS): on a road — ``leader_brake_accel`` (the
    leader brakes to ~0.5 m/s and accelerates again), ``cut_in``, ``cut_out`` (the leader leaves,
    a slow truck ahead), ``follower`` (a leader ahead and a car close behind, see
    :func:`attach_follower`), ``stopped_vehicle`` (a stopped truck in the lane), ``free_road``;
    at an intersection — ``leader_green_light``, ``red_light_queue`` (the leader stops at the red
    light, the ego queues behind it), ``red_light`` (the ego first at the line),
    ``crossing_vehicle`` (a car crossing ahead in good time), ``late_crossing`` (one entering the
    path late: see the branch), ``pedestrian_crossing``. Use :func:`drive` to also drive the ego."""
    t = np.arange(-1.0, duration + 1.0 + DT / 2, DT)
    j = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731  small random jitter
    sc = Scenario(name=kind, curved=curved, t=t, ego_v0=law.v_d * j(0.85, 1.0))
    eq_gap = lambda v: law.d0 + law.h_d * v  # noqa: E731
    ego = EgoGeometry()
    if kind in ("leader_brake_accel", "leader_green_light", "follower"):
        v1 = law.v_d * j(0.75, 0.88)
        sc.ego_v0 = v1
        low = {"leader_brake_accel": 0.5, "leader_green_light": 0.45 * v1,
               "follower": j(0.4, 0.6) * v1}[kind]
        tb = j(3.5, 5.0)
        v = _speed_profile(t, [(0, v1), (tb, v1), (tb + (v1 - low) / 2.5, low), (tb + 6.5, low),
                               (tb + 6.5 + (v1 - low) / 1.5, v1)])
        s0 = ego.rear_axle_to_front + eq_gap(v1) + 4.6 / 2 + j(0, 4)
        sc.objects.append(_vehicle("leader", _integrate_speed(t, s0, v), 0.0, t=t))
        sc.phrases = ["following a car", "leader brakes and accelerates"]
        if kind == "follower":
            sc.follower = True
            sc.phrases = ["following a car", "car close behind"]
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
        c = np.clip(v_c * (t - t_arrive), -CROSS_ARM, CROSS_ARM)  # from the right (d < 0) to the left
        car = _vehicle("crossing_car", np.full_like(t, sx), c, yaw_rel=np.full_like(t, np.pi / 2))
        car.max_abs_d = CROSS_ARM - 3.0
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
    elif kind == "red_light_queue":
        # the leader stops at the red light, the ego queues behind it; both move off on green
        v1 = law.v_d * j(0.8, 0.9)
        sc.ego_v0 = v1
        sl = j(50, 60)
        s0 = ego.rear_axle_to_front + eq_gap(v1) + 4.6 / 2 + j(0, 3)
        b = j(1.8, 2.4)
        s_stop = sl - j(0.5, 1.5) - 4.6 / 2
        # the grid (and the integration from s0) starts at t = -1
        t_b = max((s_stop - v1**2 / (2 * b) - s0) / v1 - 1.0, 0.5)
        t_stop = t_b + v1 / b
        sc.stop_line_s, sc.red_until = sl, t_stop + j(7.5, 9.0)
        go_delay, t_acc = j(0.8, 1.5), v1 / j(1.3, 1.8)
        sc.queue = (s0, v1, t_b, t_stop, go_delay, t_acc)
        sc.objects.append(_queue_leader(t, sc.queue, sc.red_until))
        sc.intersection, sc.crosswalk_s = (sl + 3, sl + 25), sl + 0.5
        sc.objects += _parked(t, [sl - 40, sl - 25])
        sc.phrases = ["following a car", "red light", "wait behind car at intersection"]
    elif kind == "late_crossing":
        # A crossing car that enters the ego's path late: a yield look-ahead of 2 s picks it up
        # only when its crossing point is ~1.6 s (about 12 m at 7.5 m/s) ahead of the ego's front
        # bumper, closer than the ~v/|u_min| + τ + 0.5 s the ego needs to stop; a look-ahead of
        # at least that stopping time picks it up ~8 m earlier. The ego cruises at v0 up to then.
        v0 = law.v_d * j(0.97, 1.0)
        sc.ego_v0 = v0
        t2 = j(4.0, 6.0)  # when the car is 2.0 s from entering the ego corridor
        d2 = v0 * j(1.45, 1.6)  # front bumper to the car's near side at t2, m
        car_w, car_l = 1.9, 4.6
        # the grid starts at t = -1 with the ego's rear axle at s = 0
        sx = car_w / 2 + ego.rear_axle_to_front + v0 * (t2 + 1.0) + d2
        sc.intersection = (sx - 12, sx + 12)
        v_c = j(6.0, 8.0)
        t_c = t2 + 2.0  # enters the corridor (|d| - l/2 < 1.5 m) at t_c
        d_enter = -(1.5 + car_l / 2)
        c = np.clip(d_enter + v_c * (t - t_c), -CROSS_ARM, CROSS_ARM)
        car = _vehicle("crossing_car", np.full_like(t, sx), c, yaw_rel=np.full_like(t, np.pi / 2),
                       size=(car_l, car_w, 1.6))
        car.max_abs_d = CROSS_ARM - 3.0
        sc.objects.append(car)
        sc.phrases = ["cross intersection", "car crossing late from the right"]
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


def attach_follower(sc: Scenario, sim: dict[str, np.ndarray], rng: np.random.Generator, *,
                    ego: EgoGeometry | None = None) -> ObjectScript | None:
    """Add the same-lane follower of ``sc`` (if it has one) behind the logged ego ``sim``.

    Its front bumper keeps 5–8 m to the ego's rear bumper: ``5.4 + 0.15 v`` (about 0.7 s of
    time headway at 8 m/s) plus a slow wander, clipped to [5.2, 7.8] m, so it brakes and accelerates with the ego like the
    same-lane followers of real logs — and, replayed, drives into a simulated ego slower than
    the logged one. Returns the object (also appended to ``sc.objects``)."""
    if not sc.follower:
        return None
    ego = ego or EgoGeometry()
    t = sc.t
    size = (4.5, 1.85, 1.5)
    ph, per = float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(8.0, 14.0))
    wander = 0.3 * np.sin(2 * np.pi * t / per + ph)
    raw = 5.4 + 0.15 * sim["v"] + wander
    # smooth (2 s moving average) so the follower's speed has no kinks, then clip to the band
    k = int(round(2.0 / DT))
    pad = np.pad(raw, (k, k), mode="edge")
    gap = np.clip(np.convolve(pad, np.ones(2 * k + 1) / (2 * k + 1), mode="same")[k:-k], 5.2, 7.8)
    rear = sim["s"] - (ego.length - ego.rear_axle_to_front)
    s_f = rear - gap - size[0] / 2
    ob = _vehicle("follower", s_f, float(rng.uniform(-0.15, 0.15)), size=size, t=t)
    sc.objects.append(ob)
    return ob

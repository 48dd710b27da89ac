"""Shared vocabulary of every layer: scenes, tracks, stop lines and the Frenet path.

Units are SI throughout (m, s, m/s, m/s², rad). Time ``t`` is scene time in seconds from the
first keyframe. Arrays are ``numpy.ndarray`` of float64 unless said otherwise; shapes are given
as ``(T,)`` for one value per keyframe, ``(K,)`` for one value per observation of a track.

The dataclasses are frozen: a :class:`Scene` is a value that the simulator, the controllers and
the metrics read but never modify. ``eq=False`` where arrays are held (array equality is not a
bool); compare with :func:`numpy.array_equal` on the fields you care about.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np

VEHICLE_PREFIX = "vehicle."
PEDESTRIAN_PREFIX = "human.pedestrian."


@dataclass(frozen=True)
class SceneTags:
    """Scenario tags of a scene.

    ``rain``, ``night`` and ``parking_lot`` come from the scene description (``"after rain"``
    is not rain); ``intersection`` from the map (a ``road_segment`` with ``is_intersection``
    under the ego path) or the description. ``(rain, night, intersection)`` is the scenario
    cell of the paper's TABLES 2 and 4-8.
    """

    rain: bool = False
    night: bool = False
    intersection: bool = False
    parking_lot: bool = False

    @property
    def cell(self) -> tuple[bool, bool, bool]:
        """The scenario cell ``(rain, night, intersection)``."""
        return (self.rain, self.night, self.intersection)

    def as_dict(self) -> dict[str, bool]:
        return {"rain": self.rain, "night": self.night, "intersection": self.intersection,
                "parking_lot": self.parking_lot}


@dataclass(frozen=True, eq=False)
class FrenetPath:
    """A smoothed polyline in the global frame with its arc length.

    ``xy``: vertices, shape (M, 2), m. ``s``: arc length at each vertex, shape (M,), starting at
    0 and strictly increasing. Points are projected on the segment nearest to them; beyond the
    ends the first/last segment is extended, so ``s`` may be negative or exceed the length.
    ``d`` is the signed lateral offset, left of the direction of travel positive.
    """

    xy: np.ndarray
    s: np.ndarray

    @property
    def length(self) -> float:
        """Total arc length, m."""
        return float(self.s[-1])

    @cached_property
    def _seg(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self.xy[:-1]
        ab = self.xy[1:] - a
        ln = np.hypot(ab[:, 0], ab[:, 1])
        return a, ab, ln

    @cached_property
    def headings(self) -> np.ndarray:
        """Heading of each segment, shape (M-1,), rad (atan2 convention, x east, y north)."""
        _, ab, _ = self._seg
        return np.arctan2(ab[:, 1], ab[:, 0])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project global points, shape (P, 2), onto the path. Returns ``(s, d)``, each (P,)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        a, ab, ln = self._seg
        rel = p[:, None, :] - a[None, :, :]  # (P, M-1, 2)
        u = np.einsum("pmk,mk->pm", rel, ab) / (ln**2)[None, :]
        # nearest segment by distance to its clamped foot point
        foot = a[None, :, :] + np.clip(u, 0.0, 1.0)[..., None] * ab[None, :, :]
        k = np.argmin(np.sum((p[:, None, :] - foot) ** 2, axis=2), axis=1)
        idx = np.arange(p.shape[0])
        uk = np.clip(u[idx, k], 0.0, 1.0)
        # beyond the ends the first/last segment is extended
        first, last = k == 0, k == len(ln) - 1
        uk = np.where(first & (u[idx, k] < 0), u[idx, k], uk)
        uk = np.where(last & (u[idx, k] > 1), u[idx, k], uk)
        s = self.s[k] + uk * ln[k]
        d = (ab[k, 0] * rel[idx, k, 1] - ab[k, 1] * rel[idx, k, 0]) / ln[k]
        return s, d

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """Global position at arc length ``s`` (scalar or (P,)), shape (P, 2); extrapolates."""
        s_arr = np.atleast_1d(np.asarray(s, dtype=float))
        k = np.clip(np.searchsorted(self.s, s_arr, side="right") - 1, 0, len(self.s) - 2)
        a, ab, ln = self._seg
        u = (s_arr - self.s[k]) / ln[k]
        return a[k] + u[:, None] * ab[k]

    def heading_at(self, s: np.ndarray | float) -> np.ndarray:
        """Path heading at arc length ``s``, shape (P,), rad."""
        s_arr = np.atleast_1d(np.asarray(s, dtype=float))
        k = np.clip(np.searchsorted(self.s, s_arr, side="right") - 1, 0, len(self.s) - 2)
        return self.headings[k]


@dataclass(frozen=True, eq=False)
class ObstacleTrack:
    """One tracked object (an annotation instance) projected on the ego path.

    ``t``: observation times, shape (K,), s (scene time), increasing. ``s``: along-path position
    of the box centre, m. ``d``: lateral offset of the centre, m, left positive. ``v``: along-path
    speed from this object's own track (never differenced across objects), m/s. ``yaw_rel``:
    heading relative to the path heading at ``s``, rad in (-π, π]. ``x``, ``y``: box centre in
    the global frame, m. ``length``/``width``: box size, m (``sample_annotation.size`` is
    [width, length, height]).
    """

    instance_token: str
    category: str
    length: float
    width: float
    t: np.ndarray
    s: np.ndarray
    d: np.ndarray
    v: np.ndarray
    yaw_rel: np.ndarray
    x: np.ndarray
    y: np.ndarray

    @property
    def is_vehicle(self) -> bool:
        return self.category.startswith(VEHICLE_PREFIX)

    @property
    def is_pedestrian(self) -> bool:
        return self.category.startswith(PEDESTRIAN_PREFIX)

    def observed_at(self, t: float) -> bool:
        """Whether ``t`` lies within the observed interval ``[t[0], t[-1]]``."""
        return bool(self.t[0] - 1e-9 <= t <= self.t[-1] + 1e-9)

    def state_at(self, t: float) -> tuple[float, float, float, float]:
        """``(s, d, v, yaw_rel)`` linearly interpolated at time ``t`` (clamped at the ends)."""
        if len(self.t) == 1:
            return float(self.s[0]), float(self.d[0]), float(self.v[0]), float(self.yaw_rel[0])
        yaw = np.unwrap(self.yaw_rel)
        out = [float(np.interp(t, self.t, arr)) for arr in (self.s, self.d, self.v, yaw)]
        out[3] = float((out[3] + np.pi) % (2 * np.pi) - np.pi)
        return out[0], out[1], out[2], out[3]


StopLineType = Literal["PED_CROSSING", "TURN_STOP", "TRAFFIC_LIGHT", "STOP_SIGN", "YIELD"]


@dataclass(frozen=True)
class StopLine:
    """A stop line crossed by the ego path.

    ``s``: along-path position of its entry edge, m (where the MPC must stop while it binds).
    ``bind_start``/``bind_end``: scene-time interval, s, during which it acts as a stationary
    obstacle (``None`` when it never binds: the logged driver did not stop at it). ``bind_end``
    is the time the logged driver moved off. ``s_overrun``: the front bumper crossing it while the
    line binds is an overrun, m — the polygon's exit edge, or where the logged driver stopped if
    that was further (the binding rule counted that stop as a stop *at* the line, so the log never
    overruns its own stop); ``None``: ``s``.
    """

    token: str
    s: float
    stop_line_type: str
    bind_start: float | None = None
    bind_end: float | None = None
    s_overrun: float | None = None

    @property
    def overrun_s(self) -> float:
        """Where crossing the line while it binds is an overrun, m (``s_overrun`` or ``s``)."""
        return float(self.s if self.s_overrun is None else self.s_overrun)

    @property
    def binds(self) -> bool:
        return self.bind_start is not None

    def binding_at(self, t: float) -> bool:
        return (self.bind_start is not None and self.bind_end is not None
                and self.bind_start <= t < self.bind_end)


@dataclass(frozen=True)
class EgoGeometry:
    """Ego box relative to its pose origin (the rear axle), m.

    ``length``: bumper to bumper. ``rear_axle_to_front``: from the pose origin forward to the
    front bumper (so the front bumper is at ``s + rear_axle_to_front``).
    """

    length: float = 4.8
    rear_axle_to_front: float = 3.8
    width: float = 1.9


@dataclass(frozen=True, eq=False)
class Scene:
    """A ~20 s log replayed longitudinally along the logged ego path.

    Per keyframe, shape (T,): ``t`` scene time (s, 0 at the first keyframe), ``timestamps_us``
    (int64, nuScenes µs), ``ego_x``/``ego_y`` rear-axle pose (m, global), ``ego_yaw`` (rad),
    ``ego_s``/``ego_d`` Frenet projection of the pose on ``path`` (m), ``ego_v`` (m/s) and
    ``ego_a`` (m/s²) from the CAN bus when present, else a Savitzky–Golay fit of s(t)
    (``speed_source`` says which). ``leader_tokens``: the preceding vehicle of the *logged*
    ego at each keyframe (``None`` where none), ``leader_gap``: its bumper-to-bumper gap (m, NaN
    where none). ``images``: CAM_FRONT file per keyframe (``None`` where missing).

    ``authors_front_xy``: only for the authors' CSV scenes — the global centre (m) of the
    vehicle the authors flagged as the front vehicle (``front_vehicle == 1`` in
    ``vehs_trj2.csv``; the nearest where several are flagged) at each keyframe, shape (T, 2),
    NaN where none; ``None`` for every other source. The logged drive's ``pet_paper`` uses it
    so that it reproduces the authors' number (SPEC §7, §8). ``data_notes``: problems of the
    data a user must hear about (no tags, no camera image, one image for every keyframe...);
    the run prints them, and writes them to the manifest and the report.
    """

    token: str
    name: str
    location: str
    description: str
    tags: SceneTags
    t: np.ndarray
    timestamps_us: np.ndarray
    ego_x: np.ndarray
    ego_y: np.ndarray
    ego_yaw: np.ndarray
    path: FrenetPath
    ego_s: np.ndarray
    ego_d: np.ndarray
    ego_v: np.ndarray
    ego_a: np.ndarray
    speed_source: str
    obstacles: tuple[ObstacleTrack, ...]
    stop_lines: tuple[StopLine, ...]
    images: tuple[str | None, ...]
    leader_tokens: tuple[str | None, ...]
    leader_gap: np.ndarray
    ego: EgoGeometry = field(default_factory=EgoGeometry)
    source: str = "nuscenes"
    authors_front_xy: np.ndarray | None = None
    data_notes: tuple[str, ...] = ()

    @property
    def duration(self) -> float:
        """Time from the first to the last keyframe, s."""
        return float(self.t[-1] - self.t[0])

    @property
    def n_keyframes(self) -> int:
        return int(len(self.t))

    @property
    def leader_ids(self) -> list[str]:
        """Distinct preceding vehicles of the logged ego, in order of first appearance."""
        seen: list[str] = []
        for tok in self.leader_tokens:
            if tok is not None and tok not in seen:
                seen.append(tok)
        return seen

    def __repr__(self) -> str:  # the arrays would flood a notebook
        return (f"Scene({self.name!r}, {self.location}, {self.duration:.1f} s, {self.n_keyframes} keyframes, "
                f"{len(self.obstacles)} objects, {len(self.stop_lines)} stop lines, tags={self.tags.cell}, "
                f"speed from {self.speed_source}, source={self.source!r}"
                + (f", {len(self.data_notes)} data note(s)" if self.data_notes else "") + ")")

    def obstacle(self, instance_token: str) -> ObstacleTrack:
        for ob in self.obstacles:
            if ob.instance_token == instance_token:
                return ob
        raise KeyError(f"scene {self.name} has no obstacle {instance_token!r}")


class InvalidParamsError(ValueError):
    """Driving parameters outside their bounds (SPEC §4); never passed to the solver."""


class _Required:
    """The default of a :class:`DrivingParams` field that must be given (after ``Q``, which
    has one); a missing one is a TypeError naming it."""

    def __repr__(self) -> str:
        return "<required>"


_REQUIRED: float = _Required()  # type: ignore[assignment]


@dataclass(frozen=True)
class DrivingParams:
    """The six MPC parameters θ = [N, Q, R, Q_h, v_d, h_d] (paper eq. 6).

    ``N``: horizon, steps of Δt^l (integer). ``Q``: speed-tracking weight (the paper fixes it
    at 1, the default). ``R``: input weight. ``Q_h``: headway weight. ``v_d``: desired speed,
    m/s. ``h_d``: desired time headway, s. Bounds (SPEC §4): N ∈ [5, 30], Q > 0, R ∈ (0, 10],
    Q_h ∈ [0, 10], v_d ∈ [0, v_max], h_d ∈ [0.5, 5].

    Positional order is the paper's, ``DrivingParams(9, 1.0, 1.68, 2.75, 6.44, 2.6)``; by
    keyword Q may be left out: ``DrivingParams(N=9, R=1.68, Q_h=2.75, v_d=6.44, h_d=2.6)``.
    Every other field is required (a TypeError names the missing ones).
    """

    N: int
    Q: float = 1.0
    R: float = _REQUIRED
    Q_h: float = _REQUIRED
    v_d: float = _REQUIRED
    h_d: float = _REQUIRED

    def __post_init__(self) -> None:
        missing = [k for k in ("R", "Q_h", "v_d", "h_d") if isinstance(getattr(self, k), _Required)]
        if missing:
            raise TypeError(f"DrivingParams: missing required argument(s) {', '.join(missing)} "
                            f"(only Q has a default, 1)")

    FIELDS = ("N", "Q", "R", "Q_h", "v_d", "h_d")

    def as_list(self) -> list[float]:
        return [self.N, self.Q, self.R, self.Q_h, self.v_d, self.h_d]

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.FIELDS}

    def problems(self, v_max: float = 20.0) -> list[str]:
        """Human-readable bound violations (empty when valid)."""
        out = []
        if not (isinstance(self.N, (int, np.integer)) and not isinstance(self.N, bool)):
            out.append(f"N must be an integer, got {self.N!r}")
        elif not 5 <= self.N <= 30:
            out.append(f"N must be in [5, 30], got {self.N}")
        checks = [("Q", self.Q, lambda x: x > 0, "> 0"), ("R", self.R, lambda x: 0 < x <= 10, "in (0, 10]"),
                  ("Q_h", self.Q_h, lambda x: 0 <= x <= 10, "in [0, 10]"),
                  ("v_d", self.v_d, lambda x: 0 <= x <= v_max, f"in [0, {v_max:g}]"),
                  ("h_d", self.h_d, lambda x: 0.5 <= x <= 5, "in [0.5, 5]")]
        for name, val, ok, desc in checks:
            try:
                fv = float(val)
            except OverflowError:  # an int beyond float range
                out.append(f"{name} must be a finite number, got an integer of {int(val).bit_length()} bits")
                continue
            except (TypeError, ValueError):
                out.append(f"{name} must be a number, got {val!r}")
                continue
            if not np.isfinite(fv) or not ok(fv):
                out.append(f"{name} must be {desc}, got {val!r}")
        return out

    def validated(self, v_max: float = 20.0) -> "DrivingParams":
        """Self, or :class:`InvalidParamsError` listing every violated bound."""
        probs = self.problems(v_max)
        if probs:
            raise InvalidParamsError("invalid driving parameters: " + "; ".join(probs))
        return self

    @classmethod
    def from_list(cls, values) -> "DrivingParams":
        v = list(values)
        if len(v) != 6:
            raise InvalidParamsError(f"expected 6 values [N, Q, R, Q_h, v_d, h_d], got {len(v)}")
        n = v[0]
        if isinstance(n, float) and n.is_integer():
            n = int(n)
        return cls(N=n, Q=float(v[1]), R=float(v[2]), Q_h=float(v[3]), v_d=float(v[4]), h_d=float(v[5]))

"""Contacts between the ego and tracked road users (SPEC §2), on oriented 2-D boxes.

A *contact* is an overlap of the ego's box and an object's box (5-DoF: centre x, y, length,
width, yaw — as waymax's overlap metric). The ego box is placed on the path: its centre at
``s + rear_axle_to_front − length/2`` along the path, its heading the path heading there, its
size from :class:`~vlmmpc.types.EgoGeometry`. The object box is the annotation's (size and
yaw, interpolated to the control rate). Frenet bands alone are too coarse: they flag a car
passing 0.35 m to the side.

Each contact *event* (a contiguous stretch of overlap with one object) is classified at its
onset (bisected between the control steps, the states interpolated: the class does not depend on
how deep into the contact the next step falls), following nuPlan's ``no_ego_at_fault_collisions``
metric:

===================  ==========================================================  ========
class                rule (checked in this order)                                at fault
===================  ==========================================================  ========
``stopped_ego``      ego speed < 0.05 m/s (unless the ego creeps — faster than    no
                     1 mm/s — into a stopped object: then ``stopped_track``)
``stopped_track``    the object's speed < 0.05 m/s                               yes
``active_rear``      the object is behind the ego (its centre more than 150° off  no
                     the ego heading, seen from the rear axle): hit from behind
``active_front``     the ego's front edge intersects the object's box            yes
``active_lateral``   anything else: the object came in from the side             no
===================  ==========================================================  ========

An object that came from behind — in the corridor behind the ego's front bumper, its centre
behind the ego's, before ever being ahead of it (:class:`~vlmmpc.sim.obstacles.SelectionMemory`):
a replayed follower, which cannot react, driving into or through a slower ego — is
``active_rear`` in every contact with the moving ego while it moves, even once it is past the
front bumper (it is never followed, SPEC §2) — until it has been wholly ahead of the front bumper:
a contact that begins after that is classified like any other (the ego's front running into
the rear of a slower car that overtook it, or drove through it, is ``active_front``, at fault,
although the MPC never follows such a car). Stopped, it hits nobody: the moving ego running
into it is ``stopped_track``, the ego's fault.

Between two control steps the boxes are tested too (:meth:`ContactMonitor.check`): an object
whose bounding circle the ego's may reach during the step is tested at sub-steps no more than
``SWEEP_STEP`` apart in their relative motion (the ego's position interpolated linearly, the
object's pose between its keyframes — its logged motion bends there, not at the steps),
so a contact that begins and ends between two steps — the ego's corner clipping a crossing car,
a fast pass through a pedestrian at a coarse ``sim.dt`` — is an event like any other (its
``t_end`` the last sub-step in overlap), whatever the step.

One event changes class later: a ``stopped_ego`` contact (the ego at rest when it began, e.g.
touching a stopped car at the start of a scene) becomes ``stopped_track``, at fault from that
step, when the ego then moves (faster than 1 mm/s) while still overlapping a stopped object
ahead of its centre: it pushes into it.

nuPlan counts a lateral contact as at fault only when the ego is in several lanes or off the
drivable area; the ego here follows its logged path (longitudinal control only), so it never is.
Only vehicles and pedestrians (road users) are tested: stop lines and crossing points are not
objects (running them is an overrun, :mod:`vlmmpc.metrics`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from vlmmpc.sim.obstacles import SceneTracks
from vlmmpc.types import Scene

STOPPED_SPEED = 0.05  # m/s, nuPlan's stopped-speed threshold
CREEP_SPEED = 1e-3  # m/s: an ego slower than STOPPED_SPEED but faster than this still moves
BEHIND_ANGLE_DEG = 150.0  # nuPlan's is_agent_behind tolerance
#: m, the largest relative displacement of the two boxes between the sub-steps at which a contact
#: is tested between two control steps: only an overlap shorter than that along the relative
#: motion (a graze under ≈ 5 cm) can pass unseen, whatever ``sim.dt``
SWEEP_STEP = 0.05
AT_FAULT = {"stopped_ego": False, "stopped_track": True, "active_rear": False,
            "active_front": True, "active_lateral": False}


def box_corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """Corners of an oriented box, (4, 2) m, counter-clockwise from front-left."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.array([x, y]) + local @ np.array([[c, s], [-s, c]])


def boxes_overlap(ego: tuple[float, float, float, float, float], x: np.ndarray, y: np.ndarray,
                  yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Whether the ego box overlaps each of M object boxes (separating-axis test,
    :func:`boxes_overlap_pairs` with the one ego box against each).

    ``ego`` = (x, y, yaw, length, width) in m / rad; the others are (M,) arrays of the same
    quantities. Boxes that only touch (zero-area intersection) do not overlap. Returns (M,) bool.
    """
    m = len(np.atleast_1d(x))
    return boxes_overlap_pairs(tuple(np.full(m, float(v)) for v in ego), (x, y, yaw, length, width))


def boxes_overlap_pairs(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> np.ndarray:
    """Separating-axis test pair by pair: box ``a[j]`` against box ``b[j]``, each given as
    (x, y, yaw, length, width) arrays (P,) (m, rad). Boxes that only touch do not overlap.
    Returns (P,) bool."""
    ax, ay, ayaw, al, aw = (np.atleast_1d(np.asarray(v, dtype=float)) for v in a)
    bx, by, byaw, bl, bw = (np.atleast_1d(np.asarray(v, dtype=float)) for v in b)
    dx, dy = bx - ax, by - ay
    au = np.stack([np.cos(ayaw), np.sin(ayaw)], axis=-1)
    av = np.stack([-au[:, 1], au[:, 0]], axis=-1)
    bu = np.stack([np.cos(byaw), np.sin(byaw)], axis=-1)
    bv = np.stack([-bu[:, 1], bu[:, 0]], axis=-1)
    sep = np.zeros(len(dx), dtype=bool)
    for ax_ in (au, av, bu, bv):
        dist = np.abs(dx * ax_[:, 0] + dy * ax_[:, 1])
        ra = 0.5 * al * np.abs(np.sum(au * ax_, axis=1)) + 0.5 * aw * np.abs(np.sum(av * ax_, axis=1))
        rb = 0.5 * bl * np.abs(np.sum(bu * ax_, axis=1)) + 0.5 * bw * np.abs(np.sum(bv * ax_, axis=1))
        sep |= dist >= ra + rb
    return ~sep


def ego_box(scene: Scene, s_ego: float) -> tuple[float, float, float, float, float]:
    """(x, y, yaw, length, width) of the ego box with the rear axle at ``s_ego`` on the path."""
    g = scene.ego
    sc = s_ego + g.rear_axle_to_front - g.length / 2
    xy = scene.path.point_at(sc)[0]
    return float(xy[0]), float(xy[1]), float(scene.path.heading_at(sc)[0]), g.length, g.width


def classify(scene: Scene, s_ego: float, v_ego: float, obj_xy: tuple[float, float],
             obj_yaw: float, obj_size: tuple[float, float], obj_speed: float) -> str:
    """nuPlan class of a contact at its first step (see the module docstring)."""
    from shapely.geometry import LineString, Polygon

    if v_ego < STOPPED_SPEED and (v_ego <= CREEP_SPEED or obj_speed >= STOPPED_SPEED):
        return "stopped_ego"
    if obj_speed < STOPPED_SPEED:  # including an ego creeping (below 0.05 m/s) into a stopped object
        return "stopped_track"
    ex, ey, eyaw, el, ew = ego_box(scene, s_ego)
    rear_axle = scene.path.point_at(s_ego)[0]
    rel = np.asarray(obj_xy) - rear_axle
    ang = math.degrees(abs((math.atan2(rel[1], rel[0]) - eyaw + math.pi) % (2 * math.pi) - math.pi))
    if ang > BEHIND_ANGLE_DEG:
        return "active_rear"
    corners = box_corners(ex, ey, eyaw, el, ew)
    front_edge = LineString([corners[0], corners[3]])
    obj = Polygon(box_corners(obj_xy[0], obj_xy[1], obj_yaw, *obj_size))
    return "active_front" if front_edge.intersects(obj) else "active_lateral"


@dataclass
class Contact:
    """One contact event: ``t`` its onset (s, bisected between the 10 Hz steps), ``t_end`` the
    last step of the overlap (s; the last sub-step for a contact that began and ended between two
    steps), ``speed`` the ego's at the onset and ``object_speed`` the object's at the first
    overlapping step (m/s; at the onset for a contact between two steps), ``cls`` its nuPlan class
    (at the onset)."""

    object: str
    kind: str
    category: str
    t: float
    t_end: float
    speed: float
    object_speed: float
    cls: str
    at_fault: bool

    def as_dict(self) -> dict:
        return asdict(self)


class ContactMonitor:
    """Collects contact events step by step (call :meth:`check` once per control step)."""

    def __init__(self, scene: Scene, tracks: SceneTracks, *, from_behind: np.ndarray | None = None,
                 passed: np.ndarray | None = None):
        self.scene, self.tracks = scene, tracks
        #: (n_objects,) bool, shared with the run's SelectionMemory: objects that came from behind,
        #: and those of them that have since been wholly ahead of the front bumper
        self.from_behind = from_behind
        self.passed = passed
        self.events: list[Contact] = []
        self._open: dict[str, Contact] = {}
        g = scene.ego
        reach = 0.5 * math.hypot(g.length, g.width)
        obj_reach = 0.5 * np.hypot(tracks.length, tracks.width) if len(tracks) else np.zeros(0)
        # bounding-circle prefilter, step-major: lateral part precomputed, longitudinal per step
        self._band = reach + obj_reach + 0.5
        self._s = tracks.s_major  # shared: reactive agents move objects during a run
        # per step, plain Python: the objects inside the lateral band (usually none or a few), so
        # the longitudinal prefilter is a few scalar comparisons (cached on the tracks: the band
        # depends only on the ego's size)
        key = (g.length, g.width)
        cache = tracks.__dict__.setdefault("_contact_lat", {})
        if key not in cache:  # built once per scene grid, not per run (calibration replays it often)
            lat = (tracks.seen & tracks.valid[:, None] & (np.abs(tracks.d) < self._band[:, None])).T
            cache[key] = [row.nonzero()[0].tolist() for row in lat]
        self._lat_idx = cache[key]
        swept_key = (*key, "swept")
        if swept_key not in cache:  # lateral band reached at some moment between steps k-1 and k
            d = tracks.d
            both = tracks.seen[:, 1:] & tracks.seen[:, :-1] & tracks.valid[:, None]
            near = np.minimum(np.abs(d[:, 1:]), np.abs(d[:, :-1]))
            near = np.where(d[:, 1:] * d[:, :-1] < 0, 0.0, near)  # crossed the path in the step
            # a keyframe inside the step (the logged motion bends there): its offset counts too;
            # a track beginning or ending inside the step is a candidate there (the grid holds
            # its pose at the end beyond the track, so the two steps' offsets bound it)
            for (i, k), dk in tracks.inner_offsets():
                d0, d1 = d[i, k - 1], d[i, k]
                crossed = bool(((dk * d0) < 0).any() or ((dk * d1) < 0).any())
                near[i, k - 1] = 0.0 if crossed else min(near[i, k - 1], float(np.abs(dk).min()))
            for i, k in tracks.part:
                both[i, k - 1] = bool(tracks.valid[i])
            sw = (both & (near < self._band[:, None])).T
            cache[swept_key] = [[]] + [row.nonzero()[0].tolist() for row in sw]
        self._swept_idx = cache[swept_key]
        self._swept_fault = False  # an at-fault contact began and ended between the last two steps
        self._band_list = self._band.tolist()
        self._prev: tuple[int, float, float, float] | None = None  # (k, t, s_ego, v_ego) of the last check

    def _onset(self, i: int, k: int, t: float, s_ego: float, v_ego: float) -> tuple[float, float, float]:
        """(time, ego speed, fraction of the step) at which the overlap with object ``i`` found at
        step ``k`` began: bisected between the previous checked step and this one (the ego's
        position and speed interpolated linearly, the object's pose between its keyframes), so a
        contact's time does not depend on where the 10 Hz grid falls, like an overrun's. The
        step's own values (and fraction 1) without a previous step."""
        prev = self._prev
        if prev is None or prev[0] != k - 1 or not t > prev[1]:
            return float(t), float(v_ego), 1.0
        _, t0, s0, v0 = prev
        tr = self.tracks
        ends = tr.breaks(i, k)
        if not len(ends):
            return float(t), float(v_ego), 1.0
        lo = float(ends[0])  # > 0: its track begins inside the step
        if self._overlap_at(i, k, lo, s0, s_ego):  # already touching at the previous step (entered the
            if lo == 0.0:                          # corridor then), or from the start of its track
                return float(t), float(v_ego), 1.0
            hi = lo
        else:
            hi = self._bisect(i, k, lo, 1.0, s0, s_ego)
        return float(t0 + hi * (t - t0)), float(v0 + hi * (v_ego - v0)), hi

    def _overlap_at(self, i: int, k: int, w: float, s0: float, s1: float) -> bool:
        """Whether the boxes overlap at the fraction ``w`` of the step from ``k − 1`` to ``k``."""
        return bool(boxes_overlap_pairs(*self._poses(i, k, np.array([w]), s0, s1))[0])

    def _bisect(self, i: int, k: int, lo: float, hi: float, s0: float, s1: float) -> float:
        """The fraction of the step at which the overlap with object ``i`` begins, bisected between
        ``lo`` (not in overlap) and ``hi`` (in overlap): 12 halvings, ≈ 0.025 ms at a 0.1 s step."""
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            if self._overlap_at(i, k, mid, s0, s1):
                hi = mid
            else:
                lo = mid
        return hi

    def _class_at(self, i: int, k: int, w: float, s0: float, s1: float, v_on: float) -> tuple[str, float]:
        """(class, object speed) of a contact with object ``i`` that began at the fraction ``w`` of
        the step from ``k − 1`` to ``k``, the states interpolated to it."""
        tr = self.tracks
        _, (xo, yo, yaw, _, _) = self._poses(i, k, np.array([w]), s0, s1)
        speed = tr.speed_at(i, k, w)
        return self._class_of(i, s0 + w * (s1 - s0), v_on, (xo[0], yo[0]), yaw[0], speed), speed

    def check(self, k: int, t: float, s_ego: float, v_ego: float) -> list[Contact]:
        """Contacts at grid step ``k`` (time ``t``) and since the previous step; returns the events
        that *started* here, in time order (their ``t`` and ``speed`` those of the onset between
        the previous step and this one), including those that also ended before this step."""
        try:
            return self._check(k, t, s_ego, v_ego)
        finally:
            self._prev = (k, t, s_ego, v_ego)

    def _check(self, k: int, t: float, s_ego: float, v_ego: float) -> list[Contact]:
        self._swept_fault = False
        tr = self.tracks
        if not len(tr):
            return []
        was_open = set(self._open)
        lat = self._lat_idx[k]
        if lat:
            g = self.scene.ego
            sc = s_ego + g.rear_axle_to_front - g.length / 2
            s_k, band = self._s[k], self._band_list
            lat = [i for i in lat if abs(s_k[i] - sc) < band[i]]
        if not lat:  # nothing within the bounding circles: no contact, every open event ends
            if self._open:
                self._open.clear()
            return self._record(self._between(k, t, s_ego, v_ego, was_open))
        idx = np.array(lat, dtype=np.intp)
        hits: set[str] = set()
        started: list[Contact] = []
        if len(idx):
            box = ego_box(self.scene, s_ego)
            over = boxes_overlap(box, tr.x[idx, k], tr.y[idx, k], tr.yaw_global[idx, k],
                                 tr.length[idx], tr.width[idx])
            for i in idx[over]:
                oid = tr.ids[i]
                hits.add(oid)
                ev = self._open.get(oid)
                if ev is not None:
                    ev.t_end = float(t)
                    if (ev.cls == "stopped_ego" and v_ego > CREEP_SPEED and tr.speed[i, k] < STOPPED_SPEED
                            and s_k[i] > sc):
                        # the ego was at rest when the contact began (touching at the start) and now
                        # moves on into the stopped object ahead of it: it pushes into it, at fault
                        # from this step (time and speed of the contact are this step's)
                        ev.cls, ev.at_fault, ev.t, ev.speed = "stopped_track", True, float(t), float(v_ego)
                    continue
                t_on, v_on, w = self._onset(int(i), k, t, s_ego, v_ego)
                if w < 1.0:  # classified at the onset, the states interpolated to it
                    cls, _ = self._class_at(int(i), k, w, self._prev[2], s_ego, v_on)
                else:
                    cls = self._class_of(int(i), s_ego, v_ego, (tr.x[i, k], tr.y[i, k]), tr.yaw_global[i, k],
                                         tr.speed[i, k])
                ev = Contact(object=oid, kind=str(tr.kind[i]), category=tr.category[i], t=t_on,
                             t_end=float(t), speed=v_on, object_speed=float(tr.speed[i, k]),
                             cls=cls, at_fault=AT_FAULT[cls])
                self._open[oid] = ev
                started.append(ev)
        for oid in [o for o in self._open if o not in hits]:
            del self._open[oid]
        return self._record(started + self._between(k, t, s_ego, v_ego, was_open | hits))

    def _record(self, started: list[Contact]) -> list[Contact]:
        """Add the events that started since the last step to :attr:`events`, in time order."""
        started.sort(key=lambda e: e.t)
        self.events.extend(started)
        return started

    def _class_of(self, i: int, s_ego: float, v_ego: float, obj_xy, obj_yaw: float, obj_speed: float) -> str:
        """The class of a new contact with object ``i`` (see the module docstring)."""
        tr = self.tracks
        if (self.from_behind is not None and self.from_behind[i] and v_ego >= STOPPED_SPEED
                and obj_speed >= STOPPED_SPEED and not (self.passed is not None and self.passed[i])):
            # a replayed follower that drives into (or through) the ego: whatever the boxes'
            # geometry now — it may already be past the front bumper — it hit from behind
            # (a stopped one hit nobody: the moving ego ran into it, ``stopped_track``). Once it
            # has been wholly ahead (it overtook, or came out in front), a new contact is the
            # geometry's: the ego's front running into its rear is ``active_front``
            return "active_rear"
        return classify(self.scene, s_ego, v_ego, (float(obj_xy[0]), float(obj_xy[1])), float(obj_yaw),
                        (tr.length[i], tr.width[i]), float(obj_speed))

    def _between(self, k: int, t: float, s_ego: float, v_ego: float, skip: set[str]) -> list[Contact]:
        """Contact events that began *and* ended between the previous step and step ``k``, with
        objects in none of ``skip`` (those in contact at either step): each object whose bounding
        circle the ego's may reach during the step is tested at sub-steps at most
        :data:`SWEEP_STEP` apart in the boxes' relative motion (see the module docstring)."""
        prev = self._prev
        cand = self._swept_idx[k] if 0 < k < len(self._swept_idx) else []
        if not cand or prev is None or prev[0] != k - 1 or not t > prev[1]:
            return []
        _, t0, s0, v0 = prev
        g = self.scene.ego
        off = g.rear_axle_to_front - g.length / 2
        tr = self.tracks
        s_prev, s_now, band, ids = self._s[k - 1], self._s[k], self._band_list, tr.ids
        out = []
        for i in cand:
            if ids[i] in skip:
                continue
            if tr.bends(i, k):  # along the path, centre to centre, where its motion bends, begins or ends
                w, s_obj, d_obj, y_obj = tr.break_points(i, k)
                if not w or (min(s_obj) - (max(s0, s_ego) + off) >= band[i]
                             or (min(s0, s_ego) + off) - max(s_obj) >= band[i]):
                    continue  # not annotated, or nowhere near along the path during the step
                r = [so - (s0 + wj * (s_ego - s0) + off) for so, wj in zip(s_obj, w)]
                near = 0.0 if (min(r) < 0 < max(r)) else min(abs(x) for x in r)
                rel = sum(math.hypot(r[j + 1] - r[j], d_obj[j + 1] - d_obj[j]) + abs(y_obj[j + 1] - y_obj[j]) * band[i]
                          for j in range(len(r) - 1))
            else:
                r0, r1 = s_prev[i] - (s0 + off), s_now[i] - (s_ego + off)
                near = 0.0 if r0 * r1 < 0 else min(abs(r0), abs(r1))
                rel = math.hypot(r1 - r0, tr.d[i, k] - tr.d[i, k - 1]) + abs(tr.yaw[i, k] - tr.yaw[i, k - 1]) * band[i]
            if near >= band[i]:
                continue
            # barely moved relative to the ego in its path frame (a car followed at its speed): the
            # steps (and its keyframes between them), neither in contact, already bound the step
            if rel < 0.5 * SWEEP_STEP:
                continue
            ev = self._between_one(i, k, t0, s0, v0, t, s_ego, v_ego)
            if ev is not None:
                out.append(ev)
                self._swept_fault |= ev.at_fault
        return out

    def _poses(self, i: int, k: int, w: np.ndarray, s0: float, s1: float):
        """(ego boxes, object boxes) at the fractions ``w`` (P,) of the step from ``k − 1`` to ``k``
        (the ego's position interpolated linearly, the object's pose between its keyframes:
        :meth:`SceneTracks.between`)."""
        tr, g = self.tracks, self.scene.ego
        sc = s0 + w * (s1 - s0) + g.rear_axle_to_front - g.length / 2
        xy = self.scene.path.point_at(sc)
        ones = np.ones_like(w)
        obj = (*tr.pose_between(i, k, w), tr.length[i] * ones, tr.width[i] * ones)
        return (xy[:, 0], xy[:, 1], self.scene.path.heading_at(sc), g.length * ones, g.width * ones), obj

    def _between_one(self, i: int, k: int, t0: float, s0: float, v0: float, t: float, s1: float,
                     v1: float) -> Contact | None:
        tr, g = self.tracks, self.scene.ego
        # the boxes' relative displacement over each piece of the object's straight motion in the
        # step (one, or more where it bends at a keyframe; only the annotated part where its track
        # begins or ends inside the step): sub-steps at most SWEEP_STEP apart in each
        ends = np.array(tr.breaks(i, k), dtype=float)
        if len(ends) < 2:
            return None
        ego, obj = self._poses(i, k, ends, s0, s1)
        wrap = lambda a: (np.diff(a) + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
        disp = (np.hypot(np.diff(obj[0]) - np.diff(ego[0]), np.diff(obj[1]) - np.diff(ego[1]))
                + np.abs(wrap(obj[2])) * 0.5 * math.hypot(tr.length[i], tr.width[i])
                + np.abs(wrap(ego[2])) * 0.5 * math.hypot(g.length, g.width))
        lo, top = float(ends[0]), float(ends[-1])
        parts = [ends[1:-1], [lo] if lo > 0 else [], [top] if top < 1 else []]  # a begin / end inside too
        for a, b, d in zip(ends[:-1], ends[1:], disp):
            m = int(math.ceil(d / SWEEP_STEP))
            parts.append(a + (b - a) * np.arange(1, m) / m if m >= 2 else np.zeros(0))
        w = np.unique(np.concatenate([np.asarray(p_, dtype=float) for p_ in parts]))
        if not len(w):  # the two steps (neither in contact) are at most SWEEP_STEP apart
            return None
        over = boxes_overlap_pairs(*self._poses(i, k, w, s0, s1))
        if not over.any():
            return None
        j = np.flatnonzero(over)
        if j[0] == 0 and lo > 0:  # its track begins inside the ego's box: the contact begins with it
            hi = lo
        else:
            hi = self._bisect(i, k, float(w[j[0] - 1]) if j[0] > 0 else lo, float(w[j[0]]), s0, s1)
        v_on = v0 + hi * (v1 - v0)
        cls, speed = self._class_at(i, k, hi, s0, s1, v_on)
        return Contact(object=tr.ids[i], kind=str(tr.kind[i]), category=tr.category[i], t=float(t0 + hi * (t - t0)),
                       t_end=float(t0 + w[j[-1]] * (t - t0)), speed=float(v_on), object_speed=speed,
                       cls=cls, at_fault=AT_FAULT[cls])

    @property
    def in_at_fault_contact(self) -> bool:
        """Whether an at-fault contact is going on at the last checked step, or began and ended
        between it and the step before."""
        return self._swept_fault or (bool(self._open) and any(e.at_fault for e in self._open.values()))

    @property
    def at_fault(self) -> list[Contact]:
        return [e for e in self.events if e.at_fault]

"""What the MPC must respect at one control step (SPEC §2): obstacle selection and yield.

Obstacles are re-selected at every step against the *simulated* ego:

- every tracked vehicle or pedestrian in the corridor (``|d| − w⊥/2`` below the corridor
  half-width) whose **rear bumper is ahead of the simulated ego's front bumper**, predicted at
  constant speed. An object coming from behind is never taken for the leader: one that is in
  the corridor with its rear bumper behind the ego's front bumper and its centre behind the
  ego's centre, without ever having been ahead of it (a replayed follower, which cannot react,
  drives into or through a slower ego), is never followed in that run. One level with the ego
  or ahead of its centre (a car cutting in beside the front bumper, one already touching at the
  start) is not a follower. An object the ego has reached (its rear bumper behind the front bumper, its
  front still ahead) that overlaps the ego's own width (``|d| − w⊥/2`` below half the ego
  width: a contact) stays an obstacle with a gap ≤ 0, so the MPC brakes instead of driving on
  through it; one beside the ego's body (inside the wider corridor only) is being passed and is
  no obstacle (:class:`SelectionMemory`);
- binding stop lines still ahead of the front bumper (released when the logged driver moved
  off; once the front bumper is past one it is an overrun, see
  :func:`vlmmpc.metrics.stop_line_overruns`, not an obstacle any more);
- crossing traffic (more than 45° off the path heading), in the corridor or predicted to enter
  it within the yield look-ahead, as a stationary obstacle at its crossing point until it has
  left. The look-ahead is never shorter than the ego's stopping time
  ``v/|u_min| + τ + 0.5 s`` (:func:`yield_look_ahead`).

The MPC's x⁻¹_k is the minimum over all of them (eq. 14, :func:`prediction_limit`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vlmmpc.types import Scene

#: margin added to the stopping time in the yield look-ahead, s (SPEC §2)
LOOK_AHEAD_MARGIN = 0.5


@dataclass(frozen=True)
class ObstacleView:
    """An obstacle at one instant: ``rear`` is its near edge along the path (m), ``v`` the speed
    used for prediction (m/s, 0 for stationary), ``gap`` = rear − ego front (m, > 0)."""

    id: str
    kind: str  # vehicle | pedestrian | crossing | stop_line
    rear: float
    v: float
    gap: float


class SceneTracks:
    """Obstacle tracks resampled on a time grid, for fast per-step selection and contact tests.

    Arrays are (n_objects, n_steps): ``s``/``d`` along-path centre and lateral offset (m),
    ``v`` along-path speed (m/s), ``yaw`` heading relative to the path (rad), ``x``/``y``
    global centre (m), ``yaw_global`` global heading (rad), ``speed`` global speed (m/s, from
    the interpolated positions), ``half_par``/``half_perp`` half extents along / across the path
    (m), ``seen`` inside the observed interval. Per object (n_objects,): ``length``, ``width``
    (m), ``kind`` (vehicle | pedestrian | other), ``category``.
    """

    def __init__(self, scene: Scene, t: np.ndarray):
        obs = scene.obstacles
        n, m = len(obs), len(t)
        self.t = t
        self.ids = [o.instance_token for o in obs]
        self.category = [o.category for o in obs]
        self.kind = np.array(["vehicle" if o.is_vehicle else "pedestrian" if o.is_pedestrian else "other"
                              for o in obs])
        self.length = np.array([o.length for o in obs], dtype=float)
        self.width = np.array([o.width for o in obs], dtype=float)
        self.s, self.d, self.v, self.yaw = (np.zeros((n, m)) for _ in range(4))
        self.x, self.y = np.zeros((n, m)), np.zeros((n, m))
        self.seen = np.zeros((n, m), dtype=bool)
        for i, o in enumerate(obs):
            self.seen[i] = (t >= o.t[0] - 1e-9) & (t <= o.t[-1] + 1e-9)
            self.s[i] = np.interp(t, o.t, o.s)
            self.d[i] = np.interp(t, o.t, o.d)
            self.v[i] = np.interp(t, o.t, o.v)
            self.x[i] = np.interp(t, o.t, o.x)
            self.y[i] = np.interp(t, o.t, o.y)
            self.yaw[i] = np.interp(t, o.t, np.unwrap(o.yaw_rel)) if len(o.t) > 1 else o.yaw_rel[0]
        c, s_ = np.abs(np.cos(self.yaw)), np.abs(np.sin(self.yaw))
        self.half_par = 0.5 * (self.length[:, None] * c + self.width[:, None] * s_)
        self.half_perp = 0.5 * (self.length[:, None] * s_ + self.width[:, None] * c)
        grad = (lambda a: np.gradient(a, t, axis=1)) if m > 1 else np.zeros_like
        self.ddot = grad(self.d)
        self.speed = np.hypot(grad(self.x), grad(self.y))
        if n and m > 1:  # at the first / last annotated step, one-sided: np.interp holds the pose
            # beyond the track, so the central difference there halved its speed
            seen_n = self.seen.sum(axis=1)
            first = np.argmax(self.seen, axis=1)
            last = m - 1 - np.argmax(self.seen[:, ::-1], axis=1)
            one_sided = lambda a, b: np.hypot(self.x[rows, b] - self.x[rows, a],  # noqa: E731
                                              self.y[rows, b] - self.y[rows, a]) / (t[b] - t[a])
            rows = np.flatnonzero((seen_n >= 2) & (first > 0))
            self.speed[rows, first[rows]] = one_sided(first[rows], first[rows] + 1)
            rows = np.flatnonzero((seen_n >= 2) & (last < m - 1))
            self.speed[rows, last[rows]] = one_sided(last[rows] - 1, last[rows])
            for i in np.flatnonzero(seen_n >= 2):  # outside its track: the end's (a contact's onset
                a, b = first[i], last[i]           # between steps interpolates towards it)
                self.speed[i, :a], self.speed[i, b + 1:] = self.speed[i, a], self.speed[i, b]
            for i in np.flatnonzero(seen_n < 2):  # a track within a step or two: its keyframes' mean speed
                o = obs[i]
                if len(o.t) > 1 and o.t[-1] > o.t[0]:
                    self.speed[i] = float(np.hypot(np.diff(o.x), np.diff(o.y)).sum() / (o.t[-1] - o.t[0]))
        if n:
            head = scene.path.heading_at(self.s.ravel()).reshape(n, m)
            self.yaw_global = self.yaw + head
        else:
            self.yaw_global = np.zeros((0, m))
        self.valid = self.kind != "other"
        self._path = scene.path
        #: (n_objects,) bool: moved by :meth:`set_state` (a reactive agent): its motion between
        #: steps is then the grid's, not its log's
        self.moved = np.zeros(n, dtype=bool)
        #: (object, step) -> the fractions of the step from ``k − 1`` to ``k`` at which the object
        #: has keyframes strictly inside it, where its logged motion bends: poses between the
        #: steps come from the keyframes there (:meth:`between`)
        self.inner: dict[tuple[int, int], list[float]] = {}
        #: (object, step) -> (from, to): the fractions of the step in which the object is
        #: annotated, where its track begins or ends strictly inside the step
        self.part: dict[tuple[int, int], tuple[float, float]] = {}
        self._bp_cache: dict = {}  # (object, step) -> break_points (fixed: no agent moves a bending object)
        self._inner_q: dict[tuple[int, int], list[int]] = {}  # the keyframes' indices behind ``inner``
        self._part_q: dict[tuple[int, int], list[int | None]] = {}  # [first, last] keyframe index behind ``part``
        self._kf = []
        for i, o in enumerate(obs):
            self._kf.append((o.t, o.x, o.y, o.s, np.unwrap(o.yaw_rel), o.d))
            if m < 2 or len(o.t) < 2:
                continue
            j = np.searchsorted(t, o.t)  # t[j - 1] < o.t <= t[j]
            ok = (j > 0) & (j < m)
            ok[ok] = (t[j[ok]] - o.t[ok] > 1e-9) & (o.t[ok] - t[j[ok] - 1] > 1e-9)  # strictly inside a step
            for q in np.flatnonzero(ok):
                k = int(j[q])
                w = float((o.t[q] - t[k - 1]) / (t[k] - t[k - 1]))
                if q == 0 or q == len(o.t) - 1:  # the track begins / ends inside the step
                    lo, hi = self.part.get((i, k), (0.0, 1.0))
                    self.part[(i, k)] = (w, hi) if q == 0 else (lo, w)
                    self._part_q.setdefault((i, k), [None, None])[0 if q == 0 else 1] = int(q)
                else:
                    self.inner.setdefault((i, k), []).append(w)
                    self._inner_q.setdefault((i, k), []).append(int(q))
        #: ``s`` step-major (n_steps, n_objects), kept equal to ``s`` by :meth:`set_state`
        self.s_major = np.ascontiguousarray(self.s.T)

    def __len__(self) -> int:
        return len(self.ids)

    def bends(self, i: int, k: int) -> bool:
        """Whether object ``i``'s pose between steps ``k − 1`` and ``k`` is not simply the line
        from one step's pose to the next (:meth:`between`): a keyframe strictly inside the step,
        where its logged motion bends, or its track beginning or ending inside it."""
        return (i, k) in self.part or (not self.moved[i] and (i, k) in self.inner)

    def breaks(self, i: int, k: int) -> list[float]:
        """The fractions of the step from ``k − 1`` to ``k`` that bound the pieces of object
        ``i``'s straight motion in it: where it is annotated (``[0, 1]``, or from / to where its
        track begins / ends inside the step) and, between, the keyframes where it bends (none
        for an object a reactive agent moves: its motion is the grid's). Empty when it is not
        annotated in the step."""
        part = self.part.get((i, k))
        if part is None:
            if not (self.seen[i, k - 1] and self.seen[i, k]):
                return []
            part = (0.0, 1.0)
        inner = self.inner.get((i, k), ()) if not self.moved[i] else ()
        return [part[0], *inner, part[1]]

    def break_points(self, i: int, k: int) -> tuple[list[float], list[float], list[float], list[float]]:
        """(:meth:`breaks`, and the along-path s, lateral d and relative yaw there) of object
        ``i`` in step ``k`` where :meth:`bends` — a logged object's keyframes' own values and the
        grid's at the steps, no interpolation (the contact test's prefilter asks at every step;
        kept, except for objects an agent moves)."""
        moved = bool(self.moved[i])
        hit = None if moved else self._bp_cache.get((i, k))
        if hit is not None:
            return hit
        w = self.breaks(i, k)
        if not w:
            return [], [], [], []
        if moved:
            _, _, yaw, s, d = self.between(i, k, np.array(w, dtype=float))
            return w, s.tolist(), d.tolist(), (yaw - self._path.heading_at(s)).tolist()
        _, _, _, os_, oyaw, od = self._kf[i]
        q_lo, q_hi = self._part_q.get((i, k), (None, None))
        qs = self._inner_q.get((i, k), [])
        pick = lambda a, arr, q, j: float(arr[q]) if q is not None else float(a[i, j])  # noqa: E731
        s = [pick(self.s, os_, q_lo, k - 1), *os_[qs].tolist(), pick(self.s, os_, q_hi, k)]
        d = [pick(self.d, od, q_lo, k - 1), *od[qs].tolist(), pick(self.d, od, q_hi, k)]
        y = [pick(self.yaw, oyaw, q_lo, k - 1), *oyaw[qs].tolist(), pick(self.yaw, oyaw, q_hi, k)]
        hit = self._bp_cache[(i, k)] = (w, s, d, y)
        return hit

    def between(self, i: int, k: int, w: np.ndarray) -> tuple[np.ndarray, ...]:
        """(x, y, global yaw, along-path s, lateral d) of object ``i`` at the fractions ``w`` of the
        step from ``k − 1`` to ``k``: a logged object's interpolated between its keyframes as the
        grid's own values are (so equal to them at ``w`` = 0 and 1) where :meth:`bends`; one a
        reactive agent moves, where its track begins or ends inside the step, carried from its
        one annotated step at that step's speed along the path; otherwise linearly between the
        two steps' values."""
        w = np.asarray(w, dtype=float)
        if self.bends(i, k) and not self.moved[i]:
            ot, ox, oy, os_, oyaw, od = self._kf[i]
            tw = self.t[k - 1] + w * (self.t[k] - self.t[k - 1])
            sw = np.interp(tw, ot, os_)
            yaw = np.interp(tw, ot, oyaw) + self._path.heading_at(sw)
            return np.interp(tw, ot, ox), np.interp(tw, ot, oy), yaw, sw, np.interp(tw, ot, od)
        if (i, k) in self.part:  # an agent's: from the step where it is annotated
            j, frac = (k - 1, w) if self.seen[i, k - 1] else (k, w - 1.0)
            sw = self.s[i, j] + self.v[i, j] * frac * (self.t[k] - self.t[k - 1])
            head = self._path.heading_at(sw)
            xy = self._path.point_at(sw)
            d = np.full_like(w, self.d[i, j])
            return (xy[:, 0] - d * np.sin(head), xy[:, 1] + d * np.cos(head), self.yaw[i, j] + head, sw, d)
        lin = (lambda a: a[i, k - 1] + w * (a[i, k] - a[i, k - 1]))  # noqa: E731
        yaw0 = self.yaw_global[i, k - 1]
        dyaw = (self.yaw_global[i, k] - yaw0 + math.pi) % (2 * math.pi) - math.pi
        return lin(self.x), lin(self.y), yaw0 + w * dyaw, lin(self.s), lin(self.d)

    def pose_between(self, i: int, k: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, global yaw) of object ``i`` at the fractions ``w`` of the step from ``k − 1`` to
        ``k`` (:meth:`between`)."""
        return self.between(i, k, w)[:3]

    def inner_offsets(self):
        """``((object, step), d)`` for every step with keyframes strictly inside it: the lateral
        offsets (m) of those keyframes (the contact test's candidates per step count them)."""
        od_of = [kf[5] for kf in self._kf]
        return (((i, k), od_of[i][qs]) for (i, k), qs in self._inner_q.items())

    def speed_at(self, i: int, k: int, w: float) -> float:
        """Object ``i``'s speed (m/s) at the fraction ``w`` of the step from ``k − 1`` to ``k``: a
        logged object's from the keyframe segment it is on (its track is straight between them;
        a short one's grid speed is no measure), an agent's between the two steps' speeds."""
        if not self.moved[i]:
            ot, ox, oy = self._kf[i][:3]
            if len(ot) > 1:
                tw = self.t[k - 1] + w * (self.t[k] - self.t[k - 1])
                j = int(np.clip(np.searchsorted(ot, tw, side="right") - 1, 0, len(ot) - 2))
                dt = ot[j + 1] - ot[j]
                if dt > 0:
                    return float(math.hypot(ox[j + 1] - ox[j], oy[j + 1] - oy[j]) / dt)
        return float(self.speed[i, k - 1] + w * (self.speed[i, k] - self.speed[i, k - 1]))

    def set_state(self, i: int, k: int, s: float, v: float) -> None:
        """Move object ``i`` at step ``k`` to along-path position ``s`` (m) with speed ``v`` (m/s),
        keeping its logged lateral offset and relative heading (reactive agents). ``speed``
        (the global speed the contact classifier's stopped test and ``object_speed`` read)
        becomes ``|v|``: a reactive agent moves along the path at its own speed, not the log's."""
        self.s[i, k] = self.s_major[k, i] = s
        self.moved[i] = True
        self.v[i, k] = v
        self.speed[i, k] = abs(v)
        head = float(self._path.heading_at(s)[0])
        xy = self._path.point_at(s)[0]
        d = self.d[i, k]
        self.x[i, k] = xy[0] - d * math.sin(head)
        self.y[i, k] = xy[1] + d * math.cos(head)
        self.yaw_global[i, k] = self.yaw[i, k] + head


@dataclass
class SelectionMemory:
    """Per-run record of the selection (arrays (n_objects,) bool): ``was_ahead`` — the object's
    rear bumper has been ahead of the ego's front bumper; ``from_behind`` — it came from behind
    (in the corridor behind the front bumper, its centre behind the ego's, before ever being
    ahead): never followed; its contacts with the moving ego are ``active_rear`` while it moves
    until ``passed`` — it came from behind and has since been wholly ahead of the front bumper
    (an overtaker, or a follower that drove through the ego): a contact that begins after that
    is classified by its geometry, like any other (:class:`~vlmmpc.sim.contacts.ContactMonitor`)."""

    was_ahead: np.ndarray
    from_behind: np.ndarray
    passed: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.passed is None:
            self.passed = np.zeros(len(self.from_behind), dtype=bool)

    @classmethod
    def empty(cls, n: int) -> "SelectionMemory":
        return cls(np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))


def yield_look_ahead(v: float, minimum: float, u_min: float, tau: float) -> float:
    """Crossing-traffic look-ahead, s: ``max(minimum, v/|u_min| + τ + 0.5)`` — never shorter
    than the time the ego needs to stop from speed ``v`` (m/s) at the braking limit ``u_min``
    (m/s²) with the engine lag ``τ`` (s)."""
    return max(float(minimum), float(v) / max(abs(u_min), 1e-6) + float(tau) + LOOK_AHEAD_MARGIN)


class _SelectionView:
    """The ego-independent part of the selection for one corridor width and crossing angle,
    step-major (arrays (n_steps, n_objects)) so one step is one contiguous row."""

    def __init__(self, tracks: SceneTracks, corridor_half_width: float, crossing_angle_deg: float,
                 body_half_width: float):
        seen = (tracks.seen & tracks.valid[:, None]).T
        self.s = tracks.s_major  # shared: reactive agents move objects during a run
        self.half_par = np.ascontiguousarray(tracks.half_par.T)
        lateral = np.abs(tracks.d) - tracks.half_perp
        self.inside = np.ascontiguousarray((lateral < corridor_half_width).T)
        # laterally overlapping the ego's own body (not only the wider corridor): an object the
        # ego has reached is in contact only then; one beside it is being passed
        self.body = np.ascontiguousarray((lateral < body_half_width).T)
        self.crossing = np.ascontiguousarray(
            (np.abs(np.sin(tracks.yaw)) > math.sin(math.radians(crossing_angle_deg))).T)
        self.seen = np.ascontiguousarray(seen)
        # what can ever be an obstacle: in the corridor, or crossing (it may be about to enter)
        self.relevant = np.ascontiguousarray(seen & (self.inside | self.crossing))
        self.lane = np.ascontiguousarray(seen & self.inside & ~self.crossing)
        # per step, plain Python: whether any object is seen (else the step selects no object and
        # leaves the memory unchanged); per object: id and kind as str
        self.any_seen = seen.any(axis=1).tolist()
        self.ids = list(tracks.ids)
        self.kinds = [str(x) for x in tracks.kind]


def _view(tracks: SceneTracks, corridor_half_width: float, crossing_angle_deg: float,
          body_half_width: float) -> _SelectionView:
    key = (float(corridor_half_width), float(crossing_angle_deg), float(body_half_width))
    cache = tracks.__dict__.setdefault("_views", {})
    if key not in cache:
        cache[key] = _SelectionView(tracks, *key)
    return cache[key]


#: one selected obstacle as a plain tuple (id, kind, rear, v, gap): the fields of ObstacleView
ObstacleTuple = tuple[str, str, float, float, float]


def select_obstacle_tuples(tracks: SceneTracks, k: int, t: float, front: float, scene: Scene, *,
                           corridor_half_width: float, crossing_yield: bool, crossing_angle_deg: float,
                           look_ahead: float, memory: SelectionMemory | None = None,
                           follow_overtakers: bool = False) -> list[ObstacleTuple]:
    """:func:`select_obstacles` as ``(id, kind, rear, v, gap)`` tuples (the closed loop's fast
    path: no objects built per step). Same selection, same order, same numbers."""
    out: list[ObstacleTuple] = []
    if len(tracks):
        g = scene.ego
        vw = _view(tracks, corridor_half_width, crossing_angle_deg, 0.5 * g.width)
        if vw.any_seen[k]:
            s_k, hp_k = vw.s[k], vw.half_par[k]
            rear = s_k - hp_k
            gt = rear > front
            ahead = vw.seen[k] & gt
            if memory is None:
                cand = ahead & vw.relevant[k]
            else:
                was_ahead, from_behind, passed = memory.was_ahead, memory.from_behind, memory.passed
                behind = vw.lane[k] & ~gt  # lane ⊆ seen: = lane & ~ahead
                if behind.any():
                    # came from behind: in the lane behind the front bumper, never ahead, and its
                    # centre behind the ego's (a car level with the ego or ahead of its centre —
                    # a cut-in, a car already touching at the start — is not a follower)
                    from_behind |= behind & ~was_ahead & (s_k < front - 0.5 * g.length)
                passed |= from_behind & ahead  # it came from behind and is now wholly ahead
                # never followed (SPEC §2); with follow_overtakers, only until it has been ahead
                unfollowed = from_behind & ~passed if follow_overtakers else from_behind
                if behind.any():
                    # reached: its rear behind the front bumper, its front still ahead, and beside
                    # the ego's own body (a contact): stays an obstacle with a gap ≤ 0
                    reached = behind & ~unfollowed & (s_k + hp_k > front) & vw.body[k]
                    cand = (ahead & vw.relevant[k] & ~unfollowed) | reached
                else:
                    cand = ahead & vw.relevant[k] & ~unfollowed
                was_ahead |= ahead
            idx = cand.nonzero()[0]
            if len(idx):
                crossing_k = vw.crossing[k]
                for i in idx.tolist():
                    r = float(rear[i])
                    if crossing_k[i]:
                        ent = bool(vw.inside[k, i])
                        d, dd = tracks.d[i, k], tracks.ddot[i, k]
                        if crossing_yield and not ent and d * dd < 0:  # moving towards the path
                            fut = d + dd * np.linspace(0.0, look_ahead, 17)
                            ent = bool(np.any(np.abs(fut) - tracks.half_perp[i, k] < corridor_half_width))
                        if ent:
                            out.append((vw.ids[i], "crossing", r, 0.0, r - front))
                    else:
                        out.append((vw.ids[i], vw.kinds[i], r, float(max(tracks.v[i, k], 0.0)), r - front))
    for sl in scene.stop_lines:
        if sl.binding_at(t) and stop_line_holds(sl, front):
            out.append((sl.token, "stop_line", float(sl.s), 0.0, float(sl.s) - front))
    return out


#: m/s, the least closing speed at which an overtaker ahead counts for the headway (metrics.CLOSING_TOL)
CLOSING_SPEED = 1e-3


def overtakers_ahead(tracks: SceneTracks, k: int, front: float, v_ego: float, scene: Scene, *,
                     corridor_half_width: float, crossing_angle_deg: float,
                     memory: SelectionMemory | None) -> list[ObstacleTuple]:
    """Road users in the lane ahead of the front bumper (or reached by it) at grid index ``k``
    that came from behind and have since been wholly ahead (``memory.from_behind & memory.passed``, after this step's
    selection): never followed by the MPC (SPEC §2, without ``follow_overtakers``), but the road
    user ahead all the same for the headway, TTC and DRAC (``lead_gap``): an ego that runs into
    such a car as it slows ahead had a headway and TTC before the collision, not "none". Only while
    the ego (at ``v_ego``) closes in on it: one pulling away after it drove through or past the
    ego has a gap of a grid step's worth of their speed difference as it clears the front bumper
    (a headway of 0.004–0.09 s set by where the grid falls, for a car that is no hazard)."""
    if memory is None or not len(tracks) or not memory.passed.any():
        return []
    vw = _view(tracks, corridor_half_width, crossing_angle_deg, 0.5 * scene.ego.width)
    if not vw.any_seen[k]:
        return []
    rear = vw.s[k] - vw.half_par[k]
    # ahead, or reached again (its rear behind the front bumper, its front ahead, beside the
    # ego's body: the ego ran into it, a gap ≤ 0 as for a followed car it has reached)
    near = (rear > front) | ((vw.s[k] + vw.half_par[k] > front) & vw.body[k])
    closing = v_ego > tracks.v[:, k] + CLOSING_SPEED
    idx = (memory.from_behind & memory.passed & vw.lane[k] & near & closing).nonzero()[0]
    return [(vw.ids[i], vw.kinds[i], float(rear[i]), float(max(tracks.v[i, k], 0.0)), float(rear[i] - front))
            for i in idx.tolist()]


def stop_line_holds(sl, front: float) -> bool:
    """Whether a binding stop line still holds, at its entry edge ``s``, an ego whose front
    bumper is at ``front`` (m along the path): until the bumper crosses the point where crossing
    is an overrun (``overrun_s``, the polygon's exit edge), so an ego that crept past the entry
    edge, or starts the scene waiting inside the polygon, is held where it is (a gap ≤ 0, as for
    a car it has reached) instead of being released into the intersection."""
    return sl.s > front or sl.overrun_s > front


def select_obstacles(tracks: SceneTracks, k: int, t: float, front: float, scene: Scene, *,
                     corridor_half_width: float, crossing_yield: bool, crossing_angle_deg: float,
                     look_ahead: float, memory: SelectionMemory | None = None,
                     follow_overtakers: bool = False) -> list[ObstacleView]:
    """Every obstacle the ego must respect at grid index ``k`` (time ``t``, s), with the ego front
    bumper at ``front`` (m along the path); ``look_ahead`` (s) is the crossing-traffic horizon
    (see :func:`yield_look_ahead`). ``memory``: the run's :class:`SelectionMemory`, updated in
    place (without it every step is judged alone: objects behind the front bumper are never
    obstacles). Crossing points have ``gap > 0``; a road user the ego has reached, or a binding
    stop line whose entry edge it has passed short of the overrun point, may have ``gap ≤ 0``.
    ``follow_overtakers``: an object that came from behind is followed once it has been wholly
    ahead of the front bumper (``SimConfig.follow_overtakers``; SPEC §2: never, the default)."""
    return [ObstacleView(*o) for o in select_obstacle_tuples(
        tracks, k, t, front, scene, corridor_half_width=corridor_half_width, crossing_yield=crossing_yield,
        crossing_angle_deg=crossing_angle_deg, look_ahead=look_ahead, memory=memory,
        follow_overtakers=follow_overtakers)]


_STEPS: dict[tuple[int, float], np.ndarray] = {}


def _step_times(N: int, dt: float) -> np.ndarray:
    """``np.arange(1, N + 1) * dt`` (read-only, cached)."""
    key = (N, dt)
    k = _STEPS.get(key)
    if k is None:
        k = np.arange(1, N + 1) * dt
        k.setflags(write=False)
        _STEPS[key] = k
    return k


def prediction_limit_tuples(obstacles: list[ObstacleTuple], N: int, dt: float) -> np.ndarray | None:
    """:func:`prediction_limit` of :func:`select_obstacle_tuples`' output (the same numbers)."""
    if not obstacles:
        return None
    k = _step_times(N, dt)
    if len(obstacles) == 1:
        o = obstacles[0]
        return o[2] + o[3] * k
    return np.min(np.array([o[2] + o[3] * k for o in obstacles]), axis=0)


def prediction_limit(obstacles: list[ObstacleView], N: int, dt: float) -> np.ndarray | None:
    """x⁻¹_k for the predicted states k = 1…N: min over obstacles of rear + v·k·dt (eq. 14)."""
    if not obstacles:
        return None
    k = np.arange(1, N + 1) * dt
    return np.min(np.array([o.rear + o.v * k for o in obstacles]), axis=0)

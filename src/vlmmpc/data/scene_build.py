"""Assemble a :class:`~vlmmpc.types.Scene` from raw logged arrays (SPEC §1).

Both loaders (the nuScenes devkit one and the authors' CSV one) reduce their input to the same
raw pieces — ego poses, object tracks, stop-line candidates — and call :func:`assemble_scene`,
so the Frenet projection, the speed estimate, the preceding-vehicle rule and the stop-line
binding rule exist once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmmpc.data.frenet import build_path, local_poly_derivatives, wrap_angle
from vlmmpc.types import EgoGeometry, FrenetPath, ObstacleTrack, Scene, SceneTags, StopLine


@dataclass(frozen=True)
class SceneBuildParams:
    """Knobs of the data layer (config ``scenes.build``).

    ``corridor_half_width``: an object is in the ego corridor when ``|d| - w/2`` is below it, m.
    ``stop_speed``: the logged ego counts as stopped below it, m/s. ``queue_distance``: a stop
    before a stop line counts as a stop *for* that line when the front bumper is at most this far
    before it, m. ``overshoot``: tolerance past the polygon's exit edge, m. ``track_speed_window``: window
    of the local fit that gives an object's own along-path speed, s.
    """

    corridor_half_width: float = 1.5
    stop_speed: float = 0.5
    queue_distance: float = 25.0
    overshoot: float = 1.5
    track_speed_window: float = 1.6
    ego_speed_window: float = 2.5


@dataclass
class RawTrack:
    """An object's logged observations: times (s, scene time), box centre (m) and yaw (rad)."""

    instance_token: str
    category: str
    length: float
    width: float
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray | None = None


@dataclass
class RawStopLine:
    """A stop line the path crosses, with its entry edge along the path (m) and its exit edge
    (``s_exit``, m; ``None``: a line without depth, = ``s``)."""

    token: str
    stop_line_type: str
    s: float
    s_exit: float | None = None


def project_track(raw: RawTrack, path: FrenetPath, params: SceneBuildParams) -> ObstacleTrack:
    """Project a raw track onto the path; its speed comes from its own s(t)."""
    order = np.argsort(raw.t)
    t = np.asarray(raw.t, dtype=float)[order]
    x = np.asarray(raw.x, dtype=float)[order]
    y = np.asarray(raw.y, dtype=float)[order]
    s, d = path.project(np.column_stack([x, y]))
    if len(t) >= 2:
        _, v, _ = local_poly_derivatives(t, s, window=params.track_speed_window, order=1)
    else:
        v = np.zeros(1)
    if raw.yaw is not None:
        yaw = np.asarray(raw.yaw, dtype=float)[order]
    elif len(t) >= 2:  # heading from the motion where it moves, else along the path
        dx, dy = np.gradient(x, t), np.gradient(y, t)
        moving = np.hypot(dx, dy) > 0.5
        yaw = np.where(moving, np.arctan2(dy, dx), path.heading_at(s))
    else:
        yaw = path.heading_at(s)
    yaw_rel = wrap_angle(yaw - path.heading_at(s))
    return ObstacleTrack(instance_token=raw.instance_token, category=raw.category,
                         length=float(raw.length), width=float(raw.width), t=t, s=s, d=d, v=v,
                         yaw_rel=yaw_rel, x=x, y=y)


def preceding_vehicle(obstacles: tuple[ObstacleTrack, ...], t: float, ego_front_s: float,
                      corridor_half_width: float, *, include_pedestrians: bool = False,
                      min_gap: float = 0.0) -> tuple[ObstacleTrack | None, float]:
    """Nearest object ahead of the front bumper inside the corridor at time ``t``.

    Vehicles only unless ``include_pedestrians``. An object qualifies when its bumper gap
    (rear bumper minus ego front, along the path) exceeds ``min_gap`` and ``|d| - w/2`` is
    below the corridor half-width. Returns ``(track, gap)`` or ``(None, nan)``.
    """
    best, best_gap = None, np.inf
    for ob in obstacles:
        if not (ob.is_vehicle or (include_pedestrians and ob.is_pedestrian)):
            continue
        if not ob.observed_at(t):
            continue
        s, d, _, _ = ob.state_at(t)
        gap = s - ob.length / 2 - ego_front_s
        if gap > min_gap and abs(d) - ob.width / 2 < corridor_half_width and gap < best_gap:
            best, best_gap = ob, gap
    return (best, float(best_gap)) if best is not None else (None, float("nan"))


def stop_line_binding(sl: RawStopLine, t: np.ndarray, front_s: np.ndarray, v: np.ndarray,
                      params: SceneBuildParams) -> StopLine:
    """Binding interval of a stop line from the logged ego (SPEC §1).

    It binds from the scene start while the logged driver was stopped at or before it (front
    bumper within ``queue_distance`` before the entry edge, inside the polygon — map polygons are
    areas, a driver often waits inside one — or at most ``overshoot`` past its exit edge) and is
    released when the driver moved off (speed back above ``stop_speed``) for the last time. Its
    ``s_overrun`` is the exit edge, or the front bumper's position at the release if further.
    """
    s_exit = float(sl.s if sl.s_exit is None else max(sl.s_exit, sl.s))
    stopped = (v < params.stop_speed) & (front_s >= sl.s - params.queue_distance) & (
        front_s <= s_exit + params.overshoot)
    if not stopped.any():
        return StopLine(token=sl.token, s=float(sl.s), stop_line_type=sl.stop_line_type)

    last = int(np.flatnonzero(stopped)[-1])
    if last + 1 < len(t):
        v0, v1 = v[last], v[last + 1]
        frac = (params.stop_speed - v0) / (v1 - v0) if v1 > v0 else 1.0
        release = float(t[last] + np.clip(frac, 0.0, 1.0) * (t[last + 1] - t[last]))
    else:  # still stopped at the end of the log: binds for the whole scene
        release = float(t[-1]) + 1.0
    # the log itself never overruns: past the exit edge, the line ends where the driver's front
    # bumper was when the line was released (it creeps on below stop_speed until then)
    s_overrun = max(s_exit, float(np.max(front_s[stopped])), float(np.interp(release, t, front_s))) + 1e-6
    return StopLine(token=sl.token, s=float(sl.s), stop_line_type=sl.stop_line_type,
                    bind_start=float(t[0]), bind_end=release, s_overrun=s_overrun)


def assemble_scene(*, token: str, name: str, location: str, description: str, tags: SceneTags,
                   timestamps_us: np.ndarray, ego_x: np.ndarray, ego_y: np.ndarray,
                   ego_yaw: np.ndarray | None, tracks: list[RawTrack],
                   stop_lines: list[RawStopLine] | None = None,
                   stop_line_polygons: list[tuple[str, str, object]] | None = None,
                   images: list[str | None], can_speed: tuple[np.ndarray, np.ndarray] | None = None,
                   ego: EgoGeometry | None = None, params: SceneBuildParams | None = None,
                   path_ahead: np.ndarray | None = None, source: str = "nuscenes") -> Scene:
    """Build the scene. ``timestamps_us``: keyframe times (µs, int). ``can_speed``: ``(t, v)``,
    CAN-bus speed (m/s) at scene times (s), used for ego speed when given. ``stop_line_polygons``:
    ``(token, type, shapely polygon)`` whose entry edge along the path is computed here.
    ``path_ahead``: points continuing the path beyond the last pose (see ``build_path``)."""
    params = params or SceneBuildParams()
    ego = ego or EgoGeometry()
    ts = np.asarray(timestamps_us, dtype=np.int64)
    t = (ts - ts[0]) / 1e6
    ex, ey = np.asarray(ego_x, dtype=float), np.asarray(ego_y, dtype=float)
    yaw = np.asarray(ego_yaw, dtype=float) if ego_yaw is not None else None
    path = build_path(ex, ey, yaw, ahead=path_ahead)
    es, ed = path.project(np.column_stack([ex, ey]))
    if yaw is None:
        yaw = path.heading_at(es)
    _, ev, ea = local_poly_derivatives(t, es, window=params.ego_speed_window, order=2)
    ev = np.maximum(ev, 0.0)
    speed_source = "savgol"
    notes: tuple[str, ...] = ()
    back = np.diff(es) < -0.5  # keyframe steps backwards along the path (m): the ego reverses
    if back.any():
        notes += (f"the ego reverses: its position along the path falls by {float(-np.diff(es)[back].sum()):.1f} m "
                  f"over {int(back.sum())} keyframe step(s) ({_spans(t[1:][back])}); the path follows its forward "
                  f"motion only and the plant cannot reverse, so the logged speed reads 0 there",)
    if can_speed is not None:
        ct, cv = (np.asarray(a, dtype=float) for a in can_speed)
        bracketed, nearest = can_coverage(t, ct)
        covered = bracketed | (nearest >= 0)
        # a file in another unit (m/s or mph written for km/h) is 3.6× / 1.6× off the poses' speed
        moving = bracketed & (ev > CAN_CHECK_SPEED)
        ratio = float(np.interp(t[moving], ct, cv).sum() / ev[moving].sum()) if moving.sum() >= 3 else 1.0
        if not 1 / CAN_MAX_RATIO <= ratio <= CAN_MAX_RATIO:
            notes += (f"CAN-bus speed not used: the vehicle_monitor speeds are {ratio:.2f}× the speed of the ego "
                      f"poses (over {int(moving.sum())} keyframes while moving; 0.28× would be m/s, 0.62× mph "
                      f"written for km/h) — the speed is the Savitzky–Golay fit of s(t); fix vehicle_speed (km/h)",)
        else:
            if covered.any():
                _, ca, _ = local_poly_derivatives(ct, cv, window=1.0, order=1)
                # beside a silence or an end: the nearest message within CAN_HOLD held (not a bridge),
                # farther the poses' Savitzky–Golay fit (nuScenes' first message comes ≈ 0.5 s after
                # the first keyframe: held, it gave the speed of half a second later as the initial
                # state — 14.0 for 15.0 m/s braking at 2 m/s²; extrapolated with its slope it was worse
                # than the fit on the synthetic sets)
                j = np.maximum(nearest, 0)
                held = (nearest >= 0) & (np.abs(t - ct[j]) <= CAN_HOLD)
                ev = np.where(bracketed, np.interp(t, ct, cv), np.where(held, cv[j], ev))
                ea = np.where(bracketed, np.interp(t, ct, ca), np.where(held, ca[j], ea))
                speed_source = "can_bus"
            if not covered.all():
                notes += (f"CAN-bus speed: the vehicle_monitor messages ({ct[0]:.1f}–{ct[-1]:.1f} s) cover "
                         f"{int(covered.sum())} of {len(t)} keyframes (none within {CAN_MAX_EDGE:g} s, or a "
                         f"silence over {CAN_MAX_SPACING:g} s); the speed at the other "
                         f"{int((~covered).sum())} ({_spans(t[~covered])}) is the Savitzky–Golay fit of s(t)",)
    obstacles = tuple(project_track(r, path, params) for r in tracks)
    front = es + ego.rear_axle_to_front
    leaders: list[str | None] = []
    gaps = np.full(len(t), np.nan)
    for i, ti in enumerate(t):
        ob, gap = preceding_vehicle(obstacles, float(ti), float(front[i]), params.corridor_half_width)
        leaders.append(ob.instance_token if ob is not None else None)
        gaps[i] = gap
    raw_sl = list(stop_lines or [])
    for tok, typ, poly in stop_line_polygons or []:
        extent = stop_line_extent(path, poly)
        if extent is not None:
            raw_sl.append(RawStopLine(token=tok, stop_line_type=typ, s=extent[0], s_exit=extent[1]))
    lo, hi = es[0] - 5.0, es[-1] + 60.0
    sls = tuple(sorted((stop_line_binding(sl, t, front, ev, params) for sl in raw_sl
                        if lo <= sl.s <= hi), key=lambda s_: s_.s))
    return Scene(token=token, name=name, location=location, description=description, tags=tags,
                 t=t, timestamps_us=ts, ego_x=ex, ego_y=ey, ego_yaw=yaw, path=path, ego_s=es,
                 ego_d=ed, ego_v=ev, ego_a=ea, speed_source=speed_source, obstacles=obstacles,
                 stop_lines=sls, images=tuple(images), leader_tokens=tuple(leaders),
                 leader_gap=gaps, ego=ego, source=source, data_notes=notes)


#: vehicle_monitor is a 2 Hz message: a keyframe farther than this from every message, or inside a
#: silence longer than CAN_MAX_SPACING, takes its speed from the poses instead (a file that starts
#: late or has a hole would otherwise hold or bridge a wrong speed over seconds)
CAN_MAX_EDGE = 0.6
#: s: beside its first or last message (or a silence) the CAN-bus speed is held this far; a keyframe
#: farther from it (within CAN_MAX_EDGE) takes the poses' fit, which is closer than a speed held
#: for half a second (its v0 error on the synthetic sets with the first 0.48 s of messages removed,
#: RMS: held 0.12–0.15 m/s, the fit 0.08)
CAN_HOLD = 0.1
CAN_MAX_SPACING = 1.5
#: the CAN-bus speed is not used when it is more than this factor off the poses' speed (summed over
#: the keyframes it brackets where the poses give above CAN_CHECK_SPEED m/s): another unit, not wheel slip
CAN_MAX_RATIO = 1.4  # m/s or mph written for km/h: 0.28× or 0.62×
CAN_CHECK_SPEED = 2.0  # a creeping ego's fitted pose speed is too uncertain to compare


def can_coverage(t: np.ndarray, ct: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How the CAN-bus messages at times ``ct`` (s, sorted) give the speed at keyframe times
    ``t`` (s): ``bracketed`` (bool) — between two messages at most ``CAN_MAX_SPACING`` apart
    (interpolated); else ``nearest`` — the index of a message within ``CAN_MAX_EDGE`` (before the
    first, after the last, or at the edge of a silence: its value held up to ``CAN_HOLD`` from it,
    the poses' fit farther), −1 when there is none (the speed then comes from the poses)."""
    t, ct = np.asarray(t, dtype=float), np.asarray(ct, dtype=float)
    if not len(ct):
        return np.zeros(len(t), dtype=bool), np.full(len(t), -1)
    i = np.searchsorted(ct, t)
    li, ri = np.clip(i - 1, 0, len(ct) - 1), np.clip(i, 0, len(ct) - 1)
    bracketed = (i > 0) & (i < len(ct)) & (ct[ri] - ct[li] <= CAN_MAX_SPACING)
    j = np.where(np.abs(t - ct[li]) <= np.abs(ct[ri] - t), li, ri)
    nearest = np.where(~bracketed & (np.abs(t - ct[j]) <= CAN_MAX_EDGE), j, -1)
    return bracketed, nearest


def _spans(ts: np.ndarray, step: float = 0.6) -> str:
    """``"0.0–7.5 s, 12.0–13.5 s"``: the runs of times ``ts`` (sorted) with gaps ≤ ``step``."""
    out, start = [], None
    for k, x in enumerate(ts):
        if start is None:
            start = x
        if k == len(ts) - 1 or ts[k + 1] - x > step:
            out.append(f"{start:.1f}–{x:.1f} s" if x > start else f"{x:.1f} s")
            start = None
    return ", ".join(out)


def stop_line_extent(path: FrenetPath, polygon) -> tuple[float, float] | None:
    """Arc lengths ``(entry, exit)`` where the path first enters ``polygon`` (a shapely polygon)
    and leaves it again (the end of that first stretch inside), or ``None``."""
    from shapely.geometry import LineString, Point

    line = LineString(path.xy)
    inter = line.intersection(polygon)
    if inter.is_empty:
        return None
    pieces = [[line.project(Point(c)) for c in getattr(g, "coords", [])] for g in getattr(inter, "geoms", [inter])]
    pieces = [p for p in pieces if p]
    if not pieces:
        return None
    first = min(pieces, key=min)
    # shapely's arc length starts at the path's first vertex; shift to the path's s origin
    return float(min(first) + path.s[0]), float(max(first) + path.s[0])


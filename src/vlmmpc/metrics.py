"""Scene metrics (SPEC §7).

Metrics are small pure functions of arrays: they take per-keyframe (or per-control-step) numpy
arrays and return numbers. Units are SI throughout (m, s, m/s, m/s²); positions are in the global
frame unless a function says otherwise. No I/O here: loaders (e.g.
:func:`vlmmpc.data.authors_csv.pet_paper_from_authors_csv`) build the arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

__all__ = [
    "METRICS", "comfort", "completion_summary", "drac", "first_collision", "jerk", "jerk_rms",
    "latency_summary", "line_crossings", "max_abs", "min_headway", "min_pet", "pet_paper", "pet_profile",
    "progress_ratio", "register", "rms", "rms_acc_logged", "scalar_metrics", "time_headway",
    "ttc",
]


def pet_paper(t: np.ndarray, ego_xy: np.ndarray, lead_xy: np.ndarray, *,
              nominal_dt: float | None = 0.5) -> float:
    """The VLM-MPC authors' "PET", exactly as their code computed it — for comparison only.

    This is **not** a post-encroachment time. It is a *centre time-headway*: at every keyframe
    ``i`` that has a front vehicle, the Euclidean distance (global frame) between the ego
    position and the front vehicle's position (box centre; the ego pose is the rear axle, no
    box lengths are subtracted) is divided by the ego speed taken from a *forward* difference of
    consecutive ego positions over a fixed ``nominal_dt`` (the authors used 0.5 s, not the real
    keyframe spacing of 0.40–0.60 s):

        h_i = |lead_xy[i] - ego_xy[i]| / (|ego_xy[i+1] - ego_xy[i]| / nominal_dt)

    and the scene value is ``min_i h_i``. Because it measures centre distance it never reaches
    0 and is blind to collisions (boxes overlap long before the centres meet), and a leader at the
    side (the authors' ±2 m band) counts as well. Use the proper PET metric for safety; this one
    exists so the paper's numbers can be reproduced.

    Parameters
    ----------
    t : (T,) keyframe times, s, strictly increasing. Only used for validation, and for the real
        spacing when ``nominal_dt`` is ``None``.
    ego_xy : (T, 2) ego positions, m.
    lead_xy : (T, 2) front-vehicle positions, m; a row with NaN means "no front vehicle" and is
        ignored.
    nominal_dt : the time step the forward difference is divided by, s (0.5 reproduces the
        authors); ``None`` uses the real ``t[i+1] - t[i]`` instead.

    Keyframes without a front vehicle, the last keyframe (no forward difference) and keyframes
    where the ego speed is zero or not finite are ignored. Returns NaN when no keyframe is left.
    """
    t = np.asarray(t, dtype=float)
    ego = np.asarray(ego_xy, dtype=float)
    lead = np.asarray(lead_xy, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t must be 1-D (T,), got shape {t.shape}")
    n = len(t)
    if ego.shape != (n, 2) or lead.shape != (n, 2):
        raise ValueError(f"ego_xy and lead_xy must have shape ({n}, 2) to match t, got "
                         f"{ego.shape} and {lead.shape}")
    if n >= 2 and not np.all(np.diff(t) > 0):
        raise ValueError("t must be strictly increasing")
    if n < 2:
        return float("nan")
    if nominal_dt is None:
        dt = np.diff(t)
    else:
        if not (np.isfinite(nominal_dt) and nominal_dt > 0):
            raise ValueError(f"nominal_dt must be a positive number or None, got {nominal_dt!r}")
        dt = np.full(n - 1, float(nominal_dt))
    step = np.hypot(*np.diff(ego, axis=0).T)  # (T-1,)
    speed = step / dt
    dist = np.hypot(*(lead[:-1] - ego[:-1]).T)  # the last keyframe has no forward difference
    ok = np.isfinite(dist) & np.isfinite(speed) & (speed > 0)
    if not ok.any():
        return float("nan")
    return float(np.min(dist[ok] / speed[ok]))


# ---------------------------------------------------------------------------------------------
# Post-encroachment time (car following)
# ---------------------------------------------------------------------------------------------

PET_STEP = 0.25
"""Spacing of the path points at which :func:`pet_profile` evaluates PET, m."""
#: m/s: a leader's rear bumper passing a point slower than this did not *leave* it (a stopped car's
#: annotation jitter; SceneBuildParams.stop_speed): no PET there
PET_LEADER_MOVING = 0.5


def _track(t: np.ndarray, pos: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(t, pos)`` with non-finite samples dropped (raw positions, not monotone)."""
    t = np.asarray(t, dtype=float)
    pos = np.asarray(pos, dtype=float)
    if t.ndim != 1 or pos.shape != t.shape:
        raise ValueError(f"{name}: time and position must be 1-D of the same length, got "
                         f"{t.shape} and {pos.shape}")
    ok = np.isfinite(t) & np.isfinite(pos)
    t, pos = t[ok], pos[ok]
    if len(t) >= 2 and not np.all(np.diff(t) > 0):
        raise ValueError(f"{name}: times must be strictly increasing")
    return t, pos


def _first_reach(t: np.ndarray, pos: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Time a non-decreasing ``pos(t)`` first reaches each ``p`` (``pos[0] <= p <= pos[-1]``),
    by linear interpolation between the samples that bracket it."""
    if len(pos) == 1:
        return np.full(p.shape, t[0])
    i = np.searchsorted(pos, p, side="left")  # first sample with pos >= p
    j = np.clip(i, 1, len(pos) - 1)
    lo, hi = pos[j - 1], pos[j]
    den = np.where(hi > lo, hi - lo, 1.0)  # i >= 1 implies pos[i-1] < p <= pos[i], so hi > lo
    out = t[j - 1] + (p - lo) / den * (t[j] - t[j - 1])
    return np.where(i == 0, t[0], out)


def _leaves(t: np.ndarray, pos: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Time a non-decreasing ``pos(t)`` (a leader's rear bumper) *leaves* each ``p``: the last
    moment it is at or behind ``p``, by linear interpolation up to the first sample beyond it —
    the end of a stop at ``p``, not its start (the last sample for ``p = pos[-1]`` reached while
    moving). NaN where it never gets beyond ``p`` within the samples, or passes it slower than
    ``PET_LEADER_MOVING``: a parked car never left the point its rear stands on, and the few
    centimetres its annotation jitters are no leaving (audit of 2026-12-25: it gave PET = "ego
    arrives" − "car first annotated", or "− the jitter's keyframe", false near misses)."""
    n = len(pos)
    if n < 2:
        return np.full(np.shape(p), np.nan)
    i = np.searchsorted(pos, p, side="right")  # first sample with pos > p
    at_end = (i == n) & (p <= pos[-1])  # the last sample's own position
    j = np.clip(np.where(at_end, n - 1, i), 1, n - 1)
    lo, hi = pos[j - 1], pos[j]
    span = t[j] - t[j - 1]
    den = np.where(hi > lo, hi - lo, 1.0)
    out = t[j - 1] + (p - lo) / den * span
    moving = (hi - lo) >= PET_LEADER_MOVING * span
    return np.where(((i < n) | at_end) & moving, np.where(i == 0, t[0], out), np.nan)


def pet_profile(t_ego: np.ndarray, front_s: np.ndarray, t_lead: np.ndarray, rear_s: np.ndarray,
                *, step: float = PET_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Car-following post-encroachment time along the path.

    For path points ``p`` (every ``step`` m, plus the far end of the range) over the stretch
    that *both* the leader's rear bumper and the ego's front bumper passed within their time
    windows,

        PET(p) = t_ego_front_reaches(p) − t_leader_rear_passes(p),

    where each crossing time is found by linear interpolation of the *monotone* (cumulative
    maximum) position, so a noisy track that jitters backwards still has one crossing time per
    point. A leader's rear bumper passing ``p`` is the moment the leader has left ``p`` (where it
    stood at ``p``, the end of that stop; points it never got beyond have no PET).
    Negative values mean the ego front reached ``p`` before the leader had left it — the boxes
    overlapped (a collision).

    Parameters
    ----------
    t_ego : (T,) ego times, s, strictly increasing.
    front_s : (T,) along-path position of the ego front bumper, m.
    t_lead : (K,) leader times, s, strictly increasing (one followed segment of its track).
    rear_s : (K,) along-path position of the leader's rear bumper, m.
    step : spacing of the evaluation points, m.

    Non-finite samples are dropped. Points the leader had passed before its window started
    (``p < rear_s[0]``) are excluded: their crossing time is unknown. Returns ``(p, pet)``,
    both (P,) float arrays, m and s; both empty when the two ranges do not overlap.
    """
    _check_step(step)
    return _grid_profile(_pet_tracks(t_ego, front_s, t_lead, rear_s), step)


def _check_step(step: float) -> None:
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step must be a positive number, got {step!r}")


def _grid_profile(tracks, step: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pet_profile` on the tracks of :func:`_pet_tracks` (None: empty)."""
    if tracks is None:
        return np.empty(0), np.empty(0)
    return _pet_at(tracks, _grid_points(tracks[4], tracks[5], step))


def _grid_points(lo: float, hi: float, step: float) -> np.ndarray:
    """Path points every ``step`` m from ``lo``, and ``hi`` itself."""
    p = lo + step * np.arange(int(np.floor((hi - lo) / step + 1e-9)) + 1)
    return np.append(p, hi) if hi - p[-1] > 1e-9 else p


def _pet_at(tracks, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(p, PET(p))`` on the tracks of :func:`_pet_tracks`, the points the leader never left
    (it stands there, or passed them too slowly: :func:`_leaves`) left out."""
    te, fe, tl, rl = tracks[:4]
    pet = _first_reach(te, fe, p) - _leaves(tl, rl, p)
    ok = np.isfinite(pet)
    return p[ok], pet[ok]


def _pet_tracks(t_ego, front_s, t_lead, rear_s):
    """The monotone tracks of :func:`pet_profile` and their common range ``(lo, hi)``, or None."""
    te, fe = _track(t_ego, front_s, "ego")
    tl, rl = _track(t_lead, rear_s, "leader")
    if len(te) == 0 or len(tl) == 0:
        return None
    fe = np.maximum.accumulate(fe)
    rl = np.maximum.accumulate(rl)
    lo = max(fe[0], rl[0])
    hi = min(fe[-1], rl[-1])
    return None if hi < lo else (te, fe, tl, rl, lo, hi)


def _candidate_profile(tracks, step: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_grid_profile` with the tracks' own sample positions in the range added: PET is
    linear in ``p`` between them (both crossing times are), so its minimum is at one of them —
    a dip between two grid points away from the grid's lowest was missed (3.6 ms on a scene)."""
    _, fe, _, rl, lo, hi = tracks
    return _pet_at(tracks, np.union1d(_grid_points(lo, hi, step),
                                      np.concatenate([fe[(fe >= lo) & (fe <= hi)], rl[(rl >= lo) & (rl <= hi)]])))


def _refined_min(tracks, p: np.ndarray, pet: np.ndarray, keep_negative: bool) -> float:
    """The minimum of PET near the grid's smallest value, re-evaluated every step/25 over the
    two grid intervals around it (PET is piecewise smooth between the tracks' samples, so the
    grid alone can miss the minimum by up to ≈ the time to cover a step). ``tracks``: those of
    :func:`_pet_tracks` that gave ``(p, pet)``."""
    ok = pet if keep_negative else pet[pet >= 0.0]
    best = float(np.min(ok))
    lo, hi = tracks[4], tracks[5]
    i = int(np.flatnonzero(pet == best)[0])
    a, b = max(lo, p[max(i - 1, 0)]), min(hi, p[min(i + 1, len(p) - 1)])
    if b <= a:
        return best
    _, fine = _pet_at(tracks, np.linspace(a, b, 51))
    if not keep_negative:
        fine = fine[fine >= 0.0]
    return min(best, float(np.min(fine))) if len(fine) else best


def _overlaps(t_ego: np.ndarray, front_s: np.ndarray, t_lead: np.ndarray,
              rear_s: np.ndarray) -> bool:
    """Whether the ego front bumper is at or beyond the leader's rear bumper at any common
    time (either track's samples inside both windows; positions interpolated linearly)."""
    te, fe = _track(t_ego, front_s, "ego")
    tl, rl = _track(t_lead, rear_s, "leader")
    if len(te) == 0 or len(tl) == 0:
        return False
    a, b = max(te[0], tl[0]), min(te[-1], tl[-1])
    if b < a:
        return False
    tt = np.union1d(te[(te >= a) & (te <= b)], tl[(tl >= a) & (tl <= b)])
    if len(tt) == 0:
        return False
    return bool(np.any(np.interp(tt, tl, rl) - np.interp(tt, te, fe) <= 0.0))


def min_pet(t_ego: np.ndarray, front_s: np.ndarray,
            leaders: Iterable[tuple[np.ndarray, np.ndarray]], *, collided: bool = False,
            contacts_known: bool = False, step: float = PET_STEP) -> float:
    """Scene PET: the minimum of :func:`pet_profile` over every followed leader segment, s.

    ``leaders`` yields ``(t_lead, rear_s)`` pairs of (K,) arrays — one per leader *segment*:
    a followed object's track restricted to the times it was followed (the same object
    followed twice gives two segments). Each segment's minimum over the ``step`` grid is refined
    every ``step``/25 around it (the grid alone could miss it by ≈ the time to cover ``step``,
    ≈ 2 ms). The result is clamped at 0. It is 0 when ``collided`` is true (an at-fault contact
    with a vehicle or road user).

    ``contacts_known``: whether ``collided`` comes from a contact test of the boxes (the
    simulator's, :mod:`vlmmpc.sim.contacts`). Then PET is 0 *only* on such a contact (SPEC §7):
    where the bumpers overlap along the path without one — the ego reached a car it was not at
    fault for (one that cut in against its side, one rolling back into it) — those points
    (PET < 0) are left out, and the contact is counted in ``contacts_not_at_fault``. Without it
    (plain arrays), the ego front bumper at or beyond a followed leader's rear bumper at some
    common time is taken for the contact and gives 0 (a drive-through is never missed).

    Returns NaN — "no car-following" — when there is no leader segment or no segment overlaps
    the ego's path range (and there was no collision).
    """
    if collided:
        return 0.0
    best = float("nan")
    for t_lead, rear_s in leaders:
        if not contacts_known and _overlaps(t_ego, front_s, t_lead, rear_s):
            return 0.0
        _check_step(step)
        tracks = _pet_tracks(t_ego, front_s, t_lead, rear_s)
        p, pet = _candidate_profile(tracks, step) if tracks is not None else (np.empty(0), np.empty(0))
        if len(pet) and (not contacts_known or np.any(pet >= 0.0)):
            m = _refined_min(tracks, p, pet, keep_negative=not contacts_known)
            best = m if np.isnan(best) else min(best, m)
    return best if np.isnan(best) else max(best, 0.0)


# ---------------------------------------------------------------------------------------------
# Surrogate safety measures
# ---------------------------------------------------------------------------------------------


def time_headway(gap: np.ndarray, v_ego: np.ndarray, *, v_min: float = 0.1) -> np.ndarray:
    """Bumper time-headway ``gap / v_ego``, s, elementwise (arrays broadcast).

    ``gap``: bumper-to-bumper gap to the followed obstacle, m (NaN where none).
    ``v_ego``: ego speed, m/s. Where ``v_ego < v_min`` the headway is ``inf`` (standing still);
    where ``gap`` or ``v_ego`` is NaN it is NaN. A negative gap (overlap) gives a negative
    headway: collisions are reported separately (:func:`first_collision`).
    """
    gap = np.asarray(gap, dtype=float)
    v = np.asarray(v_ego, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(v < v_min, np.inf, gap / np.where(v < v_min, 1.0, v))
    return np.where(np.isnan(gap) | np.isnan(v), np.nan, out)


def min_headway(gap: np.ndarray, v_ego: np.ndarray, *, v_min: float = 0.1) -> float:
    """Minimum of :func:`time_headway` over the samples, s, never below 0 (a gap ≤ 0 — the ego
    reached the obstacle — is a headway of 0, not a negative number); NaN when no sample has an
    obstacle, ``inf`` when the ego stood still whenever it had one."""
    h = time_headway(gap, v_ego, v_min=v_min)
    return max(float(np.nanmin(h)), 0.0) if np.any(~np.isnan(h)) else float("nan")


#: closing speeds at or below this (m/s) are "not closing" for TTC and DRAC: two stopped road users
#: differ by round-off in their fitted speeds (≈ 1e-15 m/s), which read as a TTC of 0 or 1e13 s
CLOSING_TOL = 1e-3


def ttc(gap: np.ndarray, v_ego: np.ndarray, v_lead: np.ndarray) -> np.ndarray:
    """Time to collision ``gap / (v_ego − v_lead)``, s, where the ego closes in (closing speed
    > ``CLOSING_TOL``), else ``inf``; elementwise, arrays broadcast.

    ``gap``: bumper gap, m; ``v_ego``/``v_lead``: along-path speeds, m/s. NaN inputs (no
    obstacle) give NaN. A gap ≤ 0 while closing gives 0 (already in contact).
    """
    gap = np.asarray(gap, dtype=float)
    closing = np.asarray(v_ego, dtype=float) - np.asarray(v_lead, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = closing > CLOSING_TOL
        out = np.where(ok, np.maximum(gap, 0.0) / np.where(ok, closing, 1.0), np.inf)
    return np.where(np.isnan(gap) | np.isnan(closing), np.nan, out)


def drac(gap: np.ndarray, v_ego: np.ndarray, v_lead: np.ndarray) -> np.ndarray:
    """Deceleration rate to avoid a crash ``(v_ego − v_lead)² / (2·gap)``, m/s², where the ego
    closes in (faster by more than ``CLOSING_TOL``) and ``gap > 0``, else 0; elementwise, arrays
    broadcast.

    NaN inputs (no obstacle) give NaN. A gap ≤ 0 gives 0 here (no finite deceleration helps):
    collisions are reported separately (:func:`first_collision`), never through DRAC.
    """
    gap = np.asarray(gap, dtype=float)
    closing = np.asarray(v_ego, dtype=float) - np.asarray(v_lead, dtype=float)
    ok = (closing > CLOSING_TOL) & (gap > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(ok, closing**2 / (2.0 * np.where(ok, gap, 1.0)), 0.0)
    return np.where(np.isnan(gap) | np.isnan(closing), np.nan, out)


# ---------------------------------------------------------------------------------------------
# Smoothness and comfort
# ---------------------------------------------------------------------------------------------

NUPLAN_LON_ACC_MIN = -4.05
NUPLAN_LON_ACC_MAX = 2.40
NUPLAN_LON_JERK_MAX = 4.13


def rms(a: np.ndarray) -> float:
    """Root mean square ``sqrt(mean(a²))`` of the finite samples (equal weights: meant for a
    uniform control rate), in the unit of ``a``; NaN when there is none."""
    a = np.asarray(a, dtype=float).ravel()
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if len(a) else float("nan")


def jerk(t: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Jerk by first difference ``diff(a) / diff(t)``, m/s³, shape (T−1,) for (T,) inputs
    (``t`` in s, strictly increasing; ``a`` in m/s²). Value ``k`` belongs to the interval
    ``[t[k], t[k+1]]``."""
    t = np.asarray(t, dtype=float)
    a = np.asarray(a, dtype=float)
    if t.ndim != 1 or a.shape != t.shape:
        raise ValueError(f"t and a must be 1-D of the same length, got {t.shape} and {a.shape}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise ValueError("t must be strictly increasing")
    return np.diff(a) / dt


def jerk_rms(t: np.ndarray, a: np.ndarray) -> float:
    """RMS of :func:`jerk`, m/s³; NaN with fewer than two samples."""
    return rms(jerk(t, a))


def max_abs(a: np.ndarray) -> float:
    """``max |a|`` over the finite samples; NaN when there is none."""
    a = np.abs(np.asarray(a, dtype=float).ravel())
    a = a[np.isfinite(a)]
    return float(a.max()) if len(a) else float("nan")


def rms_acc_logged(t: np.ndarray, v: np.ndarray, *, window: float = 2.5) -> float:
    """RMS acceleration of a *logged* trajectory, m/s², from its smoothed speed.

    ``t`` (T,) keyframe times, s (non-uniform, ~2 Hz); ``v`` (T,) speed, m/s. The acceleration
    is the first derivative of a local quadratic (non-uniform Savitzky–Golay) fit of ``v`` over
    ``±window/2`` s (:func:`vlmmpc.data.frenet.local_poly_derivatives`), then :func:`rms`.

    This is the true value. The authors divided second differences of position by ``dt``
    instead of ``dt²`` (with ``dt = 0.5`` s) and so reported half of it (SPEC §7): compare
    with their "Real-world" row accordingly. (A helper for a raw logged speed: ``metrics.csv``'s
    logged ``rms_acc`` is the RMS of the scene's acceleration trace, already smoothed, SPEC §1 —
    re-fitting a speed that is itself a Savitzky–Golay fit would smooth it twice.)
    """
    from vlmmpc.data.frenet import local_poly_derivatives

    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if t.ndim != 1 or v.shape != t.shape:
        raise ValueError(f"t and v must be 1-D of the same length, got {t.shape} and {v.shape}")
    ok = np.isfinite(t) & np.isfinite(v)
    if ok.sum() < 2:
        return float("nan")
    _, acc, _ = local_poly_derivatives(t[ok], v[ok], window=window, order=2)
    return rms(acc)


def comfort(t: np.ndarray, a: np.ndarray, *, lon_min: float = NUPLAN_LON_ACC_MIN,
            lon_max: float = NUPLAN_LON_ACC_MAX, jerk_max: float = NUPLAN_LON_JERK_MAX
            ) -> dict[str, Any]:
    """nuPlan longitudinal comfort check of an acceleration trace.

    ``t`` (T,) s; ``a`` (T,) m/s². Bounds are inclusive: ``lon_min ≤ a ≤ lon_max`` (m/s²) and
    ``|jerk| ≤ jerk_max`` (m/s³), jerk by first difference (:func:`jerk`, unfiltered, at the
    sample rate). Returns ``lon_acc_ok``, ``jerk_ok``, ``comfortable`` (bools; a check with no
    samples passes vacuously) and ``max_lon_acc``, ``min_lon_acc``, ``max_abs_jerk`` (floats,
    NaN with no samples).
    """
    a = np.asarray(a, dtype=float)
    fa = a[np.isfinite(a)]
    j = jerk(t, a)
    mx = float(fa.max()) if len(fa) else float("nan")
    mn = float(fa.min()) if len(fa) else float("nan")
    mj = max_abs(j)
    lon_ok = not (mx > lon_max or mn < lon_min)
    jerk_ok = not (mj > jerk_max)
    return {"lon_acc_ok": bool(lon_ok), "jerk_ok": bool(jerk_ok),
            "comfortable": bool(lon_ok and jerk_ok),
            "max_lon_acc": mx, "min_lon_acc": mn, "max_abs_jerk": mj}


# ---------------------------------------------------------------------------------------------
# Collisions, progress
# ---------------------------------------------------------------------------------------------


def first_collision(t: np.ndarray, gap: np.ndarray, v: np.ndarray) -> tuple[float, float] | None:
    """``(time, ego speed)`` — s, m/s — of the first sample with bumper ``gap ≤ 0`` m (NaN
    gaps, i.e. no obstacle, are ignored); ``None`` when the gap never closes. Inputs (T,)."""
    t = np.asarray(t, dtype=float)
    gap = np.asarray(gap, dtype=float)
    v = np.asarray(v, dtype=float)
    if not (t.shape == gap.shape == v.shape) or t.ndim != 1:
        raise ValueError(f"t, gap and v must be 1-D of the same length, got {t.shape}, "
                         f"{gap.shape}, {v.shape}")
    hit = np.flatnonzero(gap <= 0.0)  # NaN compares False
    if len(hit) == 0:
        return None
    i = int(hit[0])
    return float(t[i]), float(v[i])


def line_crossings(t: np.ndarray, pos: np.ndarray, line: np.ndarray) -> list[tuple[float, int]]:
    """Times at which ``pos`` passes ``line`` from behind: every step ``k`` with
    ``pos[k] − line[k] ≤ 0 < pos[k+1] − line[k+1]``, the crossing time interpolated linearly
    between the two steps. Because the test is a sign change between consecutive samples, a
    crossing is found whatever the speed and wherever the grid falls; stopping short of the line
    (or exactly on it) is not a crossing.

    ``t``: (T,) times, s; ``pos``: (T,) e.g. the ego front bumper along the path, m; ``line``:
    (T,) the position of the line (a stop line, an object's near edge) at the same times, m.
    Returns ``[(t_cross, k), ...]`` in time order (s, the step before the crossing).
    """
    t = np.asarray(t, dtype=float)
    r = np.asarray(pos, dtype=float) - np.asarray(line, dtype=float)
    if not (t.shape == r.shape) or t.ndim != 1:
        raise ValueError(f"t, pos and line must be 1-D of the same length, got {t.shape}, {r.shape}")
    if len(t) < 2:
        return []
    ks = np.flatnonzero((r[:-1] <= 0.0) & (r[1:] > 0.0))  # NaN compares False
    return [(float(t[k] + (-r[k]) / (r[k + 1] - r[k]) * (t[k + 1] - t[k])), int(k)) for k in ks]


def progress_ratio(s_sim: np.ndarray, s_log: np.ndarray, *, min_log_distance: float = 1.0
                   ) -> float:
    """Distance driven in simulation over distance driven in the log,
    ``(s_sim[-1] − s_sim[0]) / (s_log[-1] − s_log[0])`` (dimensionless; along-path m over m).

    NaN when the log moved less than ``min_log_distance`` m (a standing log has no meaningful
    ratio) or either array is empty.
    """
    s_sim = np.asarray(s_sim, dtype=float)
    s_log = np.asarray(s_log, dtype=float)
    if len(s_sim) == 0 or len(s_log) == 0:
        return float("nan")
    d_log = float(s_log[-1] - s_log[0])
    if not np.isfinite(d_log) or d_log < min_log_distance:
        return float("nan")
    return float(s_sim[-1] - s_sim[0]) / d_log


# ---------------------------------------------------------------------------------------------
# Upper-layer calls: latency and completion
# ---------------------------------------------------------------------------------------------


def latency_summary(latencies: Iterable[float]) -> dict[str, float]:
    """Response-time summary of upper-layer calls, s: ``mean``, ``median``, ``p95`` (numpy's
    default linear percentile), ``max`` and ``n`` (the number of finite values). NaN values
    are ignored; with none left every statistic is NaN and ``n`` is 0."""
    x = np.asarray(list(latencies), dtype=float).ravel()
    x = x[np.isfinite(x)]
    if len(x) == 0:
        nan = float("nan")
        return {"mean": nan, "median": nan, "p95": nan, "max": nan, "n": 0}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(np.max(x)), "n": int(len(x))}


def completion_summary(first_attempt_valid: Iterable[bool],
                       final_valid_per_scene: Mapping[str, Iterable[bool]],
                       clamped: Iterable[bool] | Mapping[str, Iterable[bool]] | None = None
                       ) -> dict[str, Any]:
    """Completion rates of the upper layer (paper TABLES 6–7, SPEC §7).

    ``first_attempt_valid``: one bool per call — did the first answer, *as answered*, parse
    into parameters inside the bounds. ``final_valid_per_scene``: scene token → one bool per
    call of that scene — valid after the retries (``False`` = the fallback parameters were
    used). The flat per-call lists are in the order of the per-scene flags concatenated (the
    mapping's order). ``clamped``: optional — the accepted answer had to be clamped into the
    bounds (clamp mode); either one bool per call in that same flat order, or a mapping scene
    token → one bool per call like ``final_valid_per_scene`` (same scenes, same lengths).
    Clamping is a repair, not a valid answer (SPEC §7): a clamped call never counts as valid on
    the first attempt, whatever ``first_attempt_valid`` says, a scene with a clamped call is not
    all-valid, and clamped calls are counted in ``clamped``. All describe the same calls, so
    their lengths must agree (``ValueError`` otherwise).

    Returns ``call_completion`` (share of calls valid on the first attempt as answered, NaN with
    no calls), ``scene_completion`` (share of scenes whose every call was valid after retries
    and none clamped; a scene with no calls counts as complete; NaN with no scenes),
    ``n_calls``, ``n_scenes``, ``fallbacks`` (calls still invalid after retries), ``clamped``
    (calls whose answer was clamped) and ``all_failed`` (there were calls and none ended
    valid: the results equal the fallback's).
    """
    first = [bool(x) for x in first_attempt_valid]
    final = {k: [bool(x) for x in v] for k, v in final_valid_per_scene.items()}
    n_final = sum(len(v) for v in final.values())
    if n_final != len(first):
        raise ValueError(f"{len(first)} first-attempt flags but {n_final} per-scene flags: "
                         "both must describe the same calls")
    clamp_scene = _clamped_per_scene(clamped, final)
    clamp = [c for v in clamp_scene.values() for c in v]
    first = [f and not c for f, c in zip(first, clamp)]
    n_calls, n_scenes = len(first), len(final)
    fallbacks = sum(v.count(False) for v in final.values())
    complete = [all(v) and not any(clamp_scene[k]) for k, v in final.items()]
    return {
        "call_completion": sum(first) / n_calls if n_calls else float("nan"),
        "scene_completion": sum(complete) / n_scenes if n_scenes else float("nan"),
        "n_calls": n_calls,
        "n_scenes": n_scenes,
        "fallbacks": fallbacks,
        "clamped": sum(clamp),
        "all_failed": bool(n_calls) and fallbacks == n_calls,
    }


def _clamped_per_scene(clamped: Iterable[bool] | Mapping[str, Iterable[bool]] | None,
                       final: dict[str, list[bool]]) -> dict[str, list[bool]]:
    """``clamped`` of :func:`completion_summary` as scene → one bool per call, in ``final``'s
    order and shape (``ValueError`` when it describes other calls)."""
    if clamped is None:
        return {k: [False] * len(v) for k, v in final.items()}
    if isinstance(clamped, Mapping):
        per = {k: [bool(x) for x in v] for k, v in clamped.items()}
        if set(per) != set(final) or any(len(per[k]) != len(v) for k, v in final.items()):
            raise ValueError("the clamped flags per scene must describe the same scenes and calls "
                             f"as the per-scene flags: {_shape(per)} vs {_shape(final)}")
        return {k: per[k] for k in final}
    flat = [bool(x) for x in clamped]
    n = sum(len(v) for v in final.values())
    if len(flat) != n:
        raise ValueError(f"{n} first-attempt flags but {len(flat)} clamped flags: "
                         "both must describe the same calls")
    out, i = {}, 0
    for k, v in final.items():
        out[k], i = flat[i:i + len(v)], i + len(v)
    return out


def _shape(per: Mapping[str, list]) -> str:
    return "{" + ", ".join(f"{k}: {len(v)}" for k, v in per.items()) + "}"


# ---------------------------------------------------------------------------------------------
# Registry of scalar per-run metrics
# ---------------------------------------------------------------------------------------------

RunMapping = Mapping[str, Any]
METRICS: dict[str, Callable[[RunMapping], float | bool]] = {}
"""Registered scalar per-run metrics, name → function of a run mapping (see
:func:`scalar_metrics`), in registration order."""


def register(name: str) -> Callable[[Callable[[RunMapping], float | bool]],
                                    Callable[[RunMapping], float | bool]]:
    """Decorator: add a scalar per-run metric ``fn(data) -> float | bool`` to :data:`METRICS`
    under ``name`` (a ``metrics.csv`` column). Names are unique (``ValueError`` otherwise)."""
    def deco(fn: Callable[[RunMapping], float | bool]) -> Callable[[RunMapping], float | bool]:
        if name in METRICS:
            raise ValueError(f"metric {name!r} is already registered")
        METRICS[name] = fn
        return fn
    return deco


def scalar_metrics(data: RunMapping) -> dict[str, float | bool]:
    """Evaluate every registered metric on one closed-loop run.

    ``data`` maps (arrays (T,) at the control rate, SI units):

    - ``t``: time, s; ``s``: ego rear-axle along-path position, m; ``front_s``: ego front
      bumper, m; ``v``: speed, m/s; ``a``: acceleration, m/s²;
    - ``gap``: bumper gap to the nearest obstacle respected, m (NaN when none; a stop line or a
      crossing point included);
    - ``lead_gap``: bumper gap to the nearest *road user* ahead, m (NaN when none); ``lead_v``:
      its along-path speed, m/s, signed (a leader rolling back is negative). Headway, TTC and
      DRAC are to it. Without ``lead_gap`` they are to ``gap`` (then ``gap`` must be to road
      users only, as for the contact fallback below);
    - ``leaders``: list of ``(t_lead, rear_s)`` followed-leader segments (see :func:`min_pet`);
    - ``s_log``: the logged ego rear-axle along-path position over the same span, m;
    - optional ``pet_ego``: ``(t, front_s)`` of the ego for PET when it is finer than the grid
      (the logged drive: its own interpolated track sampled every 10 ms);
    - optional ``collision_at``: ``(time, ego speed)`` of the first *at-fault contact* with a
      vehicle or road user, or ``None`` — the simulator's oriented-box contact test
      (:mod:`vlmmpc.sim.contacts`) always passes it. Only when it is absent (plain arrays) is a
      bumper ``gap ≤ 0`` taken as the contact, so ``gap`` must then be to road users only (a
      stop line or a crossing point passed is an overrun, never a collision).

    Returns (in registration order) ``min_pet`` (s, NaN = no car-following, 0 on collision),
    ``min_headway`` (s, NaN = never a road user ahead while moving, 0 on collision), ``min_ttc`` (s,
    NaN = never a road user ahead, inf = never closing; with the leader's signed speed; 0 on
    collision), ``max_drac`` (m/s², NaN = never a road user ahead; the deceleration to the leader's
    speed clamped at ≥ 0, as braking cannot match a leader rolling back), ``rms_acc`` (m/s²),
    ``rms_jerk`` (m/s³),
    ``max_abs_acc`` (m/s²), ``max_abs_jerk`` (m/s³), ``comfortable`` (bool, nuPlan bounds),
    ``collision`` (bool, an at-fault contact), ``collision_time`` (s, NaN exactly when there is
    no collision), ``collision_speed`` (m/s, likewise), ``progress`` (simulated over logged
    distance). ``min_pet`` is 0 exactly when there is a collision (without ``collision_at``: also
    when the ego front bumper reached a followed leader's rear bumper; see :func:`min_pet`).
    """
    return {name: fn(data) for name, fn in METRICS.items()}


def _collision(data: RunMapping) -> tuple[float, float] | None:
    if "collision_at" in data:
        hit = data["collision_at"]
        return None if hit is None else (float(hit[0]), float(hit[1]))
    return first_collision(data["t"], data["gap"], data["v"])


def _collided(data: RunMapping) -> bool:
    return _collision(data) is not None


@register("min_pet")
def _m_min_pet(d: RunMapping) -> float:
    t, front = d.get("pet_ego", (d["t"], d["front_s"]))
    return min_pet(t, front, d["leaders"], collided=_collided(d), contacts_known="collision_at" in d)


def _lead_gap(d: RunMapping) -> np.ndarray:
    return d["lead_gap"] if "lead_gap" in d else d["gap"]


@register("min_headway")
def _m_min_headway(d: RunMapping) -> float:
    if _collided(d):  # the moving ego ran into a road user: the gap was 0 then, like the PET
        return 0.0
    return min_headway(_lead_gap(d), d["v"])


@register("min_ttc")
def _m_min_ttc(d: RunMapping) -> float:
    if _collided(d):  # a row that says collision never says "7 s to collision" (a car that cut in
        return 0.0    # between two steps was the road user ahead at no step)
    x = ttc(_lead_gap(d), d["v"], d["lead_v"])
    return float(np.nanmin(x)) if np.any(~np.isnan(x)) else float("nan")


@register("max_drac")
def _m_max_drac(d: RunMapping) -> float:
    x = drac(_lead_gap(d), d["v"], np.maximum(np.asarray(d["lead_v"], dtype=float), 0.0))
    return float(np.nanmax(x)) if np.any(~np.isnan(x)) else float("nan")


@register("rms_acc")
def _m_rms_acc(d: RunMapping) -> float:
    return rms(d["a"])


@register("rms_jerk")
def _m_rms_jerk(d: RunMapping) -> float:
    return jerk_rms(d["t"], d["a"])


@register("max_abs_acc")
def _m_max_abs_acc(d: RunMapping) -> float:
    return max_abs(d["a"])


@register("max_abs_jerk")
def _m_max_abs_jerk(d: RunMapping) -> float:
    return max_abs(jerk(d["t"], d["a"]))


@register("comfortable")
def _m_comfortable(d: RunMapping) -> bool:
    return bool(comfort(d["t"], d["a"])["comfortable"])


@register("collision")
def _m_collision(d: RunMapping) -> bool:
    return _collided(d)


@register("collision_time")
def _m_collision_time(d: RunMapping) -> float:
    hit = _collision(d)
    return float("nan") if hit is None else hit[0]


@register("collision_speed")
def _m_collision_speed(d: RunMapping) -> float:
    hit = _collision(d)
    return float("nan") if hit is None else hit[1]


@register("progress")
def _m_progress(d: RunMapping) -> float:
    return progress_ratio(d["s"], d["s_log"])

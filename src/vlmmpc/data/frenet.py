"""The Frenet frame of a scene: a smoothed ego path and derivatives of noisy samples.

The ego path is built from the logged ego positions (keyframes at ~2 Hz, which repeat while
the car is stopped): near-duplicate points are dropped, a smoothing spline is fitted by chord
length and resampled every ``step`` metres, and both ends are extended straight along their
end headings so that a simulated ego that drives further than the logged one, and objects
ahead of the last pose, still project onto it.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import splev, splprep

from vlmmpc.types import FrenetPath


class PathError(ValueError):
    """The logged ego positions cannot define a path (NaN, too few points)."""


def build_path(x: np.ndarray, y: np.ndarray, yaw: np.ndarray | None = None, *,
               ahead: np.ndarray | None = None, step: float = 0.5, smoothing: float = 0.001,
               extend_ahead: float = 200.0, extend_behind: float = 30.0,
               min_spacing: float = 0.5) -> FrenetPath:
    """Smoothed ego path from logged positions (m, global frame), shape (T,).

    ``smoothing`` is the spline's mean squared residual allowance per point, m². ``yaw`` (rad)
    orients the path when the ego never moves more than ``min_spacing``. ``ahead``, shape
    (P, 2), continues the path beyond the last logged pose (e.g. the map's lane centreline, so
    that objects ahead on a curve project correctly); beyond it the path goes on straight.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 1 or len(x) == 0:
        raise PathError(f"ego positions must be two equal 1-D arrays, got {x.shape} and {y.shape}")
    bad = ~(np.isfinite(x) & np.isfinite(y))
    if bad.any():
        raise PathError(f"ego positions contain NaN/inf at keyframes {np.flatnonzero(bad).tolist()}")
    # the path follows the ego's forward motion only: a pose reached by reversing (its step from
    # the last kept point against the heading: the pose's yaw, else the last kept step) is left
    # out until the ego is ahead of the path again, or the spline would fold back on itself
    # (arc length, stop lines and headings wrong for the rest of the scene)
    yaw_ok = yaw is not None and len(yaw) == len(x) and bool(np.all(np.isfinite(yaw)))
    keep = [0]
    for i in range(1, len(x)):
        dx, dy = x[i] - x[keep[-1]], y[i] - y[keep[-1]]
        if np.hypot(dx, dy) < min_spacing:
            continue
        if yaw_ok:
            forward = dx * np.cos(yaw[i]) + dy * np.sin(yaw[i])
        elif len(keep) > 1:
            forward = dx * (x[keep[-1]] - x[keep[-2]]) + dy * (y[keep[-1]] - y[keep[-2]])
        else:
            forward = 1.0
        if forward > 0:
            keep.append(i)
    if len(keep) < 2 and yaw_ok:
        travel = float(np.sum(np.hypot(np.diff(x), np.diff(y))))
        if travel > 5.0:  # it moved, and every step ran against its own heading
            raise PathError(f"every step of the logged ego poses ({travel:.0f} m in all) runs against the ego's "
                            f"heading (ego_pose rotation): the ego reverses the whole scene, or the rotations "
                            f"are not [w, x, y, z] quaternions of its heading (nuScenes order); a path "
                            f"cannot be built along its motion")
    px, py = x[keep], y[keep]
    if ahead is not None and len(ahead):
        ax_, ay_ = [], []
        lx, ly = px[-1], py[-1]
        # 2 m up to round-off: a lane discretised every metre puts every other point exactly 2 m on,
        # and a bare >= kept or dropped it by the last bit of the map's coordinates (a rotated or
        # shifted frame gave another path, a scene's collision time 10 ms and its DRAC 0.2 % off)
        spacing = max(min_spacing, 2.0) - 1e-6
        for qx, qy in np.asarray(ahead, dtype=float):
            if np.hypot(qx - lx, qy - ly) >= spacing:
                ax_.append(qx)
                ay_.append(qy)
                lx, ly = qx, qy
        px, py = np.r_[px, ax_], np.r_[py, ay_]
    if len(px) < 2:
        heading = float(yaw[0]) if yaw is not None and len(yaw) and np.isfinite(yaw[0]) else 0.0
        c, s = np.cos(heading), np.sin(heading)
        xy = np.array([[x[0] - extend_behind * c, y[0] - extend_behind * s],
                       [x[0] + extend_ahead * c, y[0] + extend_ahead * s]])
        path = _make_path(xy)
        return FrenetPath(xy=path.xy, s=path.s - extend_behind)
    chord = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    total = chord[-1]
    if len(px) >= 4:
        k = 3
    else:
        k = len(px) - 1
    tck, _ = splprep([px, py], u=chord, k=k, s=smoothing * len(px))
    n = max(2, int(np.ceil(total / step)) + 1)
    uu = np.linspace(0.0, total, n)
    sx, sy = splev(uu, tck)
    xy = np.column_stack([sx, sy])
    xy = _dedupe(xy)
    # straight extensions along the end headings
    h0 = xy[1] - xy[0]
    h0 /= np.linalg.norm(h0)
    h1 = xy[-1] - xy[-2]
    h1 /= np.linalg.norm(h1)
    back = xy[0] - np.outer(np.arange(int(extend_behind / step), 0, -1) * step, h0)
    ahead = xy[-1] + np.outer(np.arange(1, int(extend_ahead / step) + 1) * step, h1)
    xy = np.vstack([back, xy, ahead])
    path = _make_path(xy)
    # arc length 0 at the first logged pose
    s0, _ = path.project(np.array([[x[0], y[0]]]))
    return FrenetPath(xy=path.xy, s=path.s - s0[0])


def _dedupe(xy: np.ndarray) -> np.ndarray:
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    return xy[keep]


def _make_path(xy: np.ndarray) -> FrenetPath:
    seg = np.hypot(*np.diff(xy, axis=0).T)
    return FrenetPath(xy=xy, s=np.concatenate([[0.0], np.cumsum(seg)]))


def local_poly_derivatives(t: np.ndarray, z: np.ndarray, *, window: float = 2.5,
                           order: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky–Golay fit for non-uniform samples: value, first and second derivative.

    At each sample a polynomial of ``order`` is least-squares fitted to the samples within
    ``±window/2`` s, and evaluated there. Where the window holds fewer than ``order + 2`` (sparse
    samples; at an end), it takes the ``(order + 2) // 2`` nearest on each side (more on one side at
    an end) — unless it already holds ``order + 1`` around the sample on both sides. ``t`` in s,
    ``z`` any quantity; returns three arrays of the shape of ``t``.
    """
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    n = len(t)
    val = np.empty(n)
    d1 = np.empty(n)
    d2 = np.empty(n)
    if n == 1:
        return z.copy(), np.zeros(1), np.zeros(1)
    order = min(order, n - 1)
    need = min(n, order + 2)
    for i in range(n):
        idx = np.flatnonzero(np.abs(t - t[i]) <= window / 2)
        both_sides = len(idx) > order and t[idx[0]] < t[i] < t[idx[-1]]
        if len(idx) < need and not both_sides:
            # sparse samples (1 Hz keyframes): as many neighbours on each side as the data allow, not
            # the `need` nearest (a tie broken to one side skewed the fit: a sine's a 31 % off)
            left, right = np.flatnonzero(t < t[i])[::-1], np.flatnonzero(t > t[i])
            per_side = need // 2
            n_left = min(len(left), max(per_side, need - 1 - len(right)))
            n_right = min(len(right), max(per_side, need - 1 - n_left))
            near = np.argsort(np.abs(t - t[i]))  # nearest first, as before (same sums where the same set)
            idx = near[np.isin(near, np.concatenate([left[:n_left], [i], right[:n_right]]))]
        tau = t[idx] - t[i]
        coef = np.polynomial.polynomial.polyfit(tau, z[idx], order)
        val[i] = coef[0]
        d1[i] = coef[1] if order >= 1 else 0.0
        d2[i] = 2 * coef[2] if order >= 2 else 0.0
    return val, d1, d2


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap to (-π, π]."""
    return -((-np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi)

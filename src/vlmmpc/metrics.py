"""Scene metrics (SPEC §7).

Metrics are small pure functions of arrays: they take per-keyframe (or per-control-step) numpy
arrays and return numbers. Units are SI throughout (m, s, m/s, m/s²); positions are in the global
frame unless a function says otherwise. No I/O here: loaders (e.g.
:func:`vlmmpc.data.authors_csv.pet_paper_from_authors_csv`) build the arrays.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pet_paper"]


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

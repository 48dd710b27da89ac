"""Scene encoder S_t (paper §2.2.2, eq. 2–5; SPEC §4), from the *simulated* state.

- Ego: the last γ samples at Δt = 0.5 s ending now (t−(γ−1)Δt, …, t), read from the
  simulator's control-rate history by linear interpolation: time, position (along-path s; the
  text gives it relative to now), speed and signed acceleration. A run younger than
  (γ−1)Δt gives fewer samples. (Eq. 3 lists the instants t−γΔt…t, γ+1 of them; SPEC says
  "γ = 5 samples", which is followed here — pass ``gamma=6`` for the literal eq. 3.)
- Preceding obstacle [Δx, v, a]: Δx the along-path bumper-to-bumper gap, v its along-path
  speed, both as the simulator sees them now; a is estimated from the obstacle's own track
  (backward difference of its speed over the last 0.5 s) and is 0 with a note when it cannot be
  (crossing traffic held stationary, an object without a track).
- Stop line Δx: gap from the ego front bumper to the nearest binding stop line (none: absent; ≤ 0
  when the bumper is past its entry edge but short of its exit edge, where the line still holds it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from vlmmpc.sim import UpperLayerContext


@dataclass(frozen=True)
class EgoSample:
    """One ego history sample: scene time t (s), along-path position s (m), speed v (m/s),
    signed acceleration a (m/s²)."""

    t: float
    s: float
    v: float
    a: float


@dataclass(frozen=True)
class LeaderState:
    """The obstacle the ego follows: ``gap`` bumper-to-bumper (m), ``v`` (m/s), ``a`` (m/s²;
    ``a_estimated`` False when it is an assumed 0), ``kind`` (vehicle, pedestrian, crossing)."""

    gap: float
    v: float
    a: float
    a_estimated: bool
    kind: str
    id: str


@dataclass(frozen=True)
class SceneState:
    """S_t: ego history, preceding obstacle (or None) and stop-line gap (or None)."""

    t: float
    ego: tuple[EgoSample, ...]
    leader: LeaderState | None
    stop_line_gap: float | None
    notes: tuple[str, ...] = ()

    @property
    def now(self) -> EgoSample:
        return self.ego[-1]

    def as_dict(self) -> dict:
        return {"t": self.t, "ego": [asdict(e) for e in self.ego],
                "leader": asdict(self.leader) if self.leader is not None else None,
                "stop_line_gap": self.stop_line_gap, "notes": list(self.notes)}

    def text(self) -> str:
        """The scene state as prompt text: SI units, one decimal, the ego history as three
        rows (position, speed, acceleration) over its samples — the same content as a line per
        sample at about half the tokens, which is what an embedded model pays per call."""
        lines = []
        if self.ego:
            if len(self.ego) > 1:
                past = ", ".join(f"t{e.t - self.now.t:+.1f}" for e in self.ego[:-1])
                lines.append(f"Ego vehicle at {past} s and now:")
            else:
                lines.append("Ego vehicle now (no earlier history):")
            lines.append("  position (m, along the lane from now): "
                         + ", ".join(_n(e.s - self.now.s, "+.1f") for e in self.ego))
            lines.append("  speed (m/s): " + ", ".join(_n(e.v, ".1f") for e in self.ego))
            lines.append("  acceleration (m/s²): " + ", ".join(_n(e.a, "+.1f") for e in self.ego))
        if self.leader is None:
            lines.append("Preceding vehicle: none in the lane ahead.")
        else:
            ld = self.leader
            what = {"vehicle": "Preceding vehicle", "pedestrian": "Pedestrian ahead in the lane",
                    "crossing": "Crossing traffic ahead (treated as stationary until it has left)"
                    }.get(ld.kind, f"Obstacle ahead ({ld.kind})")
            acc = (f"acceleration {_n(ld.a, '+.1f')} m/s²" if ld.a_estimated
                   else "acceleration unknown (assumed 0 m/s²)")
            lines.append(f"{what}: gap {_n(ld.gap, '.1f')} m (bumper to bumper), speed {_n(ld.v, '.1f')} m/s, {acc}.")
        if self.stop_line_gap is None:
            lines.append("Stop line: none binding ahead.")
        elif self.stop_line_gap <= 0:  # past its entry edge, short of its exit: held where it is
            lines.append(f"Stop line (must stop): the front bumper is {_n(-self.stop_line_gap, '.1f')} m past it; "
                         f"stay stopped until it is released.")
        else:
            lines.append(f"Stop line ahead (must stop): {_n(self.stop_line_gap, '.1f')} m from the front bumper.")
        return "\n".join(lines)


def _n(x: float, fmt: str) -> str:
    """``x`` in ``fmt``, without a negative zero ("-0.0" → "0.0", "+0.0" stays)."""
    out = format(x, fmt)
    return out.replace("-0.0", "+0.0" if fmt.startswith("+") else "0.0") if out.lstrip("+-") == "0.0" else out


def _lead_accel(ctx: "UpperLayerContext", window: float = 0.5) -> float | None:
    """Backward difference of the obstacle's own track speed over the last ``window`` s (the
    log holds its future too, but the encoder must not peek ahead); None when impossible."""
    lead = ctx.lead
    if lead is None or lead.kind == "crossing":
        return None
    track = next((o for o in ctx.scene.obstacles if o.instance_token == lead.id), None)
    if track is None or len(track.t) < 2:
        return None
    t0, t1 = max(ctx.t - window, float(track.t[0])), min(ctx.t, float(track.t[-1]))
    if t1 - t0 < 0.2:
        return None
    a = (np.interp(t1, track.t, track.v) - np.interp(t0, track.t, track.v)) / (t1 - t0)
    return float(a) if math.isfinite(a) else None


def encode_scene(ctx: "UpperLayerContext", *, gamma: int = 5, dt_hist: float = 0.5) -> SceneState:
    """S_t from an upper-layer context (see the module docstring)."""
    if gamma < 1 or dt_hist <= 0:
        raise ValueError(f"gamma must be >= 1 and dt_hist > 0, got {gamma}, {dt_hist}")
    h = ctx.history
    ht = np.asarray(h["t"], dtype=float)
    notes: list[str] = []
    ego: list[EgoSample] = []
    if len(ht):
        t_now = float(ht[-1])
        times = [t_now - k * dt_hist for k in range(gamma - 1, -1, -1)]
        times = [t for t in times if t >= ht[0] - 1e-9]
        if len(times) < gamma:
            notes.append(f"only {len(times)} ego samples: the run is {t_now - ht[0]:.1f} s old")
        for t in times:
            vals = [float(np.interp(t, ht, np.asarray(h[k], dtype=float))) for k in ("s", "v", "a")]
            ego.append(EgoSample(t=round(t, 6), s=vals[0], v=vals[1], a=vals[2]))
    leader = None
    if ctx.lead is not None:
        a = _lead_accel(ctx)
        if a is None:
            notes.append("leader acceleration unknown, assumed 0")
        leader = LeaderState(gap=float(ctx.lead.gap), v=float(ctx.lead.v), a=a if a is not None else 0.0,
                             a_estimated=a is not None, kind=ctx.lead.kind, id=ctx.lead.id)
    sl = ctx.stop_line_gap
    sl_gap = None if sl is None or not math.isfinite(float(sl)) else float(sl)
    return SceneState(t=float(ctx.t), ego=tuple(ego), leader=leader, stop_line_gap=sl_gap, notes=tuple(notes))

"""Scene cards: one figure per scene × controller of a run, and their place in ``report.html``.

A card shows what the simulated car did in one scene (SI units throughout):

- **s(t)**, m along the ego path: the simulated ego's front bumper and the logged one; the near
  edge of each obstacle the MPC respected (followed vehicle or pedestrian, crossing point,
  binding stop line), the rear bumpers of the followed vehicles over their whole track; stop
  lines with their binding interval shaded; crossing road users' along-path extent while they
  are in the corridor; contacts (✕: at fault, ○: not at fault) and overruns (▲);
- **v(t)**, m/s: simulated and logged speed, the desired speed v_d in force;
- **a(t), u(t)**, m/s²: acceleration and MPC input with the input bounds u_min, u_max;
- **gap(t)**, m: bumper gap to the nearest obstacle respected, and the desired gap h_d·v + d₀;
- **θ(t)**: each parameter as a step function, scaled to its bounds (N ∈ [5, 30],
  R ∈ (0, 10], Q_h ∈ [0, 10], v_d ∈ [0, v_max], h_d ∈ [0.5, 5]); every upper-layer call
  marked at its call time with its latency shaded until the answer took effect, coloured
  valid / clamped / fallback / skipped (busy);
- the **camera frame** at each call with the model's answer text beneath it.

:func:`write_cards` draws the cards of the worst scenes (any contact or overrun first, then the
lowest minimum PET) into ``<run>/cards/`` and returns a :class:`CardSet`, which adds a
section to ``report.md`` and, to ``report.html``, the cards embedded as data URLs, an index of
the worst scenes, one list of scenes per scenario cell, and links from every cell of
TABLES 4–5 (and 8, and the minimum-headway table) to that list.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import re
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

    from vlmmpc.types import Scene

log = logging.getLogger(__name__)

#: scenes that get cards by default (the worst ones), besides every flagged scene
DEFAULT_CARD_SCENES = 12

#: θ bounds used to scale the θ(t) panel (SPEC §4); v_d's upper bound is the run's v_max
THETA_SCALE = {"N": (5.0, 30.0), "R": (0.0, 10.0), "Q_h": (0.0, 10.0), "v_d": (0.0, None), "h_d": (0.5, 5.0)}
THETA_UNITS = {"N": "steps", "R": "", "Q_h": "", "v_d": "m/s", "h_d": "s"}

STATUS_COLOURS = {"valid": "tab:green", "clamped": "tab:orange", "fallback": "tab:red",
                  "skipped": "0.6", "re-asked": "tab:olive"}
KIND_COLOURS = {"vehicle": "tab:blue", "pedestrian": "tab:purple", "crossing": "tab:brown",
                "stop_line": "tab:red"}


def safe_id(name: str) -> str:
    """``name`` as an HTML id / file-name fragment."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(name))


def _stem(scene: str, controller: str) -> str:
    return f"{safe_id(scene)}__{safe_id(controller)}"


# --------------------------------------------------------------------------------------------
# which scenes: flags and ranking

def _truthy(x) -> bool:
    if isinstance(x, str):
        return x.strip().lower() in ("true", "1", "yes")
    try:
        return bool(x) and not (isinstance(x, float) and np.isnan(x))
    except (TypeError, ValueError):
        return False


def _num(x, default=0.0) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return default
    return default if np.isnan(v) else v


def row_flags(row) -> list[str]:
    """What went wrong in one metrics.csv row: ``collision`` (an at-fault contact),
    ``contact`` (contacts not at fault), ``red light`` (binding stop line overrun),
    ``crossing`` (a crossing road user not yielded to)."""
    get = row.get if hasattr(row, "get") else (lambda k, d=None: getattr(row, k, d))
    out = []
    if _truthy(get("collision", False)):
        out.append("collision")
    if _num(get("contacts_not_at_fault", 0)) > 0:
        out.append("contact")
    if _truthy(get("stop_line_overrun", False)):
        out.append("red light")
    if _truthy(get("crossing_overrun", False)):
        out.append("crossing")
    return out


def rank_scenes(df: "pd.DataFrame") -> list[dict]:
    """Scenes worst first: any contact or overrun (of any controller) first, then by the lowest
    minimum PET of the simulated controllers (the logged drive when there is none; no
    car-following last), then by the lowest minimum headway. One dict per scene: ``scene``,
    ``cell`` (1..8), ``flags`` ({controller: [flags]}), ``min_pet`` and ``min_headway`` (s)."""
    from vlmmpc.tables import cell_number

    out = []
    for name, g in df.groupby("scene_name", sort=False):
        flags = {str(r["controller"]): row_flags(r) for r in g.to_dict("records")}
        flags = {c: f for c, f in flags.items() if f}
        sim = g[g["controller"] != "real_world"]
        sim = sim if len(sim) else g
        pet = np.nanmin(sim["min_pet"].to_numpy(float)) if sim["min_pet"].notna().any() else np.inf
        hw = (np.nanmin(sim["min_headway"].to_numpy(float))
              if "min_headway" in sim and sim["min_headway"].notna().any() else np.inf)
        r0 = g.iloc[0]
        cell = cell_number(_truthy(r0.get("rain")), _truthy(r0.get("night")), _truthy(r0.get("intersection")))
        out.append({"scene": str(name), "cell": cell, "flags": flags, "min_pet": float(pet),
                    "min_headway": float(hw)})
    out.sort(key=lambda d: (not d["flags"], d["min_pet"], d["min_headway"]))
    return out


def choose_scenes(ranked: list[dict], max_scenes: int | None) -> list[str]:
    """The scenes that get cards: the ``max_scenes`` worst (all when None) plus every flagged
    one, worst first."""
    if max_scenes is None:
        return [d["scene"] for d in ranked]
    return [d["scene"] for k, d in enumerate(ranked) if k < max_scenes or d["flags"]]


# --------------------------------------------------------------------------------------------
# one card

def _read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}


def call_status(call: dict) -> str:
    """valid | clamped | fallback | skipped | re-asked, of one upper-layer call record."""
    if call.get("skipped"):
        return "skipped"
    fb = call.get("fallback")
    if isinstance(fb, str) and fb.strip() or (call.get("valid") is False):
        return "fallback"
    cl = call.get("clamped")
    if isinstance(cl, str):
        cl = cl.strip() not in ("", "[]", "nan", "None")
    if cl:
        return "clamped"
    try:
        if int(call.get("attempts") or 1) > 1:
            return "re-asked"
    except (TypeError, ValueError):
        pass
    return "valid"


def _image_at(scene: "Scene", t: float) -> str | None:
    """The latest CAM_FRONT frame at or before ``t`` (what the upper layer was shown)."""
    k = int(np.searchsorted(scene.t, t + 1e-9, side="right") - 1)
    for j in range(max(k, 0), -1, -1):
        if scene.images[j] is not None:
            return scene.images[j]
    return None


def _thumbnail(path: str | None, width: int = 360):
    if path is None or not Path(path).is_file():
        return None
    from PIL import Image

    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            im.thumbnail((width, width))
            return np.asarray(im)
    except OSError:
        return None


def _crossing_tracks(scene: "Scene", corridor: float, angle_deg: float = 45.0):
    """Crossing road users: (track, mask of samples in the corridor) for every vehicle or
    pedestrian more than ``angle_deg`` off the path heading while in the corridor."""
    sin_min = np.sin(np.radians(angle_deg))
    out = []
    for ob in scene.obstacles:
        if not (ob.is_vehicle or ob.is_pedestrian):
            continue
        cross = np.abs(np.sin(ob.yaw_rel)) > sin_min
        half_perp = 0.5 * (np.abs(np.sin(ob.yaw_rel)) * ob.length + np.abs(np.cos(ob.yaw_rel)) * ob.width)
        inside = cross & (np.abs(ob.d) - half_perp < corridor)
        if inside.any():
            out.append((ob, inside))
    return out


def draw_card(path: Path, *, scene_name: str, controller: str, traj: "pd.DataFrame", row: dict,
              calls: list[dict], events: dict | None, scene: "Scene | None", mpc: dict,
              logged: "pd.DataFrame | None" = None, corridor_half_width: float = 1.5,
              max_frames: int = 6, dpi: int = 72) -> Path:
    """Draw one card (PNG) of ``controller`` on ``scene_name``. ``traj``: its control-rate
    trajectory (``trajectories/*.parquet``); ``row``: its result (``results/*.json``);
    ``calls``: its upper-layer call records; ``events``: ``{"contacts": [...], "overruns":
    [...]}`` as :class:`~vlmmpc.sim.SimResult` has them (None for results written before they
    were stored: the collision time of ``row`` is marked instead); ``scene``: the scene (None:
    drawn from the run's files only, without the log, stop lines, crossing traffic or frames);
    ``mpc``: the run's ``mpc`` section (u_min, u_max, d0, v_max); ``logged``: the
    ``real_world`` trajectory (the logged speed/acceleration on the control grid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vlmmpc.fileio import save_figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t = traj["t"].to_numpy(float)
    is_log = controller == "real_world" or traj["u"].isna().all() if "u" in traj else True
    made = [c for c in calls if not c.get("skipped")]
    frames = made[:max_frames] if len(made) <= max_frames else [
        made[int(i)] for i in np.linspace(0, len(made) - 1, max_frames)]
    n_frames = len(frames) if scene is not None else 0
    heights = [2.3, 1.0, 1.0, 1.1] + ([] if is_log else [1.2]) + ([1.9] if n_frames else [])
    fig_h = 1.5 * sum(heights) + 1.0 + (0.5 if n_frames else 0.0)
    fig = plt.figure(figsize=(14, fig_h))
    gs = fig.add_gridspec(len(heights), max(n_frames, 1), height_ratios=heights, left=0.05, right=0.80,
                          top=1 - 0.55 / fig_h, bottom=(0.95 if n_frames else 0.45) / fig_h, hspace=0.32,
                          wspace=0.06)
    ax_s = fig.add_subplot(gs[0, :])
    axes = [ax_s] + [fig.add_subplot(gs[k, :], sharex=ax_s) for k in range(1, 4 + (0 if is_log else 1))]
    ax_v, ax_a, ax_g = axes[1], axes[2], axes[3]
    ax_th = None if is_log else axes[4]
    front = traj["front_s"].to_numpy(float) if "front_s" in traj else traj["s"].to_numpy(float)
    v, a = traj["v"].to_numpy(float), traj["a"].to_numpy(float)
    gap = traj["gap"].to_numpy(float) if "gap" in traj else np.full(len(t), np.nan)
    kinds = traj["obstacle_kind"].fillna("").astype(str).to_numpy() if "obstacle_kind" in traj else np.full(len(t), "")
    ids = traj["obstacle_id"].fillna("").astype(str).to_numpy() if "obstacle_id" in traj else np.full(len(t), "")

    # --- s(t)
    if scene is not None:
        for sl in scene.stop_lines:
            ax_s.axhline(sl.s, color="tab:red" if sl.binds else "0.6", ls="--", lw=0.9)
            if sl.binds:
                t1 = min(sl.bind_end if sl.bind_end is not None else t[-1], t[-1])
                ax_s.fill_between([sl.bind_start, t1], sl.s - 2.0, sl.s, color="tab:red", alpha=0.15, lw=0)
                ax_s.plot([sl.bind_start, t1], [sl.s, sl.s], color="tab:red", lw=5, alpha=0.5,
                          solid_capstyle="butt")
            ax_s.annotate(f"stop line {sl.stop_line_type}" + (" (binding: shaded)" if sl.binds else ""),
                          (t[0], sl.s), fontsize=7, va="bottom", color="tab:red" if sl.binds else "0.4")
        for ob, inside in _crossing_tracks(scene, corridor_half_width):
            # its along-path position: thick while in the corridor, dotted while approaching (15 m)
            near = np.abs(np.sin(ob.yaw_rel)) > np.sin(np.radians(45.0))
            near &= np.abs(ob.d) < corridor_half_width + 15.0
            ax_s.plot(ob.t, np.where(near, ob.s, np.nan), ":", color="tab:brown", lw=1.2)
            ax_s.plot(ob.t, np.where(inside, ob.s, np.nan), "-", color="tab:brown", lw=6, alpha=0.55,
                      solid_capstyle="butt", marker="|", ms=8,
                      label=f"crossing {ob.category.split('.')[-1]} {ob.instance_token[:6]} (thick: in the corridor)")
        followed = [i for i in dict.fromkeys(ids[(kinds == "vehicle") | (kinds == "pedestrian")]) if i]
        for i in followed[:6]:
            try:
                ob = scene.obstacle(i)
            except KeyError:
                continue
            ax_s.plot(ob.t, ob.s - ob.length / 2, ":", lw=1, color="0.35")
        if logged is None or controller != "real_world":
            ax_s.plot(scene.t, scene.ego_s + scene.ego.rear_axle_to_front, color="0.55", lw=1.4,
                      label="ego front bumper (log)")
    for kind, colour in KIND_COLOURS.items():
        m = kinds == kind
        if m.any():
            ax_s.plot(t, np.where(m, front + gap, np.nan), ".", ms=2.2, color=colour,
                      label=f"obstacle respected: {kind.replace('_', ' ')} (near edge)")
    ax_s.plot(t, front, "k-", lw=2, label="ego front bumper (" + ("log" if is_log else "simulated") + ")")
    _mark_events(ax_s, t, front, row, events)
    ax_s.set_ylabel("s (m)")
    flags = row_flags(row)
    title = f"{scene_name} · {controller}"
    if scene is not None:
        tags = ", ".join(k for k, x in scene.tags.as_dict().items() if x) or "no tags"
        title += f" · {tags}"
    pet = _num(row.get("min_pet"), np.nan)
    hw = _num(row.get("min_headway"), np.nan)
    title += (f"\nmin PET {_fmt_pet(pet)} s · min headway {_fmt_pet(hw)} s · RMS a "
              f"{_fmt_pet(_num(row.get('rms_acc'), np.nan))} m/s²"
              + (f" · FLAGS: {', '.join(flags)}" if flags else ""))
    ax_s.set_title(title, fontsize=10, loc="left", color="tab:red" if flags else "k")
    ax_s.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    ax_s.grid(alpha=0.3)

    # --- v(t)
    if logged is not None and controller != "real_world":
        ax_v.plot(logged["t"], logged["v"], color="0.55", lw=1.2, label="v (log)")
    elif scene is not None and controller != "real_world":
        ax_v.plot(scene.t, scene.ego_v, color="0.55", lw=1.2, label="v (log)")
    ax_v.plot(t, v, "k-", lw=1.5, label="v (" + ("log" if is_log else "simulated") + ")")
    if "v_d" in traj and not is_log:
        ax_v.step(t, traj["v_d"].to_numpy(float), where="post", color="tab:green", lw=1.2, label="v_d in force")
    ax_v.set_ylabel("v (m/s)")
    ax_v.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    ax_v.grid(alpha=0.3)

    # --- a(t), u(t)
    if logged is not None and controller != "real_world":
        ax_a.plot(logged["t"], logged["a"], color="0.55", lw=1, label="a (log)")
    ax_a.plot(t, a, "k-", lw=1.3, label="a")
    if "u" in traj and traj["u"].notna().any():
        ax_a.step(t, traj["u"].to_numpy(float), where="post", color="tab:orange", lw=1, label="u (MPC input)")
    for b, name in ((mpc.get("u_min"), "u_min"), (mpc.get("u_max"), "u_max")):
        if b is not None:
            ax_a.axhline(float(b), color="tab:red", ls=":", lw=1)
            ax_a.annotate(f"{name} {float(b):g}", (t[-1], float(b)), fontsize=6.5, ha="right",
                          va="bottom" if float(b) < 0 else "top", color="tab:red")
    ax_a.set_ylabel("a, u (m/s²)")
    ax_a.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    ax_a.grid(alpha=0.3)

    # --- gap(t)
    for kind, colour in KIND_COLOURS.items():
        m = kinds == kind
        if m.any():
            ax_g.plot(t, np.where(m, gap, np.nan), "-", lw=1.3, color=colour, label=f"gap to {kind.replace('_', ' ')}")
    if "h_d" in traj and not is_log:
        d0 = float(mpc.get("d0", 2.0))
        des = traj["h_d"].to_numpy(float) * v + d0
        ax_g.plot(t, np.where(np.isfinite(gap), des, np.nan), "--", color="tab:green", lw=1,
                  label=f"desired gap h_d·v + d₀ (d₀ = {d0:g} m)")
    ax_g.axhline(0, color="k", lw=0.6)
    ax_g.set_ylabel("gap (m)")
    if np.isfinite(gap).any():
        top = np.nanpercentile(gap, 98)
        ax_g.set_ylim(min(-2.0, np.nanmin(gap) - 1), max(10.0, top * 1.1))
    else:
        ax_g.text(0.5, 0.5, "no obstacle respected", transform=ax_g.transAxes, ha="center", va="center",
                  fontsize=8, color="0.4")
    ax_g.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    ax_g.grid(alpha=0.3)

    # --- θ(t) and the calls
    if ax_th is not None:
        v_max = float(mpc.get("v_max", 20.0))
        for f, (lo, hi) in THETA_SCALE.items():
            if f not in traj:
                continue
            hi = v_max if hi is None else hi
            x = traj[f].to_numpy(float)
            ax_th.step(t, (x - lo) / (hi - lo), where="post", lw=1.3,
                       label=f"{f} [{lo:g}, {hi:g}]{' ' + THETA_UNITS[f] if THETA_UNITS[f] else ''}")
            for k in np.r_[0, np.flatnonzero(np.diff(x) != 0) + 1]:
                ax_th.annotate(f"{x[k]:g}", (t[k], (x[k] - lo) / (hi - lo)), fontsize=6, xytext=(2, 1),
                               textcoords="offset points")
        for c in calls:
            st = call_status(c)
            col = STATUS_COLOURS[st]
            tc = _num(c.get("t_call"))
            for ax in axes:
                ax.axvline(tc, color=col, lw=0.9, alpha=0.8)
            if st != "skipped":
                te = _num(c.get("t_effective"), tc)
                ax_th.axvspan(tc, te, color=col, alpha=0.18, lw=0)
                ax_th.annotate(f"call {int(_num(c.get('call_index'), 0))}: {st}, {_num(c.get('latency')):.2f} s measured"
                               f" → in force {te:.1f} s" + (" (after the scene)" if len(t) and te > t[-1] + 1e-9 else ""),
                               (tc, 1.08), fontsize=6.5, color=col, annotation_clip=False)
            else:
                ax_th.annotate("skipped (busy)", (tc, 1.08), fontsize=6.5, color=col, annotation_clip=False)
        if "solver_status" in traj:
            plan = (traj["solver_status"].astype(str) == "plan").to_numpy()
            if plan.any():  # LLM-to-Action: its waypoints are followed without the MPC
                ax_th.fill_between(t, -0.05, 1.2, where=plan, step="post", color="0.85", alpha=0.6, lw=0,
                                   label="plan followed (no MPC, θ unused)")
        if not calls:
            ax_th.text(0.99, 0.9, "no upper-layer call: the memory θ̄ of the scene's cell throughout",
                       transform=ax_th.transAxes, ha="right", fontsize=7, color="0.4")
        ax_th.set_ylim(-0.05, 1.2)
        ax_th.set_ylabel("θ (scaled to bounds)")
        ax_th.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
        ax_th.grid(alpha=0.3)
    axes[-1].set_xlabel("t (s)")
    ax_s.set_xlim(t[0], t[-1] if len(t) > 1 else t[0] + 1)

    # --- frames at the calls, the answer beneath
    for j, c in enumerate(frames if n_frames else []):
        ax = fig.add_subplot(gs[len(heights) - 1, j])
        tc = _num(c.get("t_call"))
        img = _thumbnail(_image_at(scene, tc))
        if img is not None:
            ax.imshow(img)
        else:
            ax.text(0.5, 0.5, "no CAM_FRONT frame", ha="center", va="center", fontsize=8)
        st = call_status(c)
        sent = c.get("image_sent")
        ax.set_title(f"t = {tc:.1f} s · {st}" + ("" if sent in (None, True) or _truthy(sent) else " · image not sent"),
                     fontsize=7.5, color=STATUS_COLOURS[st])
        answer = str(c.get("raw_text") or c.get("error") or "")
        answer = " ".join(answer.split())
        wrapped = textwrap.wrap(answer, 44)[:6] or ["(no answer)"]
        if len(textwrap.wrap(answer, 44)) > 6:
            wrapped[-1] = wrapped[-1][:40] + " …"
        ax.set_xlabel("\n".join(wrapped), fontsize=6.3, family="monospace", loc="left")
        ax.set_xticks([])
        ax.set_yticks([])
    save_figure(fig, path, dpi=dpi)
    return path


def _mark_events(ax, t: np.ndarray, front: np.ndarray, row: dict, events: dict | None) -> None:
    """Contacts (✕ at fault, ○ not) and overruns (▲) on the s(t) panel."""

    def at(tt: float) -> float:
        return float(np.interp(tt, t, front))

    if events is None:  # results written before the events were stored
        ct = _num(row.get("collision_time"), np.nan)
        if np.isfinite(ct):
            ax.plot([ct], [at(ct)], "x", ms=12, mew=3, color="tab:red", label="collision (at fault)")
        return
    for k, c in enumerate(events.get("contacts") or []):
        tc = _num(c.get("t"))
        fault = bool(c.get("at_fault"))
        ax.plot([tc], [at(tc)], "x" if fault else "o", ms=12 if fault else 9, mew=3 if fault else 2,
                mfc="none", color="tab:red" if fault else "tab:orange",
                label=(f"contact {'at fault' if fault else 'not at fault'}: {c.get('cls', '')}"
                       f" ({str(c.get('category', '')).split('.')[-1]}, {_num(c.get('speed')):.1f} m/s)"))
    for o in events.get("overruns") or []:
        tc = _num(o.get("t"))
        what = "red light (binding stop line)" if o.get("kind") == "stop_line" else "crossing road user"
        ax.plot([tc], [at(tc)], "^", ms=10, color="tab:red", label=f"overrun: {what} at {_num(o.get('speed')):.1f} m/s")


# --------------------------------------------------------------------------------------------
# all the cards of a run, and their place in the report

@dataclass
class CardSet:
    """The cards drawn for a run: ``cards`` {(scene, controller): PNG path}, ``ranked`` (see
    :func:`rank_scenes`), ``chosen`` (scenes with cards, worst first), ``controllers`` and
    ``note`` (why some part is missing, e.g. the scenes could not be reloaded)."""

    out: Path
    cards: dict[tuple[str, str], Path] = field(default_factory=dict)
    ranked: list[dict] = field(default_factory=list)
    chosen: list[str] = field(default_factory=list)
    controllers: list[str] = field(default_factory=list)
    pets: dict[tuple[str, str], float] = field(default_factory=dict)
    note: str = ""
    max_scenes: int | None = DEFAULT_CARD_SCENES

    def markdown_lines(self) -> list[str]:
        """The report.md section (links to the PNGs)."""
        if not self.ranked:
            return []
        lines = ["## Scene cards", "",
                 f"{len(self.chosen)} of {len(self.ranked)} scenes have cards (worst first: any contact or "
                 f"overrun, then the lowest minimum PET); `vlmmpc report DIR --scenes K` draws the worst K "
                 f"plus every flagged scene, `--scenes all` every scene. report.html shows them inline."]
        if self.note:
            lines += ["", f"> {self.note}"]
        lines += [""]
        for name in self.chosen:
            d = self._info(name)
            links = ", ".join(f"[{c}]({self.cards[(name, c)].relative_to(self.out)})"
                              for c in self.controllers if (name, c) in self.cards)
            lines.append(f"- {name} (`{_cell_code(d['cell'])}`){_flag_text(d)}: {links}")
        return lines + [""]

    def _info(self, name: str) -> dict:
        return next(d for d in self.ranked if d["scene"] == name)

    def html(self, page: str) -> str:
        """``page`` (report.html as rendered from report.md) with the card section replaced by
        the cards inline and the cells of the cell tables linked to their scenes."""
        if not self.ranked:
            return page
        page = link_cell_tables(page)
        section = self.html_section()
        new, n = re.subn(r"<h2>Scene cards</h2>.*?(?=<h2>|</body>)", lambda m: section, page, count=1, flags=re.S)
        if n == 0:
            new = page.replace("</body>", section + "</body>")
        style = ("<style>.card{margin:1em 0 2em}.card img{border:1px solid #ddd}.flag{color:#b00;font-weight:bold}"
                 ".nocard{color:#888}td.l,th.l{text-align:left}section.scene{border-top:2px solid #ccc;"
                 "margin-top:1.5em}</style>")
        return new.replace("</head>", style + "</head>", 1)

    def html_section(self) -> str:
        e = html.escape
        ctls = self.controllers
        out = ['<h2 id="scene-cards">Scene cards</h2>',
               f"<p>{len(self.chosen)} of {len(self.ranked)} scenes have cards, worst first (any contact or overrun, "
               f"then the lowest minimum PET of the simulated controllers). <code>vlmmpc report DIR --scenes K</code> "
               f"draws the worst K plus every flagged scene; <code>--scenes all</code> every scene. Each card: s(t) "
               f"with the obstacles respected, stop lines (binding interval shaded) and crossing traffic; v(t) with "
               f"v_d; a(t), u(t) with the input bounds; gap(t) with h_d·v + d₀; θ(t) with every upper-layer call "
               f"(latency shaded; green valid, olive re-asked, orange clamped, red fallback, grey skipped); the camera "
               f"frame at each call with the model's answer.</p>"]
        if self.note:
            out.append(f"<blockquote>{e(self.note)}</blockquote>")
        # worst scenes index
        rows = ["<tr><th class='l'>#</th><th class='l'>scene</th><th>cell</th>"
                + "".join(f"<th>min PET {e(c)} (s)</th>" for c in ctls) + "<th class='l'>flags</th></tr>"]
        shown = [d for d in self.ranked if d["scene"] in set(self.chosen)]
        for k, d in enumerate(shown, 1):
            name = d["scene"]
            rows.append(f"<tr><td class='l'>{k}</td><td class='l'><a href='#scene-{safe_id(name)}'>{e(name)}</a></td>"
                        f"<td><a href='#cell-S{d['cell']}'><code>{_cell_code(d['cell'])}</code></a></td>"
                        + "".join(self._pet_cell(name, c) for c in ctls)
                        + f"<td class='l flag'>{e(_flag_text(d).strip(' —'))}</td></tr>")
        out += ["<h3>Worst scenes</h3>", "<table>" + "".join(rows) + "</table>"]
        # scenes per cell
        from vlmmpc.tables import CELLS

        out.append("<h3>Scenes per cell</h3>")
        for k, (r, n, i) in enumerate(CELLS, 1):
            sc = [d for d in self.ranked if d["cell"] == k]
            head = (f"{_cell_code(k)} — rain {int(r)} · night {int(n)} · intersection {int(i)} (the paper's "
                    f"scenario {k}) — {len(sc)} scene(s)")
            items = []
            for d in sc:
                name = d["scene"]
                if name in self.chosen:
                    items.append(f"<li><a href='#scene-{safe_id(name)}'>{e(name)}</a>"
                                 f"<span class='flag'>{e(_flag_text(d))}</span> — "
                                 + ", ".join(f"<a href='#card-{_stem(name, c)}'>{e(c)} "
                                             f"{_fmt_pet(self.pets.get((name, c)))}</a>"
                                             for c in ctls if (name, c) in self.cards) + "</li>")
                else:
                    items.append(f"<li class='nocard'>{e(name)} (no card: not among the worst "
                                 f"{self.max_scenes}; <code>--scenes all</code>)</li>")
            out.append(f"<div id='cell-S{k}'><h4>{e(head)}</h4>" + (f"<ul>{''.join(items)}</ul>" if items else "")
                       + "</div>")
        # the cards
        out.append("<h3>Cards</h3>")
        for name in self.chosen:
            d = self._info(name)
            out.append(f"<section class='scene' id='scene-{safe_id(name)}'><h4>{e(name)} — "
                       f"<a href='#cell-S{d['cell']}'><code>{_cell_code(d['cell'])}</code></a>"
                       f"<span class='flag'>{e(_flag_text(d))}</span></h4>")
            for c in ctls:
                p = self.cards.get((name, c))
                if p is None or not p.is_file():
                    continue
                data = base64.b64encode(p.read_bytes()).decode()
                out.append(f"<figure class='card' id='card-{_stem(name, c)}'><img alt='{e(name)} {e(c)}' "
                           f"src='data:image/png;base64,{data}'><figcaption>{e(name)} · {e(c)} · "
                           f"<code>{e(str(p.relative_to(self.out)))}</code></figcaption></figure>")
            out.append("</section>")
        return "\n".join(out)

    def _pet_cell(self, name: str, c: str) -> str:
        val = _fmt_pet(self.pets.get((name, c)))
        if (name, c) in self.cards:
            return f"<td><a href='#card-{_stem(name, c)}'>{val}</a></td>"
        return f"<td>{val}</td>"


def _cell_code(k: int) -> str:
    """The ``rni`` code of the paper's scenario ``k`` (1–8), the one name of a cell in reports."""
    from vlmmpc.report import cell_code
    from vlmmpc.tables import CELLS

    return cell_code(*CELLS[int(k) - 1])


def _fmt_pet(x) -> str:
    from vlmmpc.tables import format_cell  # "< 0.01" for a near miss, not the 0.00 of a contact

    return "—" if x is None or not np.isfinite(x) else format_cell(float(x), ".2f")


def _flag_text(d: dict) -> str:
    if not d["flags"]:
        return ""
    return " — " + "; ".join(f"{c}: {', '.join(f)}" for c, f in d["flags"].items())


_CELL_TABLE = re.compile(r"(<h3>(?:TABLE [458]|Minimum bumper time headway)[^<]*— this run</h3>\s*<table>)(.*?)(</table>)",
                         re.S)


def link_cell_tables(page: str) -> str:
    """Link the value cells of the run's cell tables (TABLES 4, 5, 8 and the minimum headway)
    and their cell codes to the scene lists of their cell (``#cell-S<k>``, k the paper's scenario number)."""

    def rows(m: re.Match) -> str:
        body = m.group(2)

        def row(rm: re.Match) -> str:
            cells = re.findall(r"<(t[dh])>(.*?)</t[dh]>", rm.group(1), flags=re.S)
            if len(cells) != 10:
                return rm.group(0)
            second = cells[1][1]
            out = []
            for j, (tag, txt) in enumerate(cells):
                if j >= 2 and second not in ("Rain", "Night", "Intersection") and txt.strip() not in ("", "—"):
                    txt = f"<a href='#cell-S{j - 1}'>{txt}</a>"
                out.append(f"<{tag}>{txt}</{tag}>")
            return "<tr>" + "".join(out) + "</tr>"

        return m.group(1) + re.sub(r"<tr>(.*?)</tr>", row, body, flags=re.S) + m.group(3)

    return _CELL_TABLE.sub(rows, page)


def _reload_scenes(manifest: dict, names: list[str]) -> tuple[dict, str]:
    """The named scenes of a run, reloaded from the dataset its manifest names; ({}, why) when
    they cannot be (the dataset moved, a config of an older version...)."""
    if not names:
        return {}, ""
    try:
        from vlmmpc.config import ScenesConfig
        from vlmmpc.data.sources import load_configured_scenes

        sc = (manifest.get("config") or {}).get("scenes")
        if not isinstance(sc, dict):
            return {}, "the manifest has no scenes config"
        cfg = ScenesConfig.model_validate({**sc, "names": list(names)})
        if cfg.source == "synthetic" and not (cfg.resolved_dataroot() / cfg.version / "scene.json").is_file():
            return {}, f"the synthetic set {cfg.resolved_dataroot()} is not there any more"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = load_configured_scenes(cfg)
        return {s.name: s for s in loaded}, ""
    except Exception as exc:  # noqa: BLE001 - the cards are drawn without the scene then
        return {}, f"{type(exc).__name__}: {exc}"


def _draw_one(job) -> tuple:
    key, kwargs = job
    try:
        return key, draw_card(**kwargs)
    except Exception as exc:  # noqa: BLE001 - one bad card must not lose the report
        log.warning("scene card %s × %s failed: %s", key[0], key[1], exc)
        return key, None


def _draw_all(jobs: list, workers: int | None):
    """(key, path or None) per job, in the jobs' order; in ``workers`` processes when there is
    more than a card or two to draw (matplotlib's rendering is most of a card's cost)."""
    from vlmmpc.procs import default_workers, process_pool

    n = default_workers(len(jobs)) if workers is None else max(1, min(int(workers), len(jobs) or 1))
    if n < 2 or len(jobs) < 4:
        yield from map(_draw_one, jobs)
        return
    with process_pool(n) as pool:
        yield from pool.map(_draw_one, jobs)


def write_cards(out: Path, df: "pd.DataFrame", controllers: list[str], scenes: "Iterable[Scene] | None" = None,
                manifest: dict | None = None, *, max_scenes: int | None = DEFAULT_CARD_SCENES,
                progress=None, workers: int | None = None) -> CardSet:
    """Draw the cards of the worst ``max_scenes`` scenes (all when None) plus every flagged one
    into ``out/cards/<scene>__<controller>.png`` from what the run wrote (``df``: its
    metrics.csv rows; ``results/*.json``; ``trajectories/*.parquet``). ``scenes``: the run's
    scenes when at hand, else they are reloaded from the manifest's dataset (and the cards
    drawn without them if that fails, saying so in :attr:`CardSet.note`). ``workers``:
    processes drawing the cards (default: the CPUs this process may use, at most 8)."""
    from vlmmpc.runstore import read_trajectory

    out = Path(out)
    manifest = manifest or {}
    order = [c for c in controllers if c in set(df["controller"])]
    ranked = rank_scenes(df)
    chosen = choose_scenes(ranked, max_scenes)
    cs = CardSet(out=out, ranked=ranked, chosen=chosen, controllers=order, max_scenes=max_scenes)
    cs.pets = {(str(r["scene_name"]), str(r["controller"])): _num(r.get("min_pet"), np.nan)
               for r in df.to_dict("records")}
    by_name = {s.name: s for s in scenes} if scenes is not None else {}
    missing = [n for n in chosen if n not in by_name]
    if missing:
        more, why = _reload_scenes(manifest, missing)
        by_name.update(more)
        if why:
            cs.note = (f"the scenes could not be reloaded ({why}): the cards show the run's files only "
                       f"(no logged drive, stop lines, crossing traffic or camera frames)")
    cfg = manifest.get("config") or {}
    mpc = cfg.get("mpc") or {}
    corridor = ((cfg.get("scenes") or {}).get("build") or {}).get("corridor_half_width", 1.5)
    card_dir = out / "cards"
    jobs = []  # (key, draw_card's keyword arguments)
    kept = 0
    in_run = set(zip(df["scene_name"].astype(str), df["controller"].astype(str)))
    for name in chosen:
        logged = None
        rw = out / "trajectories" / f"{_stem(name, 'real_world')}.parquet"
        if rw.is_file() and (name, "real_world") in in_run:
            logged = read_trajectory(rw, out=out)
        for c in order:
            if (name, c) not in in_run:  # a result the run does not list (stale, damaged): no card
                continue
            tp = out / "trajectories" / f"{_stem(name, c)}.parquet"
            row = _read_json(out / "results" / f"{_stem(name, c)}.json")
            if not tp.is_file() or not row:
                continue
            card = card_dir / f"{_stem(name, c)}.png"
            if by_name.get(name) is None and _newer_than(card, tp, out / "results" / f"{_stem(name, c)}.json"):
                # drawn with the scene before it moved: better than a redraw without it
                cs.cards[(name, c)] = card
                kept += 1
                continue
            traj = logged if c == "real_world" and logged is not None else read_trajectory(tp, out=out)
            if not len(traj):
                continue
            jobs.append(((name, c), dict(
                path=card_dir / f"{_stem(name, c)}.png", scene_name=name, controller=c, traj=traj, row=row,
                calls=list(row.get("calls") or []), events=row.get("events"), scene=by_name.get(name),
                mpc=mpc, logged=logged, corridor_half_width=float(corridor))))
    for done, (key, path) in enumerate(_draw_all(jobs, workers), start=1):
        if path is not None:
            cs.cards[key] = path
        if progress is not None:
            progress(done, len(jobs), f"{key[0]} · {key[1]}")
    if cs.note:
        if kept:
            cs.note += (f"; {kept} card{'s' if kept != 1 else ''} drawn with the scenes before (newer than "
                        f"their results) kept as they were, {len(jobs)} drawn from the run's files")
        warnings.warn(f"scene cards: {cs.note}", stacklevel=2)  # the CLI prints it (run and report)
    # the folder holds this report's cards only (a `report --scenes 5` after 12 left 7 old ones)
    current = {Path(p).name for p in cs.cards.values()}
    if card_dir.is_dir():
        for old in card_dir.glob("*.png"):
            if old.name not in current:
                old.unlink(missing_ok=True)
    return cs


def _newer_than(card: Path, *sources: Path) -> bool:
    """Whether ``card`` exists and is at least as new as every existing file of ``sources``."""
    try:
        t = card.stat().st_mtime
        return all(t >= p.stat().st_mtime for p in sources if p.exists())
    except OSError:
        return False

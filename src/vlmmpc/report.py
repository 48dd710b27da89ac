"""Scene table and figure, and the run report: paper tables, figures, report.md and report.html."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vlmmpc.fileio import atomic_write_text, save_figure
from vlmmpc.types import Scene

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    import pandas as pd


def scene_notes(scene: Scene) -> list[str]:
    """What a user must hear about a scene's data (SPEC §1): the loader's ``data_notes``
    (untagged, one image for every keyframe...) and, for any source, a scene without a single
    camera image."""
    notes = list(scene.data_notes)
    if all(im is None for im in scene.images) and not any("no camera image" in n for n in notes):
        notes.append("no camera image: image-based controllers get no frame and E_t no description")
    return notes


#: Controller kinds that look at the camera frame (the image and E_t): for runs without them a
#: scene's image notes are not news (they stay in the manifest).
IMAGE_CONTROLLERS = ("vlm_mpc", "vlm_mpc_no_memory", "vlm_mpc_no_env")


def _is_image_note(note: str) -> bool:
    return "camera image" in note or "cam_front" in note


def relevant_notes(notes: list[str], *, uses_images: bool) -> list[str]:
    """The notes worth a line at the end of a run and at the top of its report: all of them
    when a controller uses the camera frame, else those not about images."""
    return [n for n in notes if uses_images or not _is_image_note(n)]


def scene_summary(scene: Scene) -> dict:
    """One row of ``vlmmpc scenes``: tags, duration, leaders, stop lines, images."""
    return {
        "name": scene.name, "token": scene.token, "location": scene.location,
        "description": scene.description, **scene.tags.as_dict(),
        "duration_s": round(scene.duration, 2), "keyframes": scene.n_keyframes,
        "path_length_m": round(float(scene.ego_s[-1] - scene.ego_s[0]), 1),
        "leaders": len(scene.leader_ids),
        "obstacles": len(scene.obstacles),
        "stop_lines": len(scene.stop_lines),
        "binding_stop_lines": sum(1 for s in scene.stop_lines if s.binds),
        "images": sum(1 for im in scene.images if im is not None),
        "speed_source": scene.speed_source, "source": scene.source,
        "notes": scene_notes(scene),
    }


def plot_scene(scene: Scene, path: str | Path, *, corridor_half_width: float = 1.5) -> Path:
    """PNG: s(t) of the logged ego front bumper and of the objects in the corridor (rear bumper),
    stop lines with their binding interval, ego speed, and the first camera frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(15, 6.2), layout="constrained")
    gs = fig.add_gridspec(2, 2, width_ratios=[1.25, 1], height_ratios=[2.2, 1])
    ax = fig.add_subplot(gs[0, 0])
    axv = fig.add_subplot(gs[1, 0], sharex=ax)
    axi = fig.add_subplot(gs[:, 1])
    front = scene.ego_s + scene.ego.rear_axle_to_front
    ax.plot(scene.t, front, "k-", lw=2.2, label="ego front bumper (log)")
    leaders = set(scene.leader_ids)
    colours = plt.cm.tab10(np.linspace(0, 1, 10))
    n = 0
    for ob in scene.obstacles:
        in_corr = np.abs(ob.d) - ob.width / 2 < corridor_half_width
        ahead = ob.s > scene.ego_s.min() - 10
        if not np.any(in_corr & ahead):
            continue
        rear = np.where(in_corr, ob.s - ob.length / 2, np.nan)
        c = colours[n % 10]
        n += 1
        lab = f"{ob.category.split('.')[-1]} {ob.instance_token[:6]}" + (" (leader)" if ob.instance_token in leaders else "")
        ax.plot(ob.t, rear, "-", color=c, lw=1.6 if ob.instance_token in leaders else 1.0, label=lab)
        ax.plot(ob.t, ob.s - ob.length / 2, ":", color=c, lw=0.8)
    for sl in scene.stop_lines:
        ax.axhline(sl.s, color="tab:red" if sl.binds else "0.6", ls="--", lw=1)
        if sl.binds:
            ax.plot([sl.bind_start, min(sl.bind_end, scene.t[-1])], [sl.s, sl.s], color="tab:red",
                    lw=4, alpha=0.6, solid_capstyle="butt")
        ax.annotate(f"stop line {sl.stop_line_type}{' (binds)' if sl.binds else ''}",
                    (scene.t[0], sl.s), fontsize=7, va="bottom", color="tab:red" if sl.binds else "0.4")
    ax.set_ylabel("s along the ego path (m)")
    tags = ", ".join(k for k, v in scene.tags.as_dict().items() if v) or "no tags"
    ax.set_title(f"{scene.name} — {scene.location} — {tags}\n{scene.description}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    axv.plot(scene.t, scene.ego_v, "k-", label=f"ego speed ({scene.speed_source})")
    gap = scene.leader_gap
    if np.isfinite(gap).any():
        ax2 = axv.twinx()
        ax2.plot(scene.t, gap, "tab:blue", lw=1, label="leader bumper gap")
        ax2.set_ylabel("gap (m)", color="tab:blue")
    axv.set_xlabel("t (s)")
    axv.set_ylabel("v (m/s)")
    axv.legend(fontsize=7, loc="upper left")
    axv.grid(alpha=0.3)
    first = next((im for im in scene.images if im is not None), None)
    if first is not None:
        from PIL import Image

        with Image.open(first) as im:
            axi.imshow(np.asarray(im.convert("RGB")))
        axi.set_title(f"first CAM_FRONT frame: {Path(first).name}", fontsize=7)
    else:
        axi.text(0.5, 0.5, "no CAM_FRONT image", ha="center", va="center")
    axi.axis("off")
    save_figure(fig, path, dpi=90)
    return path


# --------------------------------------------------------------------------------------------
# run report: tables, figures and report.md from what a run wrote to disk

def load_trajectories(out: Path, controllers: list[str], results) -> dict[str, "pd.DataFrame"]:
    """All control-rate samples of each controller, concatenated over the scenes of ``results``
    (the run's metrics rows: only their trajectories, :func:`~vlmmpc.runstore.result_trajectory_paths`)."""
    import pandas as pd

    from vlmmpc.runstore import read_trajectory, result_trajectory_paths

    trajs: dict[str, list] = {c: [] for c in controllers}
    for p in result_trajectory_paths(out, results[results["controller"].isin(controllers)]):
        df = read_trajectory(p, columns=["controller", "v", "a"], out=Path(out))
        c = str(df["controller"].iloc[0]) if len(df) else None
        if c in trajs:
            trajs[c].append(df)
    return {c: pd.concat(v, ignore_index=True) for c, v in trajs.items() if v}


def write_report(out: Path, df, controllers: list[str], scenes: list[Scene] | None = None,
                 *, incomplete: int = 0, card_scenes: int | None | str = "default",
                 incomplete_notes: list[str] | None = None, progress=None) -> Path:
    """TABLE 4 (min PET), TABLE 5 (RMS^a) and the minimum headway as CSV + Markdown, Fig. 7,
    ``report.md`` and ``report.html`` (figures inline). ``incomplete``: results still missing;
    ``incomplete_notes``: why (stale or damaged results, the last run's status).
    ``card_scenes``: scene cards for the worst K scenes plus every flagged one (None: every
    scene; "default": :data:`vlmmpc.cards.DEFAULT_CARD_SCENES`). ``progress(done, total, item)``:
    called as the scene cards are drawn (minutes for a few hundred scenes)."""
    import json

    from vlmmpc import tables as T

    out = Path(out)
    manifest = {}
    if (out / "manifest.json").is_file():
        manifest = json.loads((out / "manifest.json").read_text())
    order = [c for c in controllers if c in set(df["controller"])]
    main, ablation = split_ablations(order, controller_kinds(manifest))
    specs = [  # (stem, metric, aggregation, controllers, title, row label)
        ("table4_min_pet", "min_pet", "min", main, "TABLE 4 — minimum PET (s)", "Minimum PET (s)"),
        ("table5_rms_acc", "rms_acc", "mean", main, "TABLE 5 — smoothness RMS^a (m/s²)", "Mean RMS^a (m/s²)"),
        ("min_headway", "min_headway", "min", order, "Minimum bumper time headway (s) to the road user "
         "ahead — also defined behind a stopped vehicle, where PET is not; a stop line is no road user "
         "(an overrun)", "Minimum headway (s)"),
    ]
    if ablation:
        specs += [("table8_min_pet", "min_pet", "min", ablation, "TABLE 8 — ablations, minimum PET (s)",
                   "Minimum PET (s)"),
                  ("table8_rms_acc", "rms_acc", "mean", ablation, "TABLE 8 — ablations, smoothness RMS^a (m/s²)",
                   "Mean RMS^a (m/s²)")]
    tabs = {}
    for stem, metric, agg, ctls, title, label in specs:
        if not ctls:
            continue
        tabs[stem] = (T.cell_table(df, metric, agg, controllers=ctls), title, label)
        T.write_table(tabs[stem][0], out / "tables", stem, title, row_label=label)
    counts = T.cell_counts(df, controllers=order[:1])
    fig7 = None
    trajs = load_trajectories(out, order, df)
    if trajs:
        fig7 = T.plot_va_distribution(trajs, out / "figures" / "fig7_va.png",
                                      title="Fig. 7 — speed and acceleration distributions")
    paper = T.paper_numbers()
    lines = [f"# Run report: {manifest.get('name', out.name)}", ""]
    skipped = [s for s in manifest.get("skipped_scenes") or [] if isinstance(s, dict)]  # bad data
    lines += [f"> **Skipped for bad data**: scene `{s.get('name', '?')}` — {s.get('reason', '')}" for s in skipped]
    lines += [""] if skipped else []
    lines += headline_lines(df, out, manifest)
    from vlmmpc.influence import influence_headline  # did the model change anything? (issue #14)

    lines += influence_headline(out, df, manifest)
    if manifest:
        lines += [f"- config hash `{manifest.get('config_hash')}`, git `{manifest.get('git_sha')}`, "
                  f"started {manifest.get('started')}, "
                  + (f"{manifest['wall_s']} s" if manifest.get("wall_s") is not None
                     else f"{manifest.get('status') or 'not finished'}: no run time recorded"),
                  f"- {manifest.get('n_scenes')} scenes × {len(order)} controllers; memory "
                  f"`{manifest.get('memory')}`; MPC backend `{manifest['config']['mpc']['backend']}`", ""]
    n_coll = int(df["collision"].sum())
    if incomplete or incomplete_notes:
        why = "".join(f" {n[0].upper()}{n[1:]}." for n in incomplete_notes or [])
        lines += [f"> **Incomplete run**: {incomplete} scene × controller results are missing.{why} "
                  f"Re-run the same `vlmmpc run` command to finish it.", ""]
    lines += ["## Summary", "",
              f"- collisions (at fault, oriented boxes): **{n_coll}**" + (" — " + ", ".join(
                  f"{r.scene_name} ({r.controller}, t={r.collision_time:.1f} s, "
                  f"{getattr(r, 'collision_class', '') or 'contact'})"
                  for r in df[df.collision].itertuples()) if n_coll else ""),
              _contact_line(df, manifest),
              _near_miss_line(df),
              f"- MPC solver failures (fallbacks used): {int(df['solver_failures'].sum())}",
              _overrun_line(df),
              "- PET here is the car-following post-encroachment time (SPEC §7); `pet_paper` in "
              "metrics.csv is the authors' centre time-headway, kept for comparison only.",
              "- RMS^a of simulated runs is over the 10 Hz control samples; of the real-world "
              "trajectory, from its smoothed acceleration (the derivative of its CAN-bus speed or of a fit of s(t), on the same grid; the "
              "authors' code reported half the true value).",
              "", "Scenes per cell (`rni`: r rain, n night, i intersection, - not; the paper's Scenario 1–8 "
              "are S1 `---` … S8 `rni`, the tables' columns in order): " + ", ".join(
                  f"`{cell_code(*c)}` (S{k + 1}) {int(v)}" for k, (c, v) in enumerate(zip(T.CELLS, counts.iloc[0].to_numpy()))),
              ""]
    published = {"table4_min_pet": "TABLE 4 as published (paper; their PET was a centre "
                                   "time-headway, not comparable with ours)",
                 "table5_rms_acc": "TABLE 5 as published (paper; their RMS was half the true value)",
                 "table8_min_pet": "TABLE 8 (PET) as published (paper; their PET was a centre time-headway)",
                 "table8_rms_acc": "TABLE 8 (RMS^a) as published (paper; their RMS was half the true value)"}
    for stem, (tab, title, label) in tabs.items():
        lines += [T.to_markdown(tab, title=f"### {title} — this run", row_label=label), ""]
        if stem in published:
            lines += [T.to_markdown(paper[stem], title=f"### {published[stem]}", row_label=label), ""]
    if fig7 is not None:
        lines += ["## Fig. 7", "", f"![v–a distributions]({fig7.relative_to(out)})", ""]
    lines += upper_layer_section(out, main, ablation, manifest=manifest, paper=paper)
    from vlmmpc.sweep import update_interval_section

    lines += update_interval_section(out, df, manifest)
    from vlmmpc.explain import attention_section  # Fig. 10, when the run recorded attention

    try:
        lines += attention_section(out, manifest)
    except Exception as exc:  # noqa: BLE001 - the attention plots must not cost the report
        log.warning("attention section not written: %s", exc)
        lines += ["## Attention to the image (Fig. 10)", "", f"Not written: {type(exc).__name__}: {exc}", ""]
    from vlmmpc.cards import DEFAULT_CARD_SCENES, write_cards  # scene cards (issue #13)

    cards = write_cards(out, df, order, scenes, manifest,
                        max_scenes=DEFAULT_CARD_SCENES if card_scenes == "default" else card_scenes,
                        progress=progress)
    lines += cards.markdown_lines()
    lines += ["## Files", "", "- `metrics.csv` — one row per scene × controller",
              "- `results/*.json` — each scene × controller result, written atomically as it finished",
              "- `trajectories/*.parquet` — control-rate trajectories (t, s, v, a, u, θ, gap, "
              "obstacle, solver status, solve time)",
              "- `tables/` — TABLES 4, 5 (and 6–8 with an upper layer) and the minimum headway as CSV and Markdown",
              "- `figures/` — Fig. 7 (and Figs. 8–9 with an upper layer)",
              "- `manifest.json` — config, versions, git SHA, seed; `report.html` — this page with figures inline", ""]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines))
    atomic_write_text(out / "report.html", cards.html(markdown_to_html("\n".join(lines), out,
                                                                 title=f"Run report: {manifest.get('name', out.name)}")))
    return path


def busy_slots(df) -> dict[str, tuple[int, int]]:
    """Controller → (upper-layer slots skipped because the model was still busy, all its slots)
    from metrics.csv's ``calls_skipped_busy`` and ``n_calls``; controllers without a skipped slot
    are absent."""
    import pandas as pd

    if "calls_skipped_busy" not in df or "controller" not in df:
        return {}
    num = pd.DataFrame({"controller": df["controller"].astype(str),
                        "skipped": pd.to_numeric(df["calls_skipped_busy"], errors="coerce").fillna(0),
                        "made": pd.to_numeric(df.get("n_calls", 0), errors="coerce").fillna(0)})
    g = num.groupby("controller", sort=False)[["skipped", "made"]].sum()
    return {str(c): (int(r.skipped), int(r.skipped + r.made)) for c, r in g.iterrows() if r.skipped > 0}


def upper_layer_failures(df, out: Path | None = None) -> list[dict]:
    """Controllers whose upper layer failed (SPEC §7), from metrics.csv rows (``df``) and, for
    the error text, ``out/calls.csv``. One dict per controller with calls that did not all end
    valid: ``controller``, ``n_calls``, ``n_failed`` (no valid θ after the re-asks: the fallback
    stayed in force), ``n_transport`` (transport errors: server down, timeout), ``all_failed``
    (every call failed — the results then equal the fallback's, i.e. the memory θ̄ with the MPC)
    and ``error`` (the first error recorded, "" when unknown). Sorted as in ``df``."""
    import pandas as pd

    if "n_calls" not in df or "calls_valid" not in df:
        return []
    errors: dict[str, str] = {}
    calls_path = Path(out) / "calls.csv" if out is not None else None
    if calls_path is not None and calls_path.is_file():
        calls = pd.read_csv(calls_path)
        if "error" in calls:
            bad = _made(calls)
            bad = bad[bad["error"].fillna("").astype(str).str.len() > 0]
            errors = {str(c): str(g["error"].iloc[0]) for c, g in bad.groupby("controller", sort=False)}
    out_rows = []
    for ctl, g in df.groupby("controller", sort=False):
        n = int(pd.to_numeric(g["n_calls"], errors="coerce").fillna(0).sum())
        if n == 0:
            continue
        valid = int(pd.to_numeric(g["calls_valid"], errors="coerce").fillna(0).sum())
        transport = (int(pd.to_numeric(g["calls_transport_error"], errors="coerce").fillna(0).sum())
                     if "calls_transport_error" in g else 0)
        if valid < n:
            out_rows.append({"controller": str(ctl), "n_calls": n, "n_failed": n - valid,
                             "n_transport": transport, "all_failed": valid == 0,
                             "error": errors.get(str(ctl), "")})
    return out_rows


def _short(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 1] + "…"


def failed_calls_consequence(kind: str) -> str:
    """What a failed upper-layer call leaves in force, by controller kind (the report's headline
    and the terminal's end-of-run warning say the same)."""
    if kind == "llm_to_action":
        return "the plan in force was followed on (the MPC with the memory θ̄ before the first valid plan)"
    return "the θ in force was kept for them"


def headline_lines(df, out: Path, manifest: dict) -> list[str]:
    """The report's first lines: controllers whose every upper-layer call failed (their results
    are the fallback's, not the model's), partial failures, and scenes with data problems
    (untagged, no camera image...) from the manifest's scene notes."""
    lines: list[str] = []
    for f in upper_layer_failures(df, out):
        err = f" First error: `{_short(f['error'])}`." if f["error"] else ""
        if f["all_failed"]:
            lines.append(f"> **Every upper-layer call of `{f['controller']}` failed ({f['n_calls']} of "
                         f"{f['n_calls']}, {f['n_transport']} transport error{'' if f['n_transport'] == 1 else 's'}): its results equal the "
                         f"fallback's (the memory θ̄ with the MPC) and say nothing about the model.**{err}")
        else:
            kept = failed_calls_consequence(controller_kinds(manifest).get(f["controller"], f["controller"]))
            lines.append(f"> `{f['controller']}`: {f['n_failed']} of {f['n_calls']} upper-layer calls failed "
                         f"({f['n_transport']} transport error{'' if f['n_transport'] == 1 else 's'}); {kept}.{err}")
    uses_images = any(k in IMAGE_CONTROLLERS for k in controller_kinds(manifest).values())
    noted = [(sc.get("name", "?"), n) for sc in manifest.get("scenes") or []
             for n in relevant_notes(sc.get("notes") or [], uses_images=uses_images)]
    for name, note in noted:
        lines.append(f"> **Data**: scene `{name}`: {note}")
    return lines + [""] if lines else []


def cell_code(rain: bool, night: bool, intersection: bool) -> str:
    """A cell written one way everywhere: ``rni`` with ``-`` for an unset tag (``---`` … ``rni``)."""
    return ("r" if rain else "-") + ("n" if night else "-") + ("i" if intersection else "-")


def _contact_line(df, manifest: dict) -> str:
    """Summary lines: contacts that were not the ego's fault, and which traffic model ran."""
    agents = (manifest.get("config") or {}).get("sim", {}).get("agents", "replay")
    mode = ("- other traffic: **replayed from the log** (`sim.agents: replay`): it cannot react, so a "
            "follower may drive into a slower ego — such contacts are not the ego's collisions"
            if agents == "replay" else
            "- other traffic: vehicles in the ego's lane are **reactive IDM agents** (`sim.agents: idm`); "
            "the rest is replayed from the log")
    if "contacts_not_at_fault" not in df:
        return mode
    n = df["contacts_not_at_fault"].fillna(0).astype(int)
    hit = df[n > 0]
    text = f"- contacts not at fault (hit from behind or the side, or while stopped): **{int(n.sum())}**"
    if len(hit):
        text += (f" in {len(hit)} run{'s' if len(hit) != 1 else ''} — "
                 + ", ".join(f"{r.scene_name} ({r.controller}, {r.contact_not_at_fault_class}"
                             f"{f', {k} contacts' if k > 1 else ''})"
                             for r, k in zip(hit.itertuples(), n[n > 0])))
    return mode + "\n" + text


#: a minimum PET below this without an at-fault collision is listed as a near miss (PET < 1 s is
#: a common threshold for a serious traffic conflict)
NEAR_MISS_PET_S = 1.0


def _near_miss_line(df) -> str:
    """Summary line: runs without an at-fault collision whose minimum PET is below
    :data:`NEAR_MISS_PET_S` — so a "0.00" in the tables reads as what it is (e.g. a cut-in the
    MPC braked for, stopping millimetres short) and not as a collision."""
    import pandas as pd

    pet = pd.to_numeric(df["min_pet"], errors="coerce")
    hit = df[(pet < NEAR_MISS_PET_S) & ~df["collision"].fillna(False).astype(bool)]
    text = f"- near misses (min PET below {NEAR_MISS_PET_S:g} s without an at-fault collision): **{len(hit)}**"
    if len(hit):
        text += " — " + ", ".join(f"{r.scene_name} ({r.controller}, {_pet_text(r.min_pet)})"
                                  for r in hit.sort_values("min_pet").itertuples())
    return text


def _pet_text(x: float) -> str:
    """A PET for a list: 3 significant digits below 0.1 s (``0.000815`` → ``0.000815 s``), else 2 decimals."""
    return f"{x:.3g} s" if x < 0.1 else f"{x:.2f} s"


def _overrun_line(df) -> str:
    """Summary lines: binding stop lines (red lights) crossed and crossing road users not
    yielded to, per run."""
    if "stop_line_overrun" not in df:
        return "- binding stop lines overrun: not recorded (results written before this metric existed)"
    lines = []
    for col, what in (("stop_line_overrun", "binding stop lines (red lights) overrun"),
                      ("crossing_overrun", "crossing road users not yielded to (front bumper past their "
                                           "crossing point while they crossed)")):
        if col not in df:
            continue
        hit = df[df[col].fillna(False).astype(bool)]
        text = f"- {what}: **{len(hit)}**"
        if len(hit):
            text += " — " + ", ".join(f"{r.scene_name} ({r.controller})" for r in hit.itertuples())
        lines.append(text)
    return "\n".join(lines)


def markdown_to_html(text: str, base: Path, *, title: str) -> str:
    """The small Markdown subset the reports use (headings, lists, pipe tables, images, quotes,
    `code`, **bold**) as one self-contained HTML page; images are embedded as base64."""
    import base64
    import html
    import re

    def inline(t: str) -> str:
        t = html.escape(t)
        t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
        return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)

    out, i, lines = [], 0, text.split("\n")
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                cells = [c.strip() for c in lines[i].strip().strip("|").split("|")]
                if not all(set(c) <= set("-: ") for c in cells):
                    rows.append(cells)
                i += 1
            body = "".join("<tr>" + "".join(f"<{'th' if r == 0 else 'td'}>{inline(c)}</{'th' if r == 0 else 'td'}>"
                                             for c in row) + "</tr>" for r, row in enumerate(rows))
            out.append(f"<table>{body}</table>")
            continue
        m = re.match(r"!\[([^\]]*)\]\(([^)]+)\)", ln)
        if m:
            img = Path(base) / m.group(2)
            if img.is_file():
                data = base64.b64encode(img.read_bytes()).decode()
                out.append(f'<p><img alt="{html.escape(m.group(1))}" src="data:image/png;base64,{data}"></p>')
        elif ln.startswith("#"):
            level = len(ln) - len(ln.lstrip("#"))
            out.append(f"<h{level}>{inline(ln[level:].strip())}</h{level}>")
        elif ln.startswith("- "):
            items = []
            while i < len(lines) and lines[i].startswith("- "):
                items.append(f"<li>{inline(lines[i][2:])}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
            continue
        elif ln.startswith("> "):
            out.append(f"<blockquote>{inline(ln[2:])}</blockquote>")
        elif ln.strip():
            out.append(f"<p>{inline(ln)}</p>")
        i += 1
    style = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
             "text-align:right}th{background:#f3f3f3}img{max-width:100%}code{background:#f3f3f3}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>" + "\n".join(out) + "</body></html>")


def _skipped_mask(calls):
    """One bool per row of calls.csv: a slot skipped while the upper layer was busy (``skipped``
    set; "" / NaN when a call was made)."""
    import pandas as pd

    if "skipped" not in calls:
        return pd.Series(False, index=calls.index)
    col = calls["skipped"]
    return col.notna() & (col.astype(str).str.strip() != "")


def _made(calls):
    """The calls actually made (rows of slots skipped while the upper layer was busy dropped)."""
    made = calls[~_skipped_mask(calls)]
    if "model" in made:  # a server asked without a model name logs "" (read back as NaN), which
        made = made.assign(model=made["model"].fillna("").astype(str))  # groupby would drop
    return made


def clamped_flags(calls):
    """One bool per row of calls.csv: the accepted answer was clamped into the bounds (its
    ``clamped`` column is a non-empty JSON list; "" / NaN / "[]" when nothing was)."""
    import pandas as pd

    if "clamped" not in calls:
        return pd.Series(False, index=calls.index)
    col = calls["clamped"].fillna("").astype(str).str.strip()
    return ~col.isin(["", "[]", "nan", "None"])


def skipped_busy(calls) -> dict[str, int]:
    """Controller → upper-layer slots skipped because the model was still answering the
    previous call (rows of calls.csv with ``skipped`` set; metrics.csv's ``calls_skipped_busy``).
    Controllers without skipped slots are absent."""
    if "skipped" not in calls or not len(calls):
        return {}
    mask = _skipped_mask(calls)
    return {str(c): int(n) for c, n in calls.loc[mask, "controller"].value_counts(sort=False).items()}


def completion_table(calls, controllers: list[str]):
    """TABLE 6/7: per controller and model, the calls made, the upper-layer slots skipped
    because the model was still busy with the previous call (*skipped (busy)*, per controller:
    a skipped slot names no model, so the count goes to the controller's first row), the share
    of calls valid on the first attempt as answered (a clamped answer is a repair, not valid
    first: SPEC §7), the share of scenes whose every call was valid after retries with none
    clamped, clamped answers, fallbacks and latency."""
    import pandas as pd

    from vlmmpc import metrics as M

    rows = []
    made = _made(calls)
    made = made.assign(_clamped=clamped_flags(made))
    skipped = skipped_busy(calls)
    for (ctl, model), g in made.groupby(["controller", "model"], sort=False):
        # the flat per-call lists in the order of the per-scene ones (completion_summary)
        scenes = list(g.groupby("scene_name", sort=False, dropna=False))
        per_scene = {s: list(gs["valid"].astype(bool)) for s, gs in scenes}
        first = [bool(x) for _, gs in scenes for x in gs["valid_first"].astype(bool)]
        clamped = {s: list(gs["_clamped"]) for s, gs in scenes}
        comp = M.completion_summary(first, per_scene, clamped=clamped)
        lat = M.latency_summary(g["latency"].astype(float))
        rows.append({"controller": ctl, "model": f"{g['backend'].iloc[0]}:{model}", "calls": len(g),
                     "skipped (busy)": skipped.pop(str(ctl), 0),
                     "valid first attempt (%)": 100 * comp["call_completion"],
                     "scenes all valid (%)": 100 * comp["scene_completion"],
                     "clamped": comp["clamped"],
                     "fallbacks": comp["fallbacks"], "cached": int(g["cached"].astype(bool).sum()),
                     "latency mean (s)": lat["mean"], "median (s)": lat["median"], "p95 (s)": lat["p95"]})
    nan = float("nan")
    for ctl, n in skipped.items():  # every slot skipped: no call made (not reachable in a run)
        rows.append({"controller": ctl, "model": "", "calls": 0, "skipped (busy)": n,
                     "valid first attempt (%)": nan, "scenes all valid (%)": nan, "clamped": 0,
                     "fallbacks": 0, "cached": 0, "latency mean (s)": nan, "median (s)": nan, "p95 (s)": nan})
    df = pd.DataFrame(rows)
    if len(df):
        df["_o"] = df["controller"].map({c: i for i, c in enumerate(controllers)})
        df = df.sort_values("_o", kind="stable").drop(columns="_o").set_index("controller")
    return df


def plot_latency(calls, path: Path, *, title: str) -> Path:
    """Figs. 8–9: response-time histograms per controller/model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(_made(calls).groupby(["controller", "model"], sort=False))
    fig, axes = plt.subplots(1, max(len(groups), 1), figsize=(4.2 * max(len(groups), 1), 3.3), squeeze=False,
                             sharey=True, layout="constrained")
    for ax, ((ctl, model), g) in zip(axes[0], groups):
        lat = g["latency"].astype(float).to_numpy()
        ax.hist(lat, bins=min(30, max(5, len(lat) // 2)), color="tab:blue", alpha=0.8)
        ax.axvline(np.mean(lat), color="k", ls="--", lw=1, label=f"mean {np.mean(lat):.2f} s")
        ax.set_title(f"{ctl}\n{model}", fontsize=9)
        ax.set_xlabel("response time (s)")
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("calls")
    fig.suptitle(title)
    save_figure(fig, path, dpi=90)
    return path


#: Controller kinds that are ablations of ``vlm_mpc`` (TABLES 7–8 rather than 4–6).
ABLATIONS = ("vlm_mpc_no_memory", "vlm_mpc_no_env")


def controller_kinds(manifest: dict) -> dict[str, str]:
    """Label → controller kind (``name``) from a run manifest's config (labels default to the
    name)."""
    out = {}
    for spec in (manifest.get("config") or {}).get("controllers") or []:
        out[spec.get("label") or spec["name"]] = spec["name"]
    return out


def split_ablations(order: list[str], kinds: dict[str, str]) -> tuple[list[str], list[str]]:
    """(controllers of TABLES 4–6, controllers of TABLES 7–8). The ablation group is empty
    when the run has no ablation; otherwise it is the ablations plus every ``vlm_mpc``, the
    paper's TABLE 8 rows."""
    kind = {c: kinds.get(c, c) for c in order}
    main = [c for c in order if kind[c] not in ABLATIONS]
    if not any(kind[c] in ABLATIONS for c in order):
        return main, []
    return main, [c for c in order if kind[c] in ABLATIONS or kind[c] == "vlm_mpc"]


#: Controller kinds without an image (Fig. 9 rather than Fig. 8).
TEXT_ONLY = ("llm_mpc", "llm_to_action")


def _frames_not_sent(calls) -> dict[str, tuple[int, int, str]]:
    """Per image-input controller whose calls went out without the camera frame in some calls:
    (calls without it, calls made, the reasons recorded in ``image_note``). SPEC §4: a run that
    does not send the image (``vlm.send_image: false``, a text-only model) says so."""
    if "image_sent" not in calls:
        return {}
    made = _made(calls)
    out = {}
    for ctl, g in made.groupby(made["controller"].astype(str), sort=False):
        sent = g["image_sent"].astype(str).str.strip().str.lower().isin(["true", "1", "1.0"])
        if (~sent).any():
            notes = g.loc[~sent, "image_note"].fillna("").astype(str) if "image_note" in g else []
            why = "; ".join(dict.fromkeys(n for n in notes if n and n != "nan"))
            out[ctl] = (int((~sent).sum()), int(len(g)), why)
    return out


def upper_layer_section(out: Path, main: list[str], ablation: list[str], *, manifest: dict,
                        paper: dict) -> list[str]:
    """Report lines for the upper layer: TABLE 6 (completion and response time per controller
    and model, ``main`` controllers), TABLE 7 (the same for ``ablation``: the ablations and
    ``vlm_mpc``), the published TABLES 6–7 (``paper``) beside them, and Figs. 8/9 (if any
    calls). ``manifest``: the run's, for the E_t note and the controller kinds."""
    import pandas as pd

    from vlmmpc import tables as T

    p = Path(out) / "calls.csv"
    if not p.is_file():
        return []
    calls = pd.read_csv(p)
    if not len(calls):
        return []
    lines = ["## Upper layer", ""]
    note = manifest.get("environment_note")
    if note:
        lines += [f"- **{note}**"]
    lines += ["- completion: *valid first attempt* is the paper's completion rate (a call whose first "
              "answer, as answered, parses and is inside the SPEC §4 bounds; an answer clamped into the "
              "bounds is a repair and counts under *clamped*, not as valid first); *scenes all valid* "
              "counts scenes where every call ended valid after re-asks and none was clamped; a fallback "
              "keeps the θ in force; *skipped (busy)* counts upper-layer slots skipped because the model "
              "was still answering the previous call (no call was made; the θ in force stayed)",
              "- every call's rendered prompt, image hash, raw answer, parsed θ, validity, attempts, "
              "tokens and per-turn latency are in `calls.csv`", ""]
    made_n = _made(calls)["controller"].astype(str).value_counts()
    busy = skipped_busy(calls)
    for ctl, n in busy.items():
        slots = n + int(made_n.get(ctl, 0))
        lines += [f"> `{ctl}`: {n} of {slots} upper-layer slots skipped because the model was still "
                  "answering the previous call (its response time — measured, or the fixed one of sim.latency: fixed — exceeded Δt^u); the θ in force stayed "
                  "for them (`calls_skipped_busy` in `metrics.csv`)."]
    lines += [""] if busy else []
    for stem, ctls, title, pub in (
            ("table6_completion", main, "TABLE 6 — completion rate and response time per controller and model",
             "table6_completion"),
            ("table7_completion", ablation, "TABLE 7 — ablations: completion rate and response time",
             "table7_completion")):
        sub = calls[calls["controller"].isin(ctls)]
        if not ctls or not len(sub):
            continue
        comp = completion_table(sub, ctls)
        title = f"### {title} — this run"
        T.write_table(comp, Path(out) / "tables", stem, title, floatfmt=".2f")
        lines += [T.to_markdown(comp, title=title, floatfmt=".2f"), ""]
        if pub in paper:
            pt = paper[pub]
            pt = pt.set_index("controller") if "controller" in pt.columns else pt
            lines += [T.to_markdown(pt, title=f"### TABLE {pub[5]} as published (paper)"), ""]
    kinds = controller_kinds(manifest)
    text_only = calls["controller"].map(lambda c: kinds.get(c, c) in TEXT_ONLY).astype(bool)
    blind = _frames_not_sent(calls[~text_only])
    lines[2:2] = [x for ctl, (n_not, n, why) in blind.items() for x in (
        f"> **`{ctl}`: no camera frame reached the model in {n_not} of {n} calls**"
        f"{f' ({why})' if why else ''} — those answers come from the prompt's text alone "
        f"(E_t, S_t, the memory), not from the image", "")]
    fig8 = "Fig. 8 — response times, image-input controllers"
    if blind and all(n_not == n for n_not, n, _ in blind.values()) and set(blind) == set(
            calls.loc[~text_only, "controller"].astype(str)):
        fig8 += " (no frame was sent in this run)"
    for sub, stem, title in ((calls[~text_only], "fig8_response_time_vlm", fig8),
                             (calls[text_only], "fig9_response_time_llm",
                              "Fig. 9 — response times, text-only controllers")):
        if len(sub):
            f = plot_latency(sub, Path(out) / "figures" / f"{stem}.png", title=title)
            lines += [f"![{title}]({f.relative_to(out)})", ""]
    return lines

"""The ``vlmmpc`` command line (Typer)."""

from __future__ import annotations

import json
import logging
import sys
import time
import warnings
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from typer.core import TyperGroup
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from vlmmpc.config import ConfigError, load_config, load_scenes_config
from vlmmpc.data.errors import DataError
from vlmmpc.fileio import OutputError, ensure_writable_dir, is_file_system_error, os_error_message
from vlmmpc.interrupts import stop_on_signals
from vlmmpc.types import InvalidParamsError
from vlmmpc.units import metrics_help

class _Group(TyperGroup):
    """The ``vlmmpc`` group: ``-v``/``--verbose`` anywhere on the line (moved before the
    subcommand, up to a ``--``), ``--set`` shown as ``KEY=VALUE`` and flags without a type
    (``<bool>``) in ``--help``."""

    def parse_args(self, ctx, args):
        cut = args.index("--") if "--" in args else len(args)
        verbose = [a for a in args[:cut] if a in ("-v", "--verbose")]
        rest = [a for a in args[:cut] if a not in ("-v", "--verbose")] + list(args[cut:])
        return super().parse_args(ctx, verbose + rest)

    def get_command(self, ctx, name):
        cmd = super().get_command(ctx, name)
        if cmd is not None:
            _tidy_help(cmd)
        return cmd

    def get_help_option(self, ctx):
        for p in self.params:  # --verbose
            _no_metavar(p)
        return _no_metavar(super().get_help_option(ctx))


def _no_metavar(opt):
    if opt is not None and getattr(opt, "is_flag", False):
        opt.metavar = ""
    return opt


def _tidy_help(cmd) -> None:
    for p in cmd.params:
        if getattr(p, "is_flag", False) and p.metavar is None:
            p.metavar = ""
        elif "--set" in getattr(p, "opts", ()) and p.metavar is None:
            p.metavar = "KEY=VALUE"
        elif getattr(p, "multiple", False) and p.metavar is None and getattr(p, "opts", None):
            p.metavar = max(p.opts, key=len).lstrip("-").upper().replace("-", "_")  # not <list[str]>
    if not getattr(cmd, "_tidy", False):
        orig = cmd.get_help_option
        cmd.get_help_option = lambda ctx: _no_metavar(orig(ctx))
        cmd._tidy = True


app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_Group,
                  help="VLM-MPC: a vision-language model tunes a longitudinal MPC, replayed in "
                       "closed loop on nuScenes scenes.")
console = Console(stderr=True)


def _drop_if_empty(folder: Path | None, created: bool) -> None:
    """Remove ``folder`` if this command created it and a failure left it empty (a config or data
    error before anything was written left an empty ``--out`` behind)."""
    if folder is not None and created:
        try:
            folder.rmdir()  # only an empty folder
        except OSError:
            pass


def _fail(msg: str) -> None:
    console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=2)


class _LogProgress:
    """The progress of long work when stderr is not a terminal (a log file, nohup, a batch
    job), where rich draws its bar only once, at the end: a line per task when it starts, then
    at most every ``every_s`` seconds, and its final state (done/total, the current item,
    elapsed time and the time left at this run's rate)."""

    def __init__(self, every_s: float = 30.0, clock=time.monotonic):
        self.every_s, self._clock = float(every_s), clock
        self._tasks: list[dict] = []

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        for t in self._tasks:
            self._line(t, force=True)

    def add_task(self, description: str, total=None, item: str = "", **_) -> int:
        now = self._clock()
        self._tasks.append({"desc": description, "total": total, "done": 0, "item": item, "t0": now,
                            "base": 0, "last": None, "shown": None})
        return len(self._tasks) - 1

    def update(self, task: int, *, total=None, completed=None, item=None, advance=None, **_) -> None:
        t = self._tasks[task]
        if total is not None:
            t["total"] = total
        if completed is not None:
            t["done"] = completed
        if advance:
            t["done"] += advance
        if item is not None:
            t["item"] = item
        self._line(t)

    def reset(self, task: int, *, total=None, completed: int = 0, item=None, **_) -> None:
        """Restart the task's clock at ``completed`` (a resumed run: the time left is timed on
        this run's work only)."""
        t = self._tasks[task]
        t.update(t0=self._clock(), base=completed)
        self.update(task, total=total, completed=completed, item=item)

    def _line(self, t: dict, force: bool = False) -> None:
        now = self._clock()
        state = (t["done"], t["total"])
        finished = bool(t["total"]) and t["done"] >= t["total"]  # a line as soon as it is done
        if state == t["shown"] or not (force or finished or t["last"] is None or now - t["last"] >= self.every_s):
            return
        el = now - t["t0"]
        msg = f"{t['desc']}: {t['done']}" + (f"/{t['total']}" if t["total"] else "")
        if t["item"]:
            msg += f" {t['item']}"
        msg += f" — {el:.0f} s"
        rate = (t["done"] - t["base"]) / el if el > 0 else 0.0
        if t["total"] and rate > 0 and t["done"] < t["total"]:
            msg += f", ≈ {(t['total'] - t['done']) / rate:.0f} s left"
        console.print(msg, highlight=False, markup=False, soft_wrap=True)
        t["last"], t["shown"] = now, state


def _progress():
    """A rich progress bar on a terminal; plain lines every 30 s otherwise (:class:`_LogProgress`)."""
    if not console.is_terminal:
        return _LogProgress()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[item]}"), TimeRemainingColumn(), console=console,
                    transient=False)


def _bar_updater(prog: Progress, task):
    """A ``progress(done, total, item)`` callback: the first call (the results a resumed run
    already has) restarts the bar there, so the ETA is timed on the work done in this run only."""
    first = [True]

    def update(done: int, total: int, item: str) -> None:
        if first[0]:
            first[0] = False
            prog.reset(task, total=total, completed=done, item=item)
        else:
            prog.update(task, total=total, completed=done, item=item)

    return update


def _lazy_bar(prog: Progress, description: str):
    """A ``progress(done, total, item)`` callback whose task appears at its first call (the
    scene cards, drawn at the end of a run or by `vlmmpc report`)."""
    state: dict = {}

    def update(done: int, total: int, item: str) -> None:
        if "task" not in state:
            state["task"] = prog.add_task(description, total=total, item=item)
        prog.update(state["task"], total=total, completed=done, item=item)

    return update


def _load_scenes(prog: Progress, scenes_cfg):
    """The configured scenes, with a progress bar (generation of the synthetic set included)."""
    from vlmmpc.data.sources import load_configured_scenes

    task = prog.add_task("loading scenes", total=None, item="")
    out = load_configured_scenes(scenes_cfg, progress=lambda i, n, nm: prog.update(task, completed=i, total=n, item=nm))
    prog.update(task, total=max(len(out), 1), completed=max(len(out), 1), item="")
    return out


def _print_warnings(caught, *, skip: str = "") -> None:
    for w in caught:
        if not skip or skip not in str(w.message):
            console.print(f"[yellow]warning:[/] {w.message}", highlight=False, soft_wrap=True)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log more.")) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


@app.command()
def synth(out: Path = typer.Option(Path("data/synthetic"), "--out", help="Dataset root to write."),
          scenes: int = typer.Option(16, "--scenes", min=1, help="Number of scenes (16 = the default set; up to about 900 with the default mix: a larger N is refused saying where the maps filled up)."),
          seed: int = typer.Option(0, "--seed", help="Seed: same seed, byte-identical output."),
          version: str = typer.Option("v1.0-mini", "--version", help="Table folder name."),
          noise: float = typer.Option(1.0, "--noise", min=0.0, help="Driver/annotation noise scale (0 = none)."),
          no_images: bool = typer.Option(False, "--no-images", help="Skip the CAM_FRONT JPEGs."),
          mix: Optional[Path] = typer.Option(None, "--mix", help="YAML with the cell/scenario mix (see docs/data.md)."),
          cells: Optional[str] = typer.Option(None, "--cells", help="Cell weights, e.g. '---=1,r--=1,rni=2' (r rain, n night, i intersection)."),
          kinds: Optional[str] = typer.Option(None, "--scenarios", help="Scenario weights, e.g. 'leader_brake_accel=3,late_crossing=1'."),
          parking_lots: Optional[float] = typer.Option(None, "--parking-lots", min=0.0, max=1.0, help="Fraction of road scenes beside a parking lot."),
          curved: Optional[float] = typer.Option(None, "--curved", min=0.0, max=1.0, help="Fraction of road scenes on an S-bend."),
          force: bool = typer.Option(False, "--force", help="Replace another synthetic set already in --out.")) -> None:
    """Write a synthetic dataset in the exact nuScenes on-disk format (loads with the real devkit).

    The first 16 scenes are the default set (two per rain x night x intersection cell); more are
    distinct scenes drawn by the mix (default: every cell equally, mostly car following). A
    folder holding a nuScenes copy is refused; another synthetic set is replaced only with --force."""
    from vlmmpc.data.scenarios import SynthMix
    from vlmmpc.data.synthetic import SynthError, generate, replace_problem

    try:
        spec: dict = {}
        if mix is not None:
            import yaml

            try:
                spec = yaml.safe_load(mix.read_text()) or {}
            except (OSError, yaml.YAMLError) as exc:
                _fail(f"--mix {mix}: {exc}")
            spec = spec.get("mix", spec) if isinstance(spec, dict) else {}
        if cells is not None:
            spec["cells"] = SynthMix.parse_weights(cells)
        if kinds is not None:
            spec["scenarios"] = SynthMix.parse_weights(kinds)
        if parking_lots is not None:
            spec["parking_lot"] = parking_lots
        if curved is not None:
            spec["curved"] = curved
        the_mix = SynthMix.from_dict(spec)
    except ValueError as exc:
        _fail(f"synthetic mix: {exc}")
    problem = replace_problem(out, n_scenes=scenes, seed=seed, version=version, noise=noise, force=force)
    if problem is not None:
        _fail(f"--out {problem}")
    try:
        ensure_writable_dir(out, what="--out")
        with _progress() as prog:
            task = prog.add_task("synthesising scenes", total=scenes, item="")
            summary = generate(out, n_scenes=scenes, seed=seed, version=version, noise=noise,
                               images=not no_images, mix=the_mix,
                               progress=lambda i, n, name: prog.update(task, completed=i, item=name))
    except (SynthError, OutputError) as exc:
        _fail(str(exc))
    console.print(f"wrote {len(summary.scene_names)} scenes and {summary.n_images} CAM_FRONT images "
                  f"to {summary.root} ({version}); ground truth in {summary.root}/synthetic_ground_truth.json")


@app.command(epilog="Units: duration s, path length m, speed m/s; s along the ego path in m in --plot figures.")
def scenes(config: Optional[Path] = typer.Option(None, "--config", help="A run config (its `scenes:` section: the scenes `vlmmpc run` would use) or a scenes-only YAML."),
           dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (overrides the config)."),
           version: Optional[str] = typer.Option(None, "--version", help="nuScenes version folder, e.g. v1.0-mini."),
           source: Optional[str] = typer.Option(None, "--source", help="synthetic | nuscenes | authors."),
           name: list[str] = typer.Option([], "--name", help="Only this scene (repeatable)."),
           set_: list[str] = typer.Option([], "--set", help="Override a config key: dotted.key=value."),
           as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
           plot: Optional[Path] = typer.Option(None, "--plot", help="Write one PNG per scene into this folder.")) -> None:
    """List scenes with tags, duration, leader and stop-line counts (and plot them)."""
    from vlmmpc.report import plot_scene, scene_summary

    overrides = list(set_)
    if dataroot is not None:
        overrides.append(f"scenes.dataroot={dataroot}")
        if source is None and config is None:
            source = _source_of(dataroot)  # the same rule as `vlmmpc run --dataroot`
    if source is not None:
        overrides.append(f"scenes.source={source}")
    if version is not None:
        overrides.append(f"scenes.version={version}")
    if name:
        overrides.append(f"scenes.names={json.dumps(list(name))}")
    try:
        cfg = load_scenes_config(config, overrides)
        if plot is not None:
            ensure_writable_dir(plot, what="--plot")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with _progress() as prog:
                loaded = _load_scenes(prog, cfg)
        _print_warnings(caught)
    except (ConfigError, DataError, OutputError) as exc:
        _fail(str(exc))
    rows = [scene_summary(s) for s in loaded]
    if plot is not None:
        for s in loaded:
            plot_scene(s, plot / f"{s.name}.png", corridor_half_width=cfg.build.corridor_half_width)
        console.print(f"wrote {len(loaded)} figures to {plot}")
    if as_json:
        sys.stdout.write(json.dumps(rows, indent=1) + "\n")
        return
    table = Table(title=f"{len(rows)} scenes ({cfg.source})")
    for col in ("name", "location", "tags", "duration (s)", "keyframes", "leaders", "stop lines (binding)",
                "images", "speed"):
        table.add_column(col)
    for r in rows:
        tags = "".join(ch if r[k] else "·" for k, ch in (("rain", "R"), ("night", "N"),
                                                        ("intersection", "I"), ("parking_lot", "P")))
        table.add_row(r["name"], r["location"], tags, f"{r['duration_s']:.1f}", str(r["keyframes"]),
                      str(r["leaders"]), f"{r['stop_lines']} ({r['binding_stop_lines']})", str(r["images"]),
                      r["speed_source"])
    out = Console(width=None if sys.stdout.isatty() else 150)
    out.print(table)
    out.print("tags: R rain, N night, I intersection, P parking lot")


@app.command(epilog=metrics_help())
def run(config: Path = typer.Option(..., "--config", help="Experiment YAML, e.g. configs/mpc.yaml."),
        out: Optional[Path] = typer.Option(None, "--out", help="Output directory (default runs/<name>)."),
        dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (overrides scenes.dataroot; "
                                                "an authors' CSV folder sets scenes.source=authors, a nuScenes copy "
                                                "scenes.source=nuscenes, a set written by `vlmmpc synth` keeps synthetic)."),
        version: Optional[str] = typer.Option(None, "--version", help="nuScenes version folder, e.g. v1.0-trainval "
                                              "(overrides scenes.version)."),
        set_: list[str] = typer.Option([], "--set", help="Override a config key: dotted.key=value."),
        force: bool = typer.Option(False, "--force", help="Redo finished results (default: resume)."),
        strict: bool = typer.Option(False, "--strict", help="Exit with status 1 when every upper-layer call of "
                                    "a controller failed (e.g. server unreachable): its results are the fallback's.")
        ) -> None:
    """Run the configured controllers over the configured scenes and write metrics, tables,
    figures, trajectories, manifest.json and report.md. Re-running resumes. A controller whose
    every upper-layer call failed is reported loudly at the end (and in the report's first
    lines); ``--strict`` makes that an exit status of 1."""
    from vlmmpc.experiment import RunConfig, RunStoreError, run_experiment

    set_ = list(set_)
    if dataroot is not None:
        set_.append(f"scenes.dataroot={dataroot.expanduser().resolve()}")  # absolute: `vlmmpc report` from anywhere
        set_.append(f"scenes.source={_source_of(dataroot)}")
    if version is not None:
        set_.append(f"scenes.version={version}")
    out_dir, created = None, False
    try:
        cfg = load_config(config, RunConfig, list(set_))
        out_dir = out or cfg.out_dir or Path("runs") / cfg.name
        created = not out_dir.exists()
        ensure_writable_dir(out_dir, what="--out")
        if any(c.name != "real_world" for c in cfg.controllers):  # a bad memory fails before the scenes load
            from vlmmpc.memory import ReferenceMemory

            ReferenceMemory.load(cfg.memory).check(v_max=cfg.mpc.v_max)
        with warnings.catch_warnings(record=True) as caught, stop_on_signals():
            warnings.simplefilter("always")
            with _progress() as prog:
                scenes_ = _load_scenes(prog, cfg.scenes)
                task2 = prog.add_task("scene × controller", total=len(scenes_) * len(cfg.controllers), item="")
                df = run_experiment(cfg, out_dir, scenes=scenes_, force=force,
                                    progress=_bar_updater(prog, task2),
                                    report_progress=_lazy_bar(prog, "drawing scene cards"))
        _print_warnings(caught, skip="CAM_FRONT files are missing")
    except KeyboardInterrupt as exc:
        _interrupted(exc, "the finished results are kept; re-run the same command to resume")
    except (ConfigError, DataError, KeyError, InvalidParamsError, RuntimeError, RunStoreError, OutputError) as exc:
        _drop_if_empty(out_dir, created)
        _fail(str(exc).strip('"'))
    except OSError as exc:
        if not is_file_system_error(exc):
            raise
        _drop_if_empty(out_dir, created)
        _fail(f"cannot write the run's outputs: {os_error_message(exc)} — free some space or choose another --out")
    _print_summary(df, f"{cfg.name}: {len(df)} runs → {out_dir}")
    failed = _end_of_run_warnings(df, out_dir, scenes_, cfg)
    console.print(f"report: {out_dir / 'report.md'}")
    if strict and failed:
        console.print(f"[bold red]--strict:[/] every upper-layer call of {', '.join(failed)} failed; exiting with "
                      f"status 1", highlight=False, soft_wrap=True)
        raise typer.Exit(code=1)


def _print_summary(df, title: str) -> None:
    """The end-of-run table, one row per controller: the safety numbers side by side, so a PET of
    0 reads with the contact it comes from (at fault, or not: hit from behind or the side, while
    stopped) and the red lights / crossings run are not only in the report."""
    from vlmmpc.tables import format_cell

    def col(name):  # metrics.csv of an older run may lack a column
        return df[name] if name in df else 0

    d = df.assign(_nf=col("contacts_not_at_fault"), _sl=col("stop_line_overrun"), _cr=col("crossing_overrun"))
    summary = d.groupby("controller", sort=False).agg(
        scenes=("scene_name", "count"), min_pet=("min_pet", "min"), rms_acc=("rms_acc", "mean"),
        collisions=("collision", "sum"), not_at_fault=("_nf", "sum"), red=("_sl", "sum"), crossing=("_cr", "sum"),
        solver_failures=("solver_failures", "sum"))
    table = Table(title=title, caption="collisions: at fault (oriented boxes); other contacts: not at fault (hit from "
                                       "behind or the side, or while stopped); overruns: binding stop lines (red "
                                       "lights) / crossing road users not yielded to")
    for col_name in ("controller", "scenes", "min PET (s)", "mean RMS a (m/s²)", "collisions", "other contacts",
                     "overruns", "solver failures"):
        table.add_column(col_name)
    for name, r in summary.iterrows():
        table.add_row(str(name), str(int(r.scenes)), format_cell(r.min_pet, ".2f"), format_cell(r.rms_acc, ".3f"),
                      str(int(r.collisions)),
                      str(int(r.not_at_fault)), f"{int(r.red)} / {int(r.crossing)}", str(int(r.solver_failures)))
    Console(width=None if sys.stdout.isatty() else 150).print(table)


def _interrupted(exc: KeyboardInterrupt, what: str) -> None:
    """Ctrl-C or SIGTERM: one line, no traceback, the shell's status (130 / 143)."""
    from vlmmpc.interrupts import Terminated, exit_status

    how = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted (Ctrl-C)"
    console.print(f"[bold yellow]{how}[/]: nothing half-done was stored; {what}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=exit_status(exc))


#: the share of a controller's control steps with a failed MPC solve above which a run warns
SOLVER_FAILURE_WARN = 0.01


def _end_of_run_warnings(df, out_dir: Path, scenes_, cfg) -> list[str]:
    """Say loudly which controllers' upper layer failed (every call: their results equal the
    fallback's) and which scenes have data problems; returns the controllers whose every call
    failed."""
    from vlmmpc.report import (IMAGE_CONTROLLERS, busy_slots, failed_calls_consequence, relevant_notes, scene_notes,
                               upper_layer_failures)

    kinds = {c.label or c.name: c.name for c in cfg.controllers}
    all_failed = []
    for f in upper_layer_failures(df, out_dir):
        err = f" First error: {f['error'][:300]}" if f["error"] else ""
        if f["all_failed"]:
            all_failed.append(f["controller"])
            console.print(f"[bold red]EVERY UPPER-LAYER CALL OF {f['controller']} FAILED[/] ({f['n_calls']} of "
                          f"{f['n_calls']}, {f['n_transport']} transport error{'' if f['n_transport'] == 1 else 's'}): its results equal the fallback's "
                          f"(the memory θ̄ with the MPC) and say nothing about the model.{err}",
                          highlight=False, soft_wrap=True)
        else:
            console.print(f"[yellow]warning:[/] {f['controller']}: {f['n_failed']} of {f['n_calls']} upper-layer "
                          f"calls failed ({f['n_transport']} transport error{'' if f['n_transport'] == 1 else 's'}); "
                          f"{failed_calls_consequence(kinds.get(f['controller'], f['controller']))}.{err}",
                          highlight=False, soft_wrap=True)
    for ctl, (n, slots) in busy_slots(df).items():
        console.print(f"[yellow]warning:[/] {ctl}: {n} of {slots} upper-layer slots skipped because the model was "
                      f"still answering the previous call (its response time — measured, or the fixed one of sim.latency: fixed — exceeded Δt^u); the θ in force "
                      f"stayed for them — see TABLES 6–7",
                      highlight=False, soft_wrap=True)
    if "solver_failures" in df and "n_steps" in df:  # the fallback, not the MPC, drove those steps
        sums = df.groupby("controller", sort=False)[["solver_failures", "n_steps"]].sum()
        for ctl, r in sums.iterrows():
            if r.n_steps and r.solver_failures / r.n_steps > SOLVER_FAILURE_WARN:
                console.print(f"[yellow]warning:[/] {ctl}: the MPC failed at {int(r.solver_failures)} of "
                              f"{int(r.n_steps)} control steps (the shifted plan, maximum braking or coasting drove "
                              f"them): its results describe the fallback more than the MPC — check the mpc "
                              f"settings (solver_status in the trajectories says why)", highlight=False, soft_wrap=True)
    uses_images = any(c.name in IMAGE_CONTROLLERS for c in cfg.controllers)
    noted = [s.name for s in scenes_ if relevant_notes(scene_notes(s), uses_images=uses_images)]
    if noted:
        console.print(f"[yellow]data:[/] {len(noted)} scene(s) with data notes (untagged, no image, ...): "
                      f"{', '.join(noted[:10])}{' ...' if len(noted) > 10 else ''} — see the report's first lines",
                      highlight=False, soft_wrap=True)
    return all_failed


@app.command(epilog=metrics_help())
def report(run_dir: Path = typer.Argument(..., help="The --out folder of a `vlmmpc run`."),
           card_scenes: str = typer.Option("12", "--scenes", metavar="K|all",
                                           help="Scene cards for the worst K scenes plus every flagged one "
                                                "(contact or overrun); `all`: every scene; 0: flagged only.")
           ) -> None:
    """Rebuild metrics.csv, tables, figures, report.md and report.html (with the scene cards,
    docs/reporting.md) from stored results (no re-simulation)."""
    from vlmmpc.experiment import RunStoreError, rebuild_report

    k = None if card_scenes.strip().lower() == "all" else card_scenes.strip()
    if k is not None and not k.isdigit():
        _fail(f"--scenes {card_scenes}: give a number of scenes K (0 or more) or `all`")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with _progress() as prog:
                df = rebuild_report(run_dir, card_scenes=None if k is None else int(k),
                                    progress=_lazy_bar(prog, "drawing scene cards"))
        _print_warnings(caught)
    except (DataError, OutputError, RunStoreError) as exc:
        _fail(str(exc))
    except OSError as exc:
        if not is_file_system_error(exc):
            raise
        _fail(f"cannot write the report: {os_error_message(exc)} — copy {run_dir} somewhere writable "
              f"and run `vlmmpc report` on the copy")
    console.print(f"{len(df)} results → {run_dir / 'report.md'} and {run_dir / 'report.html'}")


@app.command(epilog="Units: the per-token CSV's image, prompt_text, generated and text columns are shares of a generated token's attention in [0, 1] (image + text = 1; text = prompt_text + generated), tokens in generation order; an overlay maps a phrase's attention over the image tokens (summing to 1, or relative to a generic prompt) onto the camera frame, scaled from its minimum to its maximum. See docs/explain.md.")
def explain(run_dir: Path = typer.Argument(..., help="The --out folder of a `vlmmpc run` (hf backend, vlm.attention: true)."),
            call: Optional[int] = typer.Option(None, "--call", help="Call K: its row (0-based) among the calls made in "
                                               "calls.csv; default every call that has a record."),
            phrase: list[str] = typer.Option([], "--phrase", help="Overlay the attention of this phrase of the answer "
                                             "on the frame (repeatable)."),
            relative: bool = typer.Option(False, "--relative", help="Relative attention: ÷ the generic prompt's "
                                          "(needs vlm.attention_relative: true at run time)."),
            records: list[Path] = typer.Option([], "--records", help="Another folder with attention records."),
            out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default RUN_DIR/attention).")) -> None:
    """Attention to the image (paper Fig. 10): per-token image-attention share (CSV + line plot)
    and, with --phrase, its map over the camera frame. See docs/explain.md."""
    from vlmmpc import explain as X

    try:
        if call is None:
            if phrase:
                _fail("--phrase needs --call K")
            res = X.explain_all(run_dir, out_dir=out, extra=records)
            ok = [r for r in res if "error" not in r]
            for r in ok:
                console.print(f"call {r['call']}: mean image share {r['mean_image_share']:.3f} → {r['fig10']}")
            if not ok:
                _fail(res[0]["error"] if res else "no upper-layer calls")
            console.print(f"{len(ok)} of {len(res)} calls have an attention record")
            return
        r = X.explain_call(run_dir, call, phrase, relative=relative, out_dir=out, extra=records)
    except (FileNotFoundError, IndexError, ValueError, DataError) as exc:
        _fail(str(exc))
    console.print(f"call {call}: mean image share {r['mean_image_share']:.3f}; {r['shares_csv']}; {r['fig10']}")
    for ph, info in r["phrases"].items():
        if "error" in info:
            console.print(f"[yellow]{ph!r}:[/] {info['error']}", highlight=False)
        else:
            console.print(f"{ph!r}: tokens {info['tokens']}, image share {info['image_share']:.3f} → {info['overlay']}",
                          highlight=False)


@app.command(epilog="Units: answers = calls with a valid θ / all answered calls; θ ≠ θ̄ and took effect are shares of those answers; mean |Δθ| in the component's unit (N control steps (sim.dt, 0.1 s by default), v_d m/s, h_d s, R and Q_h weights); max |Δv| m/s, ΔPET s, ΔRMS a m/s² against the mpc baseline on the same scene; a scene is = mpc when max |Δv| ≤ 1e-6 m/s. See docs/explain.md.")
def influence(run_dir: Path = typer.Argument(..., help="The --out folder of a `vlmmpc run`.")) -> None:
    """Did the model change anything? Per upper-layer controller: answers whose θ differs from the
    memory θ̄, answers that took effect, trajectories equal to mpc's (max |Δv|, ΔPET, ΔRMS^a).
    Writes tables/influence.csv and influence_scenes.csv. See docs/explain.md."""
    from vlmmpc.influence import influence_headline, influence_table

    if not (Path(run_dir) / "metrics.csv").is_file():
        _fail(f"{run_dir} has no metrics.csv: pass the --out folder of a `vlmmpc run`")
    lines = influence_headline(run_dir)
    tab = influence_table(run_dir)
    if not len(tab):
        console.print(f"{run_dir}: no upper-layer controller in this run (only real_world / mpc): there is no "
                      f"model whose influence to measure", highlight=False, soft_wrap=True)
        return
    table = Table(title=f"influence of the upper layer — {run_dir}",
                  caption="valid θ / calls: answers with a valid θ (LLM-to-Action answers waypoints, not θ: "
                          "its θ columns are n/a)")
    for col in ("controller", "model", "valid θ / calls", "θ ≠ θ̄", "took effect", "scenes = mpc", "max |Δv|",
                "ΔPET", "ΔRMS a"):
        table.add_column(col)
    for r in tab.itertuples(index=False):
        pct = (lambda x: "n/a" if x != x else f"{100 * x:.0f} %")
        num = (lambda x: "n/a" if x != x else f"{x:.3g}")
        plans = r.kind == "llm_to_action"
        table.add_row(r.controller, r.model, f"n/a ({r.calls} calls)" if plans else f"{r.answers}/{r.calls}",
                      pct(r.share_differs), pct(r.share_took_effect),
                      f"{r.scenes_equal} of {r.scenes}", num(r.max_abs_dv), num(r.mean_d_min_pet), num(r.mean_d_rms_acc))
    Console(width=None if sys.stdout.isatty() else 150).print(table)
    for line in lines:
        if line:
            console.print(line.lstrip("> ").replace("**", ""), highlight=False, soft_wrap=True)


@app.command(epilog="Units: θ spread (mean, std, IQR) in the component's unit (N control steps (sim.dt, 0.1 s by default), v_d m/s, h_d s, R and Q_h weights); out of bounds and no valid θ are shares of calls; closed loop: min PET s, RMS a m/s², min headway s (std over the repeats, per scene, mean over scenes). See docs/explain.md.")
def stability(config: Path = typer.Option(..., "--config", help="Experiment YAML, e.g. configs/stability.yaml."),
              repeats: int = typer.Option(5, "--repeats", min=1, help="K: how many times each prompt is asked."),
              temperature: Optional[float] = typer.Option(None, "--temperature", help="Sampling temperature (> 0; "
                                                          "default the config's if > 0, else 0.7)."),
              seed: Optional[int] = typer.Option(None, "--seed", help="Seed of repeat 0 (repeat r: seed + r; "
                                                 "default vlm.seed)."),
              out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default runs/<name>_stability)."),
              set_: list[str] = typer.Option([], "--set", help="Override a config key: dotted.key=value."),
              force: bool = typer.Option(False, "--force", help="Redo finished results (default: resume).")) -> None:
    """Response stability: the configured run K times with sampling (seeds recorded), per
    controller the spread of each θ component (std, IQR), out-of-bounds answers, influence and
    the effect on the closed-loop metrics; figure of the θ distributions. See docs/explain.md."""
    from vlmmpc.experiment import RunConfig, RunStoreError
    from vlmmpc.stability import run_stability

    try:
        cfg = load_config(config, RunConfig, list(set_))
        out_dir = out or Path("runs") / f"{cfg.name}_stability"
        ensure_writable_dir(out_dir, what="--out")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with _progress() as prog:
                scenes_ = _load_scenes(prog, cfg.scenes)
                task = prog.add_task("repeats", total=None, item="")
                res = run_stability(cfg, out_dir, repeats, temperature=temperature, seed0=seed, scenes=scenes_,
                                    force=force, progress=_bar_updater(prog, task))
        _print_warnings(caught, skip="CAM_FRONT files are missing")
    except (ConfigError, DataError, KeyError, ValueError, InvalidParamsError, RuntimeError, RunStoreError,
            OutputError) as exc:
        _fail(str(exc).strip('"'))
    sp = res["spread"]
    if len(sp):
        table = Table(title=f"θ spread over {repeats} repeats (sample std, all answers) → {out_dir}")
        for col in ("controller", "answers", *FIELDS_CLI, "out of bounds"):
            table.add_column(col)
        for ctl, g in sp.groupby("controller", sort=False):
            g = g.set_index("component")
            table.add_row(str(ctl), str(int(g["answers"].iloc[0])),
                          *[("n/a" if g.loc[f, "std"] != g.loc[f, "std"] else f"{g.loc[f, 'std']:.3g}") for f in FIELDS_CLI],
                          f"{100 * g['share_out_of_bounds'].iloc[0]:.0f} %")
        Console(width=None if sys.stdout.isatty() else 150).print(table)
    if res.get("left_out"):
        console.print(f"left out (no θ answers): {', '.join(res['left_out'])}", highlight=False)
    console.print(f"report: {res['report']}")


FIELDS_CLI = ("N", "Q", "R", "Q_h", "v_d", "h_d")


@app.command()
def prompts(out: Path = typer.Option(..., "--out", help="Folder to copy the shipped templates into."),
            force: bool = typer.Option(False, "--force", help="Overwrite templates already there.")) -> None:
    """Copy the shipped prompt templates (*.j2) into a folder to edit them; then set
    `prompts: <that folder>` in a run config."""
    import shutil

    from vlmmpc.prompting.generator import DEFAULT_TEMPLATE_DIR

    try:
        ensure_writable_dir(out, what="--out")
        names = sorted(p.name for p in DEFAULT_TEMPLATE_DIR.glob("*.j2"))
        there = [n for n in names if (out / n).exists()]
        if there and not force:
            _fail(f"{out} already holds {', '.join(there)} — pass --force to overwrite them, or another --out")
        for n in names:
            shutil.copyfile(DEFAULT_TEMPLATE_DIR / n, out / n)
    except OutputError as exc:
        _fail(str(exc))
    console.print(f"copied {len(names)} templates to {out}; use them with `prompts: {out.resolve()}` in a run "
                  f"config (or --set prompts={out})")


@app.command("build-memory", epilog="Units: v_d m/s, h_d s, N control steps (sim.dt, 0.1 s by default); R, Q_h weights. " + metrics_help())
def build_memory_cmd(
        config: Path = typer.Option(Path("package:configs/build_memory.yaml"), "--config",
                                    help="Calibration YAML (default: the one shipped with the package, "
                                         "the same as configs/build_memory.yaml)."),
        out: Optional[Path] = typer.Option(None, "--out", help="Memory YAML to write (default <out_dir>/memory.yaml)."),
        out_dir: Optional[Path] = typer.Option(None, "--out-dir", help="Folder for calibration.csv, figures (default runs/<name>)."),
        dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="Dataset root (overrides scenes.dataroot)."),
        force: bool = typer.Option(False, "--force", help="Refit scenes that already have a result."),
        set_: list[str] = typer.Option([], "--set", help="Override a config key: dotted.key=value.")) -> None:
    """Calibrate the reference memory: fit θ per scene, test factors, merge cells, write memory YAML."""
    from vlmmpc.calibrate import BuildMemoryConfig, build_memory

    overrides = list(set_)
    if dataroot is not None:
        overrides.append(f"scenes.dataroot={dataroot.expanduser().resolve()}")
        overrides.append(f"scenes.source={_source_of(dataroot)}")  # as `vlmmpc run --dataroot`
    try:
        cfg = load_config(config, BuildMemoryConfig, overrides)
        folder = out_dir or cfg.out_dir or Path("runs") / cfg.name
        ensure_writable_dir(folder, what="--out-dir")
        with warnings.catch_warnings(record=True) as caught, stop_on_signals():
            warnings.simplefilter("always")
            with _progress() as prog:
                scenes_ = _load_scenes(prog, cfg.scenes)
                task2 = prog.add_task(f"fitting θ ({cfg.calibration.budget} evals/scene)", total=len(scenes_), item="")
                res = build_memory(cfg, folder, memory_path=out, force=force, scenes=scenes_,
                                   progress=lambda i, n, nm: prog.update(task2, completed=i, item=nm))
        _print_warnings(caught, skip="CAM_FRONT files are missing")
    except KeyboardInterrupt as exc:
        _interrupted(exc, "the scenes already fitted are kept; re-run the same command to resume")
    except (ConfigError, DataError, InvalidParamsError, RuntimeError, OutputError) as exc:
        _fail(str(exc))
    mem = res["memory"]
    table = Table(title=f"memory {mem.name!r} → {res['memory_path']}")
    for col in ("cell (R N I)", "N", "R", "Q_h", "v_d", "h_d", "scenes in cell"):
        table.add_column(col)
    for cell in sorted(mem.cells):
        th = mem.cells[cell]
        table.add_row(" ".join(str(int(c)) for c in cell), str(th.N), f"{th.R:.2f}", f"{th.Q_h:.2f}",
                      f"{th.v_d:.2f}", f"{th.h_d:.2f}", str(mem.extra.get(cell, {}).get("n_scenes", "")))
    Console(width=None if sys.stdout.isatty() else 150).print(table)
    for d in res["dropped"]:
        console.print(f"[yellow]dropped[/] {d}", highlight=False, soft_wrap=True)
    missing = mem.meta.get("empty_cell_missing", {})
    for e in mem.meta.get("empty_cells", []):
        params = missing.get(e) or []
        why = (f"no usable scene for {', '.join(params)} in its merged pool" if params else "no usable scene")
        console.print(f"[yellow]empty cell[/] {e} ({why}; not in the memory)", highlight=False, soft_wrap=True)
    borrowed = [" ".join(str(int(c)) for c in cell) for cell in sorted(mem.cells)
                if not mem.extra.get(cell, {}).get("n_scenes")]
    if borrowed:
        console.print(f"[yellow]note:[/] {len(borrowed)} cell(s) without a scene of their own ({', '.join(borrowed)}) "
                      f"hold the mean of the cells they merge with over non-significant or untested factors "
                      f"(pooled_over in the memory file)", highlight=False, soft_wrap=True)
    untested = mem.meta.get("untested") or {}
    if untested:
        console.print("[yellow]note:[/] factors without a test (fewer than 2 kept scenes on a side), merged as if "
                      "they had no effect — a default, not evidence: "
                      + "; ".join(f"{p}: {', '.join(fs)}" for p, fs in untested.items()), highlight=False, soft_wrap=True)
    for p, why in (mem.meta.get("identified_by_no_scene") or {}).items():
        # its values above are whatever the optimiser left on a flat loss, not a fit: a run with
        # this memory drives with them (a v_d nobody fitted crawls along every free road)
        console.print(f"[yellow]warning:[/] {p} is identified by no kept scene — its values in the table are not "
                      f"fitted ({why}); add scenes that exercise it, or set it in the memory file by hand",
                      highlight=False, soft_wrap=True)
    if res["authors"] is not None:
        Console(width=None if sys.stdout.isatty() else 150).print(res["authors"].to_string(index=False))
    console.print(f"calibration: {folder / 'calibration.csv'}; figures: {folder / 'figures'}")


@app.command()
def doctor(as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
           deep: bool = typer.Option(False, "--deep", help="Also import torch to ask CUDA (slower).")) -> None:
    """Which optional parts work on this machine (CLIP weights, the embedded model, image input,
    Ray, GPU, Chromium), and how to enable each. Downloads nothing."""
    from vlmmpc.doctor import run_checks, summary_line

    checks = run_checks(deep=deep)
    if as_json:
        sys.stdout.write(json.dumps([c.as_dict() for c in checks], indent=1) + "\n")
        return
    table = Table(title=summary_line())
    for col in ("part", "works", "found", "to enable", "used by"):
        table.add_column(col, overflow="fold")
    for c in checks:
        table.add_row(c.part, "[green]yes[/]" if c.ok else "[yellow]no[/]", c.detail, c.howto, c.needed_for)
    Console(width=None if sys.stdout.isatty() else 160).print(table)


def _source_of(root: Path) -> str:
    """What a ``--dataroot`` holds: the authors' CSV scenes, a set written by ``vlmmpc synth``
    (its ground-truth file beside the tables), else a nuScenes copy — which must never be read as
    a synthetic set (whose error would suggest generating one into the user's nuScenes folder)."""
    from vlmmpc.data.synthetic import GROUND_TRUTH_FILE

    if _looks_like_authors(root):
        return "authors"
    return "synthetic" if (Path(root) / GROUND_TRUTH_FILE).is_file() else "nuscenes"


def _looks_like_authors(root: Path) -> bool:
    from vlmmpc.data.authors_csv import CSV_NAME

    root = Path(root)
    return (root / CSV_NAME).is_file() or (root.is_dir() and any((p / CSV_NAME).is_file() for p in root.iterdir()))


if __name__ == "__main__":  # pragma: no cover
    app()

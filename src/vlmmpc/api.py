"""The public API, also reachable as ``import vlmmpc as vm`` (lazily: see ``vlmmpc/__init__``).

Units are SI throughout: time s, positions and gaps m (along the ego path), speed m/s,
acceleration and MPC input m/s². θ = :class:`~vlmmpc.types.DrivingParams` (N steps of
Δt = 0.1 s, Q, R, Q_h weights, v_d m/s, h_d s; Q = 1 by default as in the paper).

>>> import vlmmpc as vm
>>> scenes = vm.load_scenes(names=["scene-0061"])             # the synthetic set by default
>>> res = vm.simulate(scenes[0], theta=vm.DrivingParams(N=10, R=1.5, Q_h=2.0, v_d=6.0, h_d=2.0))
>>> res.trajectory[["t", "v", "a", "gap"]]                    # s, m/s, m/s², m
>>> run = vm.run("configs/mpc.yaml", "runs/first", overrides=["scenes.names=[scene-0061]"])
>>> vm.load_run("runs/first").metrics[["scene_name", "controller", "min_pet", "rms_acc"]]
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, Sequence

from vlmmpc.types import DrivingParams, Scene
from vlmmpc.units import METRIC_UNITS, TRAJECTORY_UNITS

if TYPE_CHECKING:
    import pandas as pd

    from vlmmpc.control.mpc import MPCConfig
    from vlmmpc.memory import ReferenceMemory
    from vlmmpc.sim import SimConfig, SimResult

__all__ = ["Run", "load_run", "load_scenes", "run", "simulate", "METRIC_UNITS", "TRAJECTORY_UNITS"]

PathLike = str | Path


def load_scenes(config: "PathLike | Mapping[str, Any] | Any | None" = None, *, dataroot: PathLike | None = None,
                source: str | None = None, names: Sequence[str] | None = None, version: str | None = None,
                overrides: Sequence[str] = ()) -> list[Scene]:
    """Load scenes as ``vlmmpc scenes`` / ``vlmmpc run`` would.

    ``config``: a YAML file with a ``scenes:`` section (any run config), a
    :class:`~vlmmpc.config.ScenesConfig`, a dict of its keys, or None (the defaults: the
    synthetic set, generated on first use into the cache). ``dataroot``, ``source``
    (synthetic | nuscenes | authors), ``names`` (scene names to keep) and ``version``
    override it, as do ``overrides`` (``"dotted.key=value"`` strings, like ``--set``, keys of
    the scenes section without the ``scenes.`` prefix). Returns a list of frozen
    :class:`~vlmmpc.types.Scene` (times s, positions m, speeds m/s)."""
    from pydantic import ValidationError

    from vlmmpc.config import ConfigError, ScenesConfig, _format_errors, apply_overrides, load_scenes_config
    from vlmmpc.data.sources import load_configured_scenes

    if isinstance(config, ScenesConfig):
        data = config.model_dump()
    elif isinstance(config, Mapping):
        data = dict(config.get("scenes", config))
    elif config is not None:
        data = load_scenes_config(Path(config)).model_dump()
    else:
        data = {}
    if dataroot is not None:
        data["dataroot"] = str(dataroot)
        if source is None and config is None:
            data["source"] = "authors" if _looks_like_authors(Path(dataroot)) else "nuscenes"
    if source is not None:
        data["source"] = source
    if version is not None:
        data["version"] = version
    if names is not None:
        data["names"] = [names] if isinstance(names, str) else list(names)  # one name, not its letters
    data = apply_overrides(data, [s.removeprefix("scenes.") for s in overrides])
    try:
        cfg = ScenesConfig.model_validate(data)
    except ValidationError as exc:  # the documented ConfigError, with the key paths as `scenes.…`
        raise ConfigError(_format_errors(exc, "vlmmpc.load_scenes", "scenes")) from None
    return list(load_configured_scenes(cfg))


def _looks_like_authors(root: Path) -> bool:
    from vlmmpc.data.authors_csv import CSV_NAME

    return (root / CSV_NAME).is_file() or (root.is_dir() and any((p / CSV_NAME).is_file() for p in root.iterdir()))


def _theta(theta, scene: Scene, memory: "ReferenceMemory | PathLike | None") -> DrivingParams:
    if isinstance(theta, DrivingParams):
        return theta
    if theta is None:
        from vlmmpc.memory import ReferenceMemory

        mem = memory if isinstance(memory, ReferenceMemory) else ReferenceMemory.load(memory)
        return mem.lookup(scene.tags)
    if isinstance(theta, Mapping):
        return DrivingParams(**theta)
    import numpy as np

    if isinstance(theta, (str, bytes)) or not isinstance(theta, (Sequence, np.ndarray)):
        raise TypeError(f"theta: a {type(theta).__name__} ({theta!r:.60}) is not a θ — give a vlmmpc.DrivingParams, "
                        f"a dict of its fields (N, Q, R, Q_h, v_d, h_d) or the list [N, Q, R, Q_h, v_d, h_d]")
    return DrivingParams.from_list(theta)


def simulate(scene: Scene, theta: "DrivingParams | Mapping[str, float] | Sequence[float] | None" = None,
             policy=None, *, mpc: "MPCConfig | Mapping[str, Any] | None" = None,
             sim: "SimConfig | Mapping[str, Any] | None" = None,
             memory: "ReferenceMemory | PathLike | None" = None) -> "SimResult":
    """Drive ``scene`` in closed loop with the MPC (10 Hz) from the logged initial state.

    ``theta``: the θ in force from t = 0 (a :class:`DrivingParams`, a dict of its fields — Q
    may be left out, it is 1 —, or the list [N, Q, R, Q_h, v_d, h_d]); None: the memory θ̄ of
    the scene's (rain, night, intersection) cell from ``memory`` (a
    :class:`~vlmmpc.memory.ReferenceMemory` or its YAML; default the paper's TABLE 2).
    ``policy``: an upper layer (:class:`~vlmmpc.sim.UpperLayerPolicy`) whose answers replace θ
    during the run; None keeps θ fixed (the ``mpc`` baseline). ``mpc``: an
    :class:`~vlmmpc.control.mpc.MPCConfig` or a dict of the config's ``mpc:`` keys (e.g.
    ``{"backend": "daqp"}``, the fastest; default ipopt, the reference) — its ``front_offset``
    is the scene's ego geometry (an ``MPCConfig`` left at the default takes the scene's, another
    value raises ``ValueError``); ``sim``: a
    :class:`~vlmmpc.sim.SimConfig` or a dict of its keys (dt 0.1 s, upper_dt 5 s...).

    Returns a :class:`~vlmmpc.sim.SimResult`: ``trajectory`` (one row per 0.1 s step: t s,
    s/front_s m, v m/s, a m/s², u m/s², θ, gap m, obstacle...), ``contacts``, ``overruns``,
    ``calls``. A thin wrapper of :func:`vlmmpc.sim.simulate`, whose θ argument is
    ``memory_theta``."""
    from vlmmpc.control.mpc import MPCConfig
    from vlmmpc.sim import SimConfig
    from vlmmpc.sim import simulate as _simulate

    from vlmmpc.experiment import MPCSection, SimSection

    if not isinstance(scene, Scene):
        raise TypeError(f"simulate: scene must be a vlmmpc.Scene (from vlmmpc.load_scenes(...)), got a "
                        f"{type(scene).__name__} ({scene!r:.60})"
                        + (" — load it first: vlmmpc.load_scenes(names=[...])[0]" if isinstance(scene, str) else ""))
    if policy is not None and not (callable(policy) and hasattr(policy, "update_interval")):
        raise TypeError(f"simulate: policy must be an upper layer (vlmmpc.sim.UpperLayerPolicy: a callable with "
                        f"`update_interval` and `name`, e.g. vlmmpc.policies.VLMMPCPolicy), got a "
                        f"{type(policy).__name__} ({policy!r:.60})"
                        + (" — a controller name is for `vlmmpc run` configs (controllers: [{name: ...}])"
                           if isinstance(policy, str) else ""))
    sim_cfg = sim if isinstance(sim, SimConfig) else SimConfig(**_checked(sim, SimSection, SimConfig, "sim"))
    if isinstance(mpc, MPCConfig):
        mpc_cfg = mpc
        default = MPCConfig.__dataclass_fields__["front_offset"].default
        if mpc.front_offset == default:  # left at its default: the scene's ego geometry sets it
            mpc_cfg = dataclasses.replace(mpc, front_offset=scene.ego.rear_axle_to_front)
    else:
        kw = {"dt": sim_cfg.dt, "front_offset": scene.ego.rear_axle_to_front,
              **_checked(mpc, MPCSection, MPCConfig, "mpc")}
        mpc_cfg = MPCConfig(**kw)
    return _simulate(scene, _theta(theta, scene, memory), policy, mpc=mpc_cfg, cfg=sim_cfg)


def _checked(d, section, dataclass_type, what: str) -> dict:
    """The keys of a ``mpc=``/``sim=`` dict, validated as the config's section validates them
    (types, ranges, choices), so a bad value is a :class:`~vlmmpc.config.ConfigError` naming the
    key and not a traceback deep in the simulator; keys of the simulator's dataclass that the
    section lacks (``dt``, ``front_offset``, ``corridor_half_width``...) pass as given."""
    import dataclasses

    from pydantic import ValidationError

    from vlmmpc.config import ConfigError, _format_errors

    if d is None:
        return {}
    if not isinstance(d, Mapping):
        raise ConfigError(f"{what}: expected a dict of its keys (or a {dataclass_type.__name__}), got {type(d).__name__}")
    allowed = {f.name for f in dataclasses.fields(dataclass_type)}
    unknown = sorted(str(k) for k in d if k not in allowed)
    if unknown:
        raise ConfigError(f"{what}: unknown key(s) {', '.join(unknown)} — its keys are {', '.join(sorted(allowed))}")
    given = {k: v for k, v in d.items() if k in section.model_fields}
    try:
        sec = section.model_validate(given)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc, f"{what}= of vlmmpc.simulate", what)) from None
    out = dict(d)
    out.update({k: getattr(sec, k) for k in given})
    if "idm" in given:
        from vlmmpc.sim.agents import IDMParams

        out["idm"] = IDMParams(**sec.idm.model_dump())
    return out


def run(config: "PathLike | Any", out: PathLike, *, overrides: Sequence[str] = (), force: bool = False,
        scenes: Sequence[Scene] | None = None, progress: Callable[[int, int, str], None] | None = None) -> "Run":
    """``vlmmpc run``: every configured controller on every configured scene, all outputs
    written under ``out`` (resumable; ``force`` redoes finished results). ``config``: a YAML
    path (e.g. ``configs/mpc.yaml``) or a :class:`~vlmmpc.experiment.RunConfig`;
    ``overrides``: ``"dotted.key=value"`` strings as ``--set``; ``scenes``: scenes already
    loaded (default: the config's). Returns the run read back (:func:`load_run`)."""
    from vlmmpc.config import load_config
    from vlmmpc.experiment import RunConfig, run_experiment

    if isinstance(config, RunConfig):
        cfg = config
        if overrides:
            from vlmmpc.config import apply_overrides

            cfg = RunConfig.model_validate(apply_overrides(json.loads(cfg.model_dump_json()), list(overrides)))
    else:
        cfg = load_config(Path(config), RunConfig, list(overrides))
    run_experiment(cfg, Path(out), scenes=list(scenes) if scenes is not None else None, force=force,
                   progress=progress)
    return load_run(out)


_BOOL = ("rain", "night", "intersection", "parking_lot", "comfortable", "collision", "stop_line_overrun",
         "crossing_overrun")
_INT = ("contacts_not_at_fault", "stop_line_overruns", "crossing_overruns", "n_calls", "calls_skipped_busy",
        "calls_valid_first", "calls_clamped", "calls_valid", "calls_fallback", "calls_transport_error",
        "solver_failures", "n_steps")
_STR = ("scene_token", "scene_name", "controller", "location", "collision_object", "collision_class",
        "contact_not_at_fault_object", "contact_not_at_fault_class")
_CALL_BOOL = ("valid_first", "valid", "image_sent", "transport_error", "cached")


def _as_bool(col: "pd.Series") -> "pd.Series":
    import pandas as pd

    if col.dtype == bool:
        return col
    low = col.astype(str).str.strip().str.lower()
    return low.isin(["true", "1", "1.0", "yes"]).where(col.notna(), False).astype(bool) if not \
        pd.api.types.is_numeric_dtype(col) else (col.fillna(0) != 0)


def typed_metrics(df: "pd.DataFrame") -> "pd.DataFrame":
    """metrics.csv with its dtypes: tags and flags bool, counts Int64 (nullable), names string,
    everything else float64 (units: :data:`METRIC_UNITS`)."""
    import pandas as pd

    df = df.copy()
    for c in df.columns:
        if c in _BOOL:
            df[c] = _as_bool(df[c])
        elif c in _INT:
            df[c] = pd.to_numeric(df[c], errors="coerce").round().astype("Int64")
        elif c in _STR:
            df[c] = df[c].fillna("").astype("string")
        else:
            df[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
    return df


def typed_calls(calls: "pd.DataFrame") -> "pd.DataFrame":
    """calls.csv with its dtypes: times and latencies float64 (s), flags boolean (nullable),
    ``theta`` parsed to a list [N, Q, R, Q_h, v_d, h_d] (None when no valid θ)."""
    import pandas as pd

    calls = calls.copy()
    for c in ("t_call", "t", "latency", "t_effective"):
        if c in calls:
            calls[c] = pd.to_numeric(calls[c], errors="coerce").astype("float64")
    for c in _CALL_BOOL:
        if c in calls:
            calls[c] = calls[c].map(lambda x: None if pd.isna(x) else str(x).strip().lower() in ("true", "1", "1.0")
                                    ).astype("boolean")
    if "theta" in calls:
        calls["theta"] = calls["theta"].map(lambda x: json.loads(x) if isinstance(x, str) and x.strip() else None)
    for c in ("scene_name", "controller", "model", "backend", "raw_text"):
        if c in calls:
            calls[c] = calls[c].astype("string")
    return calls


@dataclass
class Run:
    """A run directory read back. ``metrics``: metrics.csv, one row per scene × controller
    (:func:`typed_metrics`; units :data:`METRIC_UNITS`); ``calls``: calls.csv, one row per
    upper-layer call (:func:`typed_calls`; empty without an upper layer); ``manifest``: the
    manifest (config, versions, scenes); ``tables``: the CSV tables by stem
    (``table4_min_pet``...). Trajectories are read on demand (:meth:`trajectory`,
    :meth:`trajectories`)."""

    path: Path
    manifest: dict
    metrics: "pd.DataFrame"
    calls: "pd.DataFrame"
    tables: dict[str, "pd.DataFrame"] = field(default_factory=dict)

    @property
    def controllers(self) -> list[str]:
        return list(self.manifest.get("controllers") or self.metrics["controller"].unique())

    @property
    def status(self) -> str:
        """The manifest's status: ``complete``, or ``interrupted`` / ``running`` / ``reporting``
        (metrics.csv then holds the scenes finished before it stopped)."""
        return str(self.manifest.get("status") or "unknown")

    def __repr__(self) -> str:  # the manifest and the frames would flood a notebook
        return (f"Run({str(self.path)!r}, status={self.status!r}, scenes={len(self.scenes)}, "
                f"controllers={self.controllers}, metrics={len(self.metrics)} rows, calls={len(self.calls)} rows, "
                f"tables={sorted(self.tables)})")

    @property
    def scenes(self) -> list[str]:
        return [s["name"] for s in self.manifest.get("scenes") or []] or list(self.metrics["scene_name"].unique())

    def trajectory(self, scene: str, controller: str) -> "pd.DataFrame":
        """The control-rate trajectory of one scene × controller (units :data:`TRAJECTORY_UNITS`)."""
        from vlmmpc.cards import _stem

        p = self.path / "trajectories" / f"{_stem(scene, controller)}.parquet"
        if not p.is_file():
            raise KeyError(f"{self.path} has no trajectory of {scene} × {controller}")
        from vlmmpc.runstore import read_trajectory

        return read_trajectory(p, out=self.path)

    def trajectories(self, controller: str | None = None, scenes: Iterable[str] | None = None) -> "pd.DataFrame":
        """The trajectories of ``controller`` (all when None) over ``scenes`` (all when None),
        concatenated (columns ``scene_name`` and ``controller`` say which); KeyError for a
        controller or scene the run does not have, like :meth:`trajectory`."""
        import pandas as pd

        if controller is not None and controller not in self.controllers:
            raise KeyError(f"{self.path} has no controller {controller!r} (it has {', '.join(self.controllers)})")
        ctls = [controller] if controller is not None else self.controllers
        names = [scenes] if isinstance(scenes, str) else list(scenes) if scenes is not None else self.scenes
        unknown = [s for s in names if s not in self.scenes]
        if unknown:
            raise KeyError(f"{self.path} has no scene(s) {', '.join(unknown)}")
        parts = []
        for s in names:
            for c in ctls:
                try:
                    parts.append(self.trajectory(s, c))
                except KeyError:
                    continue
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def load_run(path: PathLike) -> Run:
    """Read a ``vlmmpc run`` output directory (metrics.csv, calls.csv, manifest.json, tables/)
    into typed pandas frames (:class:`Run`)."""
    import pandas as pd

    from vlmmpc.data.errors import DataError

    path = Path(path)
    man_path, met_path = path / "manifest.json", path / "metrics.csv"
    if not man_path.is_file() or not met_path.is_file():
        raise DataError(f"{path} is not a finished run directory (no manifest.json or metrics.csv); "
                        f"run `vlmmpc run --config ... --out {path}` first")
    manifest = json.loads(man_path.read_text())
    status = manifest.get("status") if isinstance(manifest, dict) else None
    if status != "complete":
        import warnings

        warnings.warn(f"{path}: the run is not complete (status {status!r}): metrics.csv holds only the scenes "
                      f"finished before it stopped — run the same `vlmmpc run` command again to finish it",
                      stacklevel=2)
    metrics = typed_metrics(pd.read_csv(met_path))
    calls_path = path / "calls.csv"
    calls = typed_calls(pd.read_csv(calls_path)) if calls_path.is_file() else pd.DataFrame()
    tables = {p.stem: pd.read_csv(p, index_col=0) for p in sorted((path / "tables").glob("*.csv"))}
    return Run(path=path, manifest=manifest, metrics=metrics, calls=calls, tables=tables)

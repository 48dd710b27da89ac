"""Pydantic models of the YAML configs, and loading with ``--set dotted.key=value`` overrides.

Unknown keys are errors; every validation error is reported as one message listing each bad
key by its dotted path, e.g. ``scenes.build.corridor_half_width: Input should be a valid
number (got 'wide')``.

Paths: every relative path in a config file (each key the schema types as a path, e.g.
``memory``, ``prompts``, ``scenes.dataroot``, or marks with ``json_schema_extra={"path_except":
[keywords]}``, e.g. ``vlm.cache``) resolves from the folder of the file that sets it
— a ``base:`` file's paths from the base file's folder — so a config reads the same files
whatever the current directory. ``~`` expands; ``package:NAME`` names a file shipped inside
the package and stays as it is. Paths given with ``--set`` are relative to the current
directory, as on any command line. Transition: a relative path that does not exist from the
config's folder but does from the current directory (configs written before this rule) is
used, with a warning naming the path to write instead.
"""

from __future__ import annotations

import logging
import os
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from vlmmpc import resources
from vlmmpc.data.scene_build import SceneBuildParams
from vlmmpc.resources import PACKAGE_PREFIX  # ``package:NAME``: a file shipped in the package
from vlmmpc.types import EgoGeometry


log = logging.getLogger(__name__)


class ConfigError(ValueError):
    """A config file that cannot be read or validated."""


class _Model(BaseModel):
    # no ±inf or NaN in any number of a config: `mpc.tau=inf` ran to exit 0 with an engine that
    # never responds, `mpc.d_min=nan` was ignored by one backend and failed another's every step
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SceneBuildConfig(_Model):
    """Mirrors :class:`vlmmpc.data.scene_build.SceneBuildParams` (m, m/s, s)."""

    corridor_half_width: float = Field(1.5, gt=0)
    stop_speed: float = Field(0.5, gt=0)
    queue_distance: float = Field(25.0, ge=0)
    overshoot: float = Field(1.5, ge=0)
    track_speed_window: float = Field(1.6, gt=0)
    ego_speed_window: float = Field(2.5, gt=0)

    def params(self) -> SceneBuildParams:
        return SceneBuildParams(**self.model_dump())


class EgoConfig(_Model):
    """Ego box, m: length, and the rear axle (pose origin) to front bumper distance."""

    length: float = Field(4.8, gt=0)
    rear_axle_to_front: float = Field(3.8, gt=0)
    width: float = Field(1.9, gt=0)

    @model_validator(mode="after")
    def _front_within_length(self) -> "EgoConfig":
        if self.rear_axle_to_front > self.length:  # the rear axle would lie behind the rear bumper
            raise ValueError(f"ego.rear_axle_to_front ({self.rear_axle_to_front:g} m) must be at most "
                             f"ego.length ({self.length:g} m): it is the rear axle to front bumper distance")
        return self

    def geometry(self) -> EgoGeometry:
        return EgoGeometry(**self.model_dump())


class SyntheticConfig(_Model):
    """How the synthetic set is generated when it is absent. ``mix``: the cell and scenario mix
    of the scenes beyond the default 16 (the keys of ``vlmmpc synth --mix``: ``cells``,
    ``scenarios``, ``parking_lot``, ``curved``; see docs/data.md); checked when the config loads."""

    n_scenes: int = Field(16, ge=1)
    seed: int = 0
    noise: float = Field(1.0, ge=0)
    duration: float = Field(20.0, ge=5.0, le=60.0)
    images: bool = True
    mix: dict[str, Any] | None = None

    @field_validator("mix")
    @classmethod
    def _valid_mix(cls, v):
        if v is not None:
            from vlmmpc.data.scenarios import SynthMix

            SynthMix.from_dict(dict(v))  # ValueError names the bad key or weight
        return v

    def the_mix(self):
        """The :class:`~vlmmpc.data.scenarios.SynthMix` (None: the default mix)."""
        if self.mix is None:
            return None
        from vlmmpc.data.scenarios import SynthMix

        return SynthMix.from_dict(dict(self.mix))


class ScenesConfig(_Model):
    """Which scenes to load.

    ``source``: ``synthetic`` (generated into ``dataroot`` on first use, default
    ``data/synthetic``), ``nuscenes`` (a real copy at ``dataroot``), or ``authors`` (the
    authors' scene folders under ``dataroot``). ``names``: scene names to keep (all if empty).
    ``tags_table`` (authors only): the CSV of per-scene tags (columns token, rain, night,
    intersection, parking_lot, location, description; see data/README.md); default: a
    ``scenes.csv`` beside the scene folders. A scene without a row is loaded untagged and
    reported.
    """

    source: Literal["synthetic", "nuscenes", "authors"] = "synthetic"
    dataroot: Path | None = None
    version: str = "v1.0-mini"
    names: list[str] = Field(default_factory=list)
    tags_table: Path | None = None
    use_can_bus: bool = True
    cache_dir: Path | None = None
    use_cache: bool = True
    strict: bool = False
    synthetic: SyntheticConfig = SyntheticConfig()
    build: SceneBuildConfig = SceneBuildConfig()
    ego: EgoConfig = EgoConfig()

    @model_validator(mode="after")
    def _corridor_holds_the_ego(self) -> "ScenesConfig":
        if self.build.corridor_half_width < self.ego.width / 2:  # a car overlapping the ego's body
            # just outside the corridor would not be followed (and the contact counted)
            raise ValueError(f"scenes.build.corridor_half_width ({self.build.corridor_half_width:g} m) must be at "
                             f"least half of scenes.ego.width ({self.ego.width:g} m): the corridor is the lane "
                             f"the ego's body sweeps")
        return self

    def resolved_dataroot(self) -> Path:
        """``dataroot``, or for the synthetic source left unset: :meth:`default_synthetic_root`."""
        if self.dataroot is not None:
            return Path(self.dataroot)
        if self.source == "synthetic":
            return self.default_synthetic_root()
        raise ConfigError(f"scenes.dataroot: required for source {self.source!r} "
                          f"(the folder holding your nuScenes copy or the authors' scenes)")

    def default_synthetic_root(self) -> Path:
        """Where the synthetic set is generated on first use when ``dataroot`` is unset: a folder
        of the cache ($VLMMPC_CACHE or ~/.cache/vlmmpc) named by the generation settings, so
        another ``synthetic:`` section gets its own set and no folder is ever guessed."""
        from vlmmpc.data.cache import default_cache_dir

        syn = self.synthetic
        name = (f"{self.version}-n{syn.n_scenes}-seed{syn.seed}-noise{syn.noise:g}-{syn.duration:g}s"
                f"{'' if syn.images else '-noimages'}")
        if syn.mix is not None:  # another mix is another set
            import hashlib
            import json

            name += "-mix" + hashlib.sha1(json.dumps(syn.mix, sort_keys=True).encode()).hexdigest()[:8]
        return default_cache_dir().parent / "synthetic" / name


class ScenesFileConfig(_Model):
    """A config with only the scenes section (``configs/scenes.yaml``)."""

    scenes: ScenesConfig = ScenesConfig()


def _format_errors(exc: ValidationError, source: str, section: str = "", overrides: list[str] | None = None) -> str:
    """One line per error, ``key.path: message``; ``section``: the section the validated keys
    belong to (``scenes``, ``mpc``...), written before each key path. A key that an ``--set``
    override wrote says so (the file did not hold it)."""
    set_keys = [o.split("=", 1)[0].strip() for o in overrides or []]
    lines = [f"invalid config {source}" + (" with the --set overrides" if set_keys else "") + ":"]
    for err in exc.errors():
        loc = ".".join([section] * bool(section) + [str(p) for p in err["loc"]]) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling and level)"
        elif err["type"] == "value_error":  # our own checks: their message is the whole story
            msg = msg.removeprefix("Value error, ")
        got = err.get("input")
        detail = f" (got {got!r})" if err["type"] != "extra_forbidden" and not isinstance(got, dict) else ""
        by_set = any(loc == k or loc.startswith(k + ".") or loc.startswith(k + "[") for k in set_keys)
        lines.append(f"  {loc}: {msg}{detail}" + (" — from --set" if by_set else ""))
    return "\n".join(lines)


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"a.b.c=value"`` → (["a","b","c"], YAML-parsed value)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected dotted.key=value")
    key, raw = item.split("=", 1)
    parts = [p.strip() for p in key.strip().split(".")]
    if not any(parts):
        raise ConfigError(f"--set {item!r}: empty key")
    if not all(parts):  # "mpc..tau" or "mpc.": a typo, not a key to guess
        raise ConfigError(f"--set {item!r}: empty part in the key {key.strip()!r} (write it like mpc.tau=0.7)")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {item!r}: value is not valid YAML ({exc})") from exc
    return parts, value


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    for item in overrides:
        parts, value = parse_override(item)
        node = data
        for p in parts[:-1]:
            nxt = node.get(p)
            if nxt is None:
                nxt = node[p] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {p} is not a section")
            node = nxt
        node[parts[-1]] = value
    return data


def read_yaml(path: Path) -> dict:
    path = resources.resolve(path)  # package:configs/mpc.yaml: a shipped example
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist — pass an existing YAML; examples ship with "
                          f"the package (e.g. --config package:configs/mpc.yaml, in {resources.path('configs')})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from exc
    if data is None:  # an empty file (a failed save) ran every default silently
        raise ConfigError(f"config file {path} is empty (or only comments) — write its keys, or start from "
                          f"a shipped example (e.g. package:configs/mpc.yaml, in {resources.path('configs')})")
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: the top level must be a mapping of keys")
    return data


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``: mappings merge key by key, anything else (lists included)
    is replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _path_kind(annotation) -> tuple[bool, type[BaseModel] | None, type[BaseModel] | None]:
    """(is a path, the model of a section, the model of list items) of a field's annotation."""
    args = typing.get_args(annotation) if typing.get_origin(annotation) in (typing.Union, types.UnionType) \
        else (annotation,)
    is_path, section, item = False, None, None
    for a in args:
        if a is Path:
            is_path = True
        elif isinstance(a, type) and issubclass(a, BaseModel):
            section = a
        elif typing.get_origin(a) is list:
            inner = typing.get_args(a)
            if inner and isinstance(inner[0], type) and issubclass(inner[0], BaseModel):
                item = inner[0]
    return is_path, section, item


def _resolve_one(value: str, folder: Path, key: str, source: Path) -> str:
    if value.startswith(PACKAGE_PREFIX) or not value.strip():
        return value
    p = Path(os.path.expanduser(value))
    if p.is_absolute():
        return str(p)
    mine = Path(os.path.normpath(folder / p))
    if not mine.exists() and p.exists() and Path.cwd().resolve() != folder.resolve():
        rel = os.path.relpath(p.resolve(), folder)
        log.warning("%s: %s: %s is resolved from the current directory (%s); paths in a config are "
                    "relative to its folder — write %s: %s", source, key, value, p.resolve(), key, rel)
        return str(p.resolve())
    return str(mine)


def resolve_config_paths(data: dict, model: type[BaseModel], folder: Path, *, source: Path | None = None,
                         _top: type[BaseModel] | None = None, _prefix: str = "") -> dict:
    """``data`` (one config file's keys) with each relative path that ``model`` types as a path
    made absolute from ``folder`` (see the module docstring). Unknown keys and values of the
    wrong type are left for validation to report."""
    top = _top or model
    out = dict(data)
    for key, value in data.items():
        field = model.model_fields.get(key) if isinstance(key, str) else None
        if field is None:
            continue
        dotted = f"{_prefix}{key}"
        is_path, section, item = _path_kind(field.annotation)
        extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
        if isinstance(value, str) and "path_except" in extra:  # a str that is a path unless a keyword
            is_path = value not in extra["path_except"]
        if is_path and isinstance(value, str):
            out[key] = _resolve_one(value, folder, dotted, source or folder)
        elif section is not None and isinstance(value, dict):
            out[key] = resolve_config_paths(value, section, folder, source=source, _top=top, _prefix=f"{dotted}.")
        elif item is not None and isinstance(value, list):
            out[key] = [resolve_config_paths(v, item, folder, source=source, _top=top, _prefix=f"{dotted}[{i}].")
                        if isinstance(v, dict) else v for i, v in enumerate(value)]
        elif isinstance(value, dict) and key in top.model_fields:
            # a per-controller override merged over the run's section (controllers[i].vlm)
            _, over, _ = _path_kind(top.model_fields[key].annotation)
            if over is not None and over is not model:
                out[key] = resolve_config_paths(value, over, folder, source=source, _top=top,
                                                _prefix=f"{dotted}.")
    return out


def read_config_yaml(path: Path, _seen: tuple[Path, ...] = (), *, model: type[BaseModel] | None = None) -> dict:
    """A config file with its ``base:`` chain resolved: ``base: vlm_mpc.yaml`` (relative to
    the file) is read first and this file's keys are merged over it (mappings key by key,
    lists such as ``controllers`` replaced). With ``model``, each file's relative paths are
    resolved from that file's folder first (:func:`resolve_config_paths`)."""
    path = resources.resolve(path)
    data = read_yaml(path)
    base = data.pop("base", None)
    if model is not None:
        data = resolve_config_paths(data, model, path.resolve().parent, source=path)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"config file {path}: base must be a file name, got {base!r}")
    bpath = resources.resolve(base).resolve() if base.startswith(PACKAGE_PREFIX) else (path.parent / base).resolve()
    if bpath in _seen or bpath == path.resolve():
        raise ConfigError(f"config file {path}: base {base} makes a cycle "
                          f"({' -> '.join(str(p) for p in (*_seen, path.resolve(), bpath))})")
    if not bpath.is_file():
        raise ConfigError(f"config file {path}: base {base} does not exist (looked for {bpath})")
    return deep_merge(read_config_yaml(bpath, (*_seen, path.resolve()), model=model), data)


def load_scenes_config(path: Path | None, overrides: list[str] | None = None) -> "ScenesConfig":
    """The ``scenes:`` section of a config file — a scenes-only file (``configs/scenes.yaml``) or
    any run config (``configs/vlm_mpc.yaml``, ``base:`` chain resolved), whose other sections
    (controllers, vlm, mpc, ...) belong to ``vlmmpc run`` and are left out here. A top-level key
    that is neither ``scenes`` nor a run-config section is still reported (a misspelt
    ``scenes``). ``overrides``: ``scenes.key=value`` strings. :class:`ConfigError` with key paths."""
    from vlmmpc.experiment import RunConfig  # the run config's sections (imports this module)

    data = read_config_yaml(path, model=ScenesFileConfig) if path is not None else {}
    run_only = set(RunConfig.model_fields) - {"scenes"}
    data = {k: v for k, v in data.items() if k not in run_only}
    return load_config_data(data, ScenesFileConfig, overrides, source=str(path) if path else "(defaults)").scenes


def load_config_data(data: dict, model: type[BaseModel], overrides: list[str] | None = None, *,
                     source: str = "(defaults)"):
    """:func:`load_config` on keys already read (``source`` names them in errors)."""
    data = apply_overrides(data, list(overrides or []))
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc, source, overrides=list(overrides or []))) from None


def load_config(path: Path | None, model: type[BaseModel], overrides: list[str] | None = None):
    """Read (with its ``base:`` chain, paths resolved from each file's folder), override and
    validate a config; raises :class:`ConfigError` with key paths."""
    data = read_config_yaml(path, model=model) if path is not None else {}
    return load_config_data(data, model, overrides, source=str(path) if path else "(defaults)")

"""nuScenes (real or synthetic) → :class:`~vlmmpc.types.Scene`, through the real devkit.

``load_scenes(dataroot, version)`` checks the dataset layout first (so a missing folder, table
or map file gives a message naming it and what to do, not a devkit traceback), loads the
tables with ``nuscenes-devkit`` (announcing that ``v1.0-trainval`` takes tens of seconds and
several GB), and extracts each scene as SPEC §1 says:

- keyframe ego pose: the ``ego_pose`` of the sample's ``LIDAR_TOP`` sample_data;
- Frenet path: smoothed logged ego path, every object projected onto it;
- ego speed: CAN bus ``vehicle_monitor.vehicle_speed`` (km/h) when present, else a
  Savitzky–Golay fit of s(t) — ``Scene.speed_source`` says which;
- objects: ``vehicle.*`` and ``human.pedestrian.*`` annotation tracks, identity kept;
- stop lines: ``stop_line`` polygons of the map expansion crossed by the path;
- beyond the last logged pose the path follows the map's lane centreline (connectivity) for
  ~120 m, then goes on straight, so objects ahead of the logged end on a curve project right;
- tags: description keywords, intersection also from ``road_segment.is_intersection``.

Extracted scenes are cached (:mod:`vlmmpc.data.cache`): a second load of the same scenes
reads the cache only and never opens the devkit tables.

Per-scene problems (NaN poses, no sample, no LIDAR_TOP keyframe) skip that scene with a
warning, or raise :class:`SceneDataError` with ``strict=True``; the result's ``skipped`` says
which and why (the run writes it to the manifest and the report).

Degraded scenes load, with a warning naming the scene and a ``Scene.data_notes`` entry (the run
prints those, and writes them to the manifest and the report); the cache remembers the notes and
a load from it warns again:

- no CAM_FRONT image at a keyframe, because ``sample_data.json`` lists none there (no CAM_FRONT
  keyframe) or because its file is not on disk (camera blobs not downloaded): ``images`` is
  ``None`` there. The MPC-only controllers are unaffected; image-based ones get no frame.
- no map expansion for the scene's location (a location that is not a nuScenes map, or its
  ``maps/expansion/<location>.json`` missing while other locations' files are there, or that
  file corrupt, of an old version or lacking a layer): the scene
  loads without map layers — no stop lines, the intersection tag from the description only, the
  path beyond the last logged pose straight instead of along the lanes. A dataset with no map
  expansion file at all is a layout error (:class:`DatasetNotFoundError`, how to download it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import math
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from vlmmpc.data.authors_csv import UNTAGGED_NOTE
from vlmmpc.data.cache import SceneCache, dataset_key, default_cache_dir
from vlmmpc.data.errors import DatasetNotFoundError, SceneDataError, TableError
from vlmmpc.data.frenet import PathError
from vlmmpc.data.scene_build import RawTrack, SceneBuildParams, assemble_scene
from vlmmpc.data.tags import tags_from
from vlmmpc.types import EgoGeometry, Scene

log = logging.getLogger(__name__)

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")
MAP_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown",
                 "boston-seaport")
OBJECT_PREFIXES = ("vehicle.", "human.pedestrian.")
#: flat category names of other nuScenes-format datasets (Lyft Level 5's: car, truck, bus,
#: pedestrian, ...) read as the nuScenes class they name: ``vehicle.<name>`` / ``human.pedestrian.<name>``
FLAT_CATEGORIES = {**{n: f"vehicle.{n}" for n in ("car", "truck", "bus", "motorcycle", "bicycle",
                                                  "emergency_vehicle", "other_vehicle", "trailer", "van")},
                   "pedestrian": "human.pedestrian.pedestrian"}
#: categories that are no road user to follow or yield to (nuScenes' other classes, Lyft's animal)
NON_ROAD_USER_PREFIXES = ("movable_object.", "static_object.", "animal", "flat.", "static.", "noise")

#: an object whose annotated box length or width varies more than this over its track (m) is noted
SIZE_SPREAD = 0.5
#: an object unannotated inside its track for longer than this (s, and than 3 keyframe spacings) is
#: noted: its pose is interpolated linearly over the gap (as nuScenes' tracking evaluation does)
ANNOTATION_GAP = 1.5
#: a vehicle box longer than this (m) is no road vehicle (nuScenes' longest, bendy buses and
#: trucks with trailers, are under ≈ 20 m): sizes in another unit, noted
MAX_VEHICLE_LENGTH = 30.0
#: boxes whose heading and motion are compared: vehicles faster than this (m/s) between two
#: keyframes (a reversing car is rarely that fast); a box more than HEADING_OFF_DEG off its motion
#: disagrees, and a scene where more than half of at least HEADING_MIN_STEPS such steps disagree is
#: noted (rotations in another order or frame)
HEADING_CHECK_SPEED = 3.0
HEADING_OFF_DEG = 45.0
HEADING_MIN_STEPS = 4
#: s: an ego pose whose timestamp is farther than this from its keyframe's is noted (read as the
#: keyframe's; nuScenes' are equal)
POSE_TIME_OFF = 0.02
#: an annotation farther than this (m) from the ego at its own keyframe is beyond any sensor of a
#: nuScenes car; when most of a scene's are, its boxes are in another frame (the ego's, the
#: lidar's): noted
FAR_ANNOTATION = 200.0
#: plausible median keyframe spacing, s (nuScenes 0.5; converted sets 0.05–1): outside it the
#: timestamps are not µs (ms give 0.0005 s, ns 500 s — speeds 1000× off without a word; ns of
#: 20 Hz keyframes 50 s)
KEYFRAME_SPACING = (0.01, 30.0)

LOADER_VERSION = 8  # 2: scenes without CAM_FRONT keyframes or without their map load, with data notes;
#   3: CAN-bus speed only where vehicle_monitor covers the keyframe; a broken annotation drops its object;
#   4: the chain ends at the scene's last sample, flat category names, two boxes of one instance dropped,
#      the straightest lane past the last pose, a reversing ego noted;
#   5: an object's box is its median annotated size (was the first); keyframe times in ms/ns refused;
#      an annotation gap over 1.5 s noted;
#      an empty description makes the scene untagged; a CAN-bus speed in another unit is not used; the
#      Savitzky–Golay fit of sparse (1 Hz) keyframes takes neighbours on both sides
#   6: the lane points past the last pose are thinned to 2 m up to round-off (the path depended on the frame)
#   7: rotations of any norm (normalised, as the devkit's pyquaternion); the CAN-bus speed beside its first
#      or last message held only up to CAN_HOLD, the poses' fit farther; notes on box headings against their motion,
#      boxes far from the ego, boxes longer than a road vehicle, holes in the keyframes, an unreadable
#      vehicle_monitor file and a version without annotations
#   8: ego poses whose timestamps are off their keyframes' noted


def object_category(name: str) -> str | None:
    """The category a road user is kept under (nuScenes ``vehicle.*`` / ``human.pedestrian.*``,
    or a flat name of :data:`FLAT_CATEGORIES`), or None for an object that is left out."""
    if name.startswith(OBJECT_PREFIXES):
        return name
    return FLAT_CATEGORIES.get(name.strip().lower())


class SceneList(list):
    """The loaded scenes, plus ``skipped``: name → why, for each scene the loader left out for bad
    data (NaN poses, no LIDAR_TOP keyframe…), so a run can record them (manifest, report)."""

    def __init__(self, scenes: Iterable[Scene] = (), skipped: dict[str, str] | None = None):
        super().__init__(scenes)
        self.skipped: dict[str, str] = dict(skipped or {})


def yaw_of(q: list[float]) -> float:
    """Yaw (rad) of a nuScenes quaternion ``[w, x, y, z]`` of any norm (the devkit's pyquaternion
    normalises: a rotation written ×2 read 126.9° for 90° before the audit of 2026-12-25); NaN for
    a zero one, which is no rotation."""
    w, x, y, z = q
    n2 = w * w + x * x + y * y + z * z
    if not n2 > 1e-12:  # zero (or NaN): no rotation
        return math.nan
    # normalised only when it is not a unit one up to the digits a table is written with (the
    # synthetic set's 8: its yaw then moves by 1e-8 rad, and every result by round-off)
    if abs(n2 - 1.0) > 1e-6:
        n = math.sqrt(n2)
        w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def check_layout(dataroot: Path, version: str) -> None:
    """Raise :class:`DatasetNotFoundError` naming what is missing and how to get it."""
    root = Path(dataroot)
    hint = ("pass --dataroot pointing at your nuScenes copy, or run `vlmmpc synth --out DIR` "
            "to generate the synthetic set")
    if not root.is_dir():
        raise DatasetNotFoundError(f"nuScenes dataroot {root} does not exist — {hint}")
    vdir = root / version
    if not vdir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DatasetNotFoundError(
            f"nuScenes dataroot {root} has no {version}/ folder "
            + (f"(found: {', '.join(found)}) — pass --version (or --set scenes.version=) with one of those, or {hint}"
               if found else f"and no other version folder (v1.0-*/ with the tables) — {hint}"))
    missing = [t for t in TABLES if not (vdir / f"{t}.json").is_file()]
    if missing:
        raise DatasetNotFoundError(
            f"{vdir} lacks table(s) {', '.join(f + '.json' for f in missing)} — the metadata "
            f"archive is incomplete; re-extract v1.0-*_meta.tgz (or regenerate with `vlmmpc synth`)")


def _table_fix(dataroot: Path | str = "DATAROOT") -> str:
    return (f"re-extract the metadata archive v1.0-*_meta.tgz into {dataroot} (or, for a synthetic "
            f"set, regenerate it with `vlmmpc synth --out {dataroot}`)")


def _bad_structure(table: str, rows, path: Path) -> str | None:
    """Why ``rows`` (a loaded table) is not a list of records with tokens, or None."""
    if not isinstance(rows, list):
        return (f"{path} must be a JSON list of records, but holds a JSON "
                f"{type(rows).__name__ if not isinstance(rows, dict) else 'object'}")
    for i, rec in enumerate(rows):
        if not isinstance(rec, dict):
            return f"{path}: record #{i} is a {type(rec).__name__}, not a JSON object"
        if not isinstance(rec.get("token"), str):
            return f"{path}: record #{i} has no string field 'token'"
    return None


# What the devkit's indexing and this loader read of each table: field → a type, or the table a
# token refers to ("[log]": a list of such tokens). Checked only when the devkit fails, to name
# the table, the record and the field instead of its bare KeyError/TypeError.
_STR, _INT, _BOOL = str, int, bool
SCHEMA: dict[str, dict[str, object]] = {
    "category": {"name": _STR},
    "attribute": {"name": _STR},
    "visibility": {},
    "instance": {"category_token": "category"},
    "sensor": {"channel": _STR, "modality": _STR},
    "calibrated_sensor": {"sensor_token": "sensor"},
    "ego_pose": {"translation": 3, "rotation": 4, "timestamp": _INT},
    "log": {"location": _STR},
    "scene": {"name": _STR, "description": _STR, "log_token": "log", "first_sample_token": "sample"},
    "sample": {"timestamp": _INT, "scene_token": "scene", "prev": _STR, "next": _STR},
    "sample_data": {"sample_token": "sample", "ego_pose_token": "ego_pose",
                    "calibrated_sensor_token": "calibrated_sensor", "filename": _STR, "is_key_frame": _BOOL},
    "sample_annotation": {"sample_token": "sample", "instance_token": "instance", "category_name": None,
                          "translation": 3, "size": 3, "rotation": 4},
    "map": {"log_tokens": "[log]", "filename": _STR},
}


def _schema_problem(vdir: Path, tables: dict[str, list]) -> str | None:
    """The first record of ``tables`` (name → rows) that breaks :data:`SCHEMA`, described."""
    tokens = {t: {r["token"] for r in rows} for t, rows in tables.items()}
    for t, rows in tables.items():
        for rec in rows:
            where = f"{vdir / (t + '.json')} record {rec['token']!r}"
            for field, kind in SCHEMA.get(t, {}).items():
                if kind is None:  # optional (the devkit adds it)
                    continue
                if field not in rec:
                    return f"{where} has no field {field!r}"
                v = rec[field]
                if isinstance(kind, int) and not isinstance(kind, bool) and kind in (3, 4):
                    ok = isinstance(v, list) and len(v) >= kind and all(
                        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v[:kind])
                    if not ok:
                        return f"{where}: field {field!r} is {v!r}, expected a list of {kind} numbers"
                elif isinstance(kind, type):
                    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
                        return f"{where}: field {field!r} is {v!r}, expected {_kind_name(kind)}"
                elif isinstance(kind, str):
                    ref = kind.strip("[]")
                    vals = v if kind.startswith("[") and isinstance(v, list) else [v]
                    if kind.startswith("[") and not isinstance(v, list):
                        return f"{where}: field {field!r} is {v!r}, expected a list of {ref} tokens"
                    for x in vals:
                        if not isinstance(x, str) or (ref in tokens and x not in tokens[ref]):
                            return (f"{where}: field {field!r} refers to {x!r}, which is not a record of "
                                    f"{vdir / (ref + '.json')}")
    if "map" in tables and "log" in tables:  # the devkit gives every log the map that lists it
        mapped = {x for m in tables["map"] for x in m.get("log_tokens") or []}
        unmapped = [r["token"] for r in tables["log"] if r["token"] not in mapped]
        if unmapped:
            return (f"{vdir / 'log.json'} record {unmapped[0]!r} is in no map's log_tokens in "
                    f"{vdir / 'map.json'}")
    return None


def _find_bad_table(vdir: Path) -> str:
    tables = {}
    for t in TABLES:
        p = vdir / f"{t}.json"
        try:
            with open(p) as fh:
                rows = json.load(fh)
        except json.JSONDecodeError as exc:
            return f"{p} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        why = _bad_structure(t, rows, p)
        if why:
            return why
        tables[t] = rows
    for t, rows in tables.items():  # a duplicate first: the dangling references it leaves follow from it
        why = _duplicate_in(rows, vdir / f"{t}.json")
        if why:
            return why
    return _schema_problem(vdir, tables) or f"a table under {vdir} is inconsistent"


def open_devkit(dataroot: Path, version: str, *, verbose: bool = False):
    """The devkit's ``NuScenes`` object, with its failures turned into :class:`TableError`."""
    check_layout(dataroot, version)
    from nuscenes.nuscenes import NuScenes

    vdir = Path(dataroot) / version
    size_mb = sum((vdir / f"{t}.json").stat().st_size for t in TABLES) / 1e6
    if size_mb > 50:
        log.warning("loading nuScenes %s tables (%.0f MB) with the devkit: this takes tens of "
                    "seconds and several GB of RAM; the extracted scenes are cached for next time",
                    version, size_mb)
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink):
            nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=verbose)
    except json.JSONDecodeError as exc:
        raise TableError(f"{_find_bad_table(vdir)} — the file is truncated or corrupt; "
                         f"re-extract it (or regenerate with `vlmmpc synth`)") from exc
    except AssertionError as exc:
        raise TableError(f"nuScenes devkit rejected {dataroot}: {exc} — a file listed in "
                         f"map.json or a lidarseg/panoptic folder is missing") from exc
    except Exception as exc:  # KeyError, TypeError... and the devkit's bare Exception
        why = _find_bad_table(vdir)
        if why.startswith("a table under"):
            why = (f"tables under {vdir} are inconsistent (the devkit failed with {type(exc).__name__}: "
                   f"{exc}) — check that all 13 tables come from the same release")
        else:
            why += f" — {_table_fix(dataroot)}"
        raise TableError(why) from exc
    for t in TABLES:  # the devkit accepts e.g. `{}` for a table, then fails on a lookup
        why = _bad_structure(t, getattr(nusc, t, None), vdir / f"{t}.json")
        if why:
            raise TableError(f"{why} — {_table_fix(dataroot)}")
    why = _schema_problem(vdir, {"scene": nusc.scene, "log": nusc.log})  # small; read for every scene
    if why:
        raise TableError(f"{why} — {_table_fix(dataroot)}")
    why = _duplicate_tokens(nusc, vdir)
    if why:
        raise TableError(f"{why} — {_table_fix(dataroot)}")
    return nusc


def _duplicate_tokens(nusc, vdir: Path) -> str | None:
    """Two records of one table with the same token, described, or None. The devkit indexes a
    token to the last such record, so the first is lost wherever it is looked up: an instance
    token shared by two cars made one track zig-zag between them, a scene token shared by two
    scenes gave both the same cached scene (audit of 2026-12-22)."""
    index = getattr(nusc, "_token2ind", None)
    for t in TABLES:
        rows = getattr(nusc, t)
        if index is not None and t in index and len(index[t]) == len(rows):
            continue
        why = _duplicate_in(rows, vdir / f"{t}.json")
        if why:
            return why
    return None


def _duplicate_in(rows: list[dict], path: Path) -> str | None:
    first: dict[str, int] = {}
    for i, rec in enumerate(rows):
        j = first.setdefault(rec["token"], i)
        if j != i:
            n = len(rows) - len({r["token"] for r in rows})
            return (f"{path}: records #{j} and #{i} have the same token {rec['token']!r}"
                    f"{f' ({n} duplicated tokens in all)' if n > 1 else ''}; tokens must be unique (the "
                    f"devkit keeps only the last record of a token, so the scenes would mix records "
                    f"silently) — give each record its own token")
    return None


class _Records:
    """Checked access to the devkit's records: a missing record, a missing field or a field of
    the wrong type raises :class:`TableError` naming the table file, the record's token, the
    field and what to do, instead of a bare ``KeyError``/``TypeError``."""

    def __init__(self, nusc, dataroot: Path):
        self.nusc = nusc
        self.vdir = Path(dataroot) / nusc.version
        self.fix = _table_fix(dataroot)

    def _where(self, table: str, rec: dict) -> str:
        return f"{self.vdir / (table + '.json')} record {rec.get('token', '?')!r}"

    def get(self, table: str, token, referrer: str) -> dict:
        try:
            return self.nusc.get(table, token)
        except (KeyError, TypeError):
            raise TableError(f"{self.vdir / (table + '.json')} has no record {token!r} (referred to by "
                             f"{referrer}) — the tables do not come from one release; "
                             f"{self.fix}") from None

    def ref(self, table: str, rec: dict, key: str) -> str:
        """``sample_data.json record 'tok', field ego_pose_token``: who refers to a record."""
        return f"{table}.json record {rec.get('token', '?')!r}, field {key}"

    def field(self, table: str, rec: dict, key: str, kind: type | tuple = object):
        if key not in rec:
            raise TableError(f"{self._where(table, rec)} has no field {key!r} — {self.fix}")
        val = rec[key]
        if not isinstance(val, kind) or (kind is int and isinstance(val, bool)):
            raise TableError(f"{self._where(table, rec)}: field {key!r} is {val!r}, expected "
                             f"{_kind_name(kind)} — {self.fix}")
        return val

    def numbers(self, table: str, rec: dict, key: str, n: int) -> list[float]:
        """A field holding (at least) ``n`` numbers, as floats (NaN allowed: checked later)."""
        val = self.field(table, rec, key)
        ok = isinstance(val, list) and len(val) >= n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in val[:n])
        if not ok:
            raise TableError(f"{self._where(table, rec)}: field {key!r} is {val!r}, expected a list of "
                             f"{n} numbers — {self.fix}")
        return [float(x) for x in val[:n]]


def _kind_name(kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {str: "a string", int: "an integer", dict: "a JSON object", list: "a list", float: "a number"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


class _NoMap(Exception):
    """The map expansion of one location cannot be had: its scenes load without map layers."""

    def __init__(self, location: str, path: Path, why: str):
        super().__init__(why)
        self.location, self.path, self.why = location, path, why


class _Maps:
    """Lazily opened map expansions, one per location."""

    def __init__(self, dataroot: Path):
        self.dataroot = Path(dataroot)
        self._maps: dict = {}
        self._missing: dict[str, _NoMap] = {}

    def get(self, location: str):
        """The ``NuScenesMap`` of ``location``; :class:`_NoMap` when that location has none
        (unknown location, or its file missing while other locations' files are there)."""
        if location in self._missing:
            raise self._missing[location]
        if location not in self._maps:
            exp = self.dataroot / "maps" / "expansion"
            path = exp / f"{location}.json"
            if location not in MAP_LOCATIONS:
                self._missing[location] = _NoMap(location, path, (
                    f"location {location!r} (log.json) is not a nuScenes map ({', '.join(MAP_LOCATIONS)}), "
                    f"so the loader has no map expansion for it (no {path} can be read)"))
                raise self._missing[location]
            if not path.is_file():
                if not (exp.is_dir() and any(exp.glob("*.json"))):  # nothing downloaded: layout error
                    raise DatasetNotFoundError(
                        f"map expansion {path} is missing (and {exp} holds no map expansion at all) — "
                        f"download nuScenes-map-expansion-v1.3.zip and unzip it into {self.dataroot / 'maps'}")
                self._missing[location] = _NoMap(location, path, (
                    f"the map expansion of location {location!r}, {path}, is missing — download "
                    f"nuScenes-map-expansion-v1.3.zip and unzip it into {self.dataroot / 'maps'}"))
                raise self._missing[location]
            from nuscenes.map_expansion.map_api import NuScenesMap

            fix = f"re-extract nuScenes-map-expansion-v1.3.zip into {self.dataroot / 'maps'}"
            try:
                self._maps[location] = NuScenesMap(dataroot=str(self.dataroot), map_name=location)
            except json.JSONDecodeError as exc:
                why = f"the map expansion of location {location!r}, {path}, is not valid JSON ({exc.msg}) — {fix}"
            except KeyError as exc:
                why = (f"the map expansion of location {location!r}, {path}, lacks layer {exc} — it must be "
                       f"version 1.3 with all 19 layers: {fix}")
            except Exception as exc:  # the devkit raises a bare Exception for old versions
                why = f"the map expansion of location {location!r}, {path}, cannot be read ({exc}) — {fix}"
            else:
                return self._maps[location]
            # like a missing file: its scenes load without map layers, the others are unaffected
            self._missing[location] = _NoMap(location, path, why)
            raise self._missing[location]
        return self._maps[location]


#: the start of a CAN-bus reason for a vehicle_monitor file that exists but cannot be used: a data note
UNREADABLE_CAN = "vehicle_monitor file unreadable"


class _CanBus:
    def __init__(self, dataroot: Path):
        self.dir = Path(dataroot) / "can_bus"
        self._api = None

    def speed(self, scene_name: str, t0_us: int) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
        """``((t, v), "")`` from vehicle_monitor, or ``(None, reason)``."""
        if not self.dir.is_dir():
            return None, f"no CAN bus folder {self.dir} (download can_bus.zip for CAN-bus speeds)"
        if self._api is None:
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus

            self._api = NuScenesCanBus(dataroot=str(self.dir.parent))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                msgs = self._api.get_messages(scene_name, "vehicle_monitor")
        except FileNotFoundError:
            return None, f"{self.dir / (scene_name + '_vehicle_monitor.json')} is missing"
        except json.JSONDecodeError as exc:
            return None, f"{UNREADABLE_CAN}: {self.dir / (scene_name + '_vehicle_monitor.json')} is corrupt ({exc.msg})"
        except (AssertionError, Exception) as exc:  # blacklisted scene ids raise bare Exception
            return None, str(exc)
        if len(msgs) < 2:
            return None, (f"{UNREADABLE_CAN}: {self.dir / (scene_name + '_vehicle_monitor.json')} has "
                          f"{len(msgs)} message(s), fewer than 2")
        try:
            t = np.array([(m["utime"] - t0_us) / 1e6 for m in msgs], dtype=float)
            v = np.array([m["vehicle_speed"] / 3.6 for m in msgs], dtype=float)  # km/h → m/s
        except (KeyError, TypeError, ValueError) as exc:
            return None, (f"{UNREADABLE_CAN}: {self.dir / (scene_name + '_vehicle_monitor.json')} has a message "
                          f"without a numeric utime/vehicle_speed ({exc!r})")
        order = np.argsort(t)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(t))):
            return None, f"{UNREADABLE_CAN}: {self.dir / (scene_name + '_vehicle_monitor.json')} has non-finite values"
        return (t[order], v[order]), ""


def lane_extension(nmap, x: float, y: float, yaw: float, length: float = 120.0) -> np.ndarray:
    """Lane centreline points (P, 2) ahead of pose ``(x, y, yaw)``, following the map's lane
    connectivity for about ``length`` m; empty when no lane runs the ego's way."""
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane

    lane = nmap.get_closest_lane(x, y, radius=5.0)
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    pts: list[np.ndarray] = []
    total, seen = 0.0, set()
    while lane and lane not in seen and total < length:
        seen.add(lane)
        arc = nmap.arcline_path_3.get(lane)
        if not arc:
            break
        poses = np.array(discretize_lane(arc, resolution_meters=1.0))
        if len(poses) < 2:
            break
        if not pts:  # the first lane must run the ego's way; keep what lies ahead
            if float(np.dot([math.cos(poses[0, 2]), math.sin(poses[0, 2])], heading)) < 0.5:
                return np.zeros((0, 2))
            poses = poses[(poses[:, :2] - [x, y]) @ heading > 1.0]
        if len(poses):
            pts.append(poses[:, :2])
            total += float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T)))
            end_yaw = poses[-1, 2]
        else:
            end_yaw = yaw
        # the next lane: of those that start the ego's way, the one that goes on straightest (its
        # end heading closest to this lane's). Every connector of a junction starts tangent to the
        # lane, so choosing by the start heading took whichever the map listed first — a left turn
        # as often as straight on, and a leader driving straight was lost off the path.
        best, best_key = None, None
        for o in nmap.get_outgoing_lane_ids(lane):
            oarc = nmap.arcline_path_3.get(o)
            if not oarc or math.cos(oarc[0]["start_pose"][2] - end_yaw) <= 0.5:
                continue
            end = oarc[-1].get("end_pose", oarc[0]["start_pose"])
            key = (-round(math.cos(end[2] - end_yaw), 9), str(o))  # straightest, then by token
            if best_key is None or key < best_key:
                best, best_key = o, key
        lane = best
    return np.vstack(pts) if pts else np.zeros((0, 2))


def _extract(nusc, maps: _Maps, can: _CanBus, scene_rec: dict, dataroot: Path,
             params: SceneBuildParams, ego: EgoGeometry, use_can_bus: bool,
             extend_with_lanes: bool = True) -> Scene:
    db = _Records(nusc, dataroot)
    name = db.field("scene", scene_rec, "name", str)
    log_rec = db.get("log", db.field("scene", scene_rec, "log_token", str), db.ref("scene", scene_rec, "log_token"))
    location = db.field("log", log_rec, "location", str)
    db.field("scene", scene_rec, "description", str)
    samples = []
    tok = db.field("scene", scene_rec, "first_sample_token", str)
    last = scene_rec.get("last_sample_token")
    seen: set[str] = set()
    notes = []
    while tok:
        if tok in seen:
            raise TableError(f"{db.vdir / 'sample.json'}: the samples of {name} form a loop at "
                             f"{tok!r} — {db.fix}")
        seen.add(tok)
        s = db.get("sample", tok, db.ref("scene", scene_rec, "first_sample_token") if not samples
                   else db.ref("sample", samples[-1], "next"))
        if samples and s.get("scene_token", scene_rec["token"]) != scene_rec["token"]:
            # an export that links consecutive scenes: the chain runs on into the next scene
            notes.append(f"sample.json: the sample chain of {name} runs on past its last sample into another "
                         f"scene's ({s.get('scene_token')!r}, sample {tok!r}); read up to its own last sample")
            break
        samples.append(s)
        if tok == last:
            nxt = s.get("next")
            if nxt:
                notes.append(f"sample.json: the chain of {name} goes on after its last_sample_token {last!r} "
                             f"(next {nxt!r}); read up to the last sample")
            break
        tok = db.field("sample", s, "next", str)
    if not samples:
        raise SceneDataError(f"{name} has no samples")
    stamps = [db.field("sample", s, "timestamp", int) for s in samples]
    back = [k for k in range(1, len(stamps)) if stamps[k] <= stamps[k - 1]]
    if back:
        raise SceneDataError(f"{name}: sample.json timestamps do not increase along the sample chain (keyframe "
                             f"{back[0]}: {stamps[back[0]]} after {stamps[back[0] - 1]} µs) — the chain's prev/next "
                             f"links or the timestamps are wrong")
    spacing = float(np.median(np.diff(stamps))) / 1e6 if len(stamps) > 1 else 0.5
    if not KEYFRAME_SPACING[0] <= spacing <= KEYFRAME_SPACING[1]:
        unit = "milliseconds" if spacing < KEYFRAME_SPACING[0] else "nanoseconds"
        raise SceneDataError(f"{name}: sample.json timestamps are {spacing * 1e6:.6g} apart (median), read as µs "
                             f"{spacing:.6g} s between keyframes (nuScenes: ≈ 0.5 s; {KEYFRAME_SPACING[0]:g}–"
                             f"{KEYFRAME_SPACING[1]:g} s accepted) — they look like {unit}: the timestamps of "
                             f"sample.json, sample_data.json and ego_pose.json must be integer microseconds")
    ts = stamps  # checked above, read once
    gap_limit = max(ANNOTATION_GAP, 3 * spacing)  # s: longer without a keyframe / an annotation is noted
    holes = [(k, (stamps[k] - stamps[k - 1]) / 1e6) for k in range(1, len(stamps))
             if (stamps[k] - stamps[k - 1]) / 1e6 > gap_limit]
    if holes:
        notes.append(f"no keyframe for a while: sample.json's chain of {name} skips "
                     f"{', '.join(f'{h:.1f} s from t = {(stamps[k - 1] - stamps[0]) / 1e6:.1f} s' for k, h in holes[:3])}"
                     f"{' …' if len(holes) > 3 else ''} (keyframes {spacing:.2f} s apart elsewhere); the ego's "
                     f"path and speed and every object are interpolated over it, so a stop, a leader's braking "
                     f"or a stop line there may not be seen")
    ex, ey, eyaw, images = [], [], [], []
    pose_off: list[float] = []  # s, ego_pose.timestamp minus the keyframe's (sample.json)
    tracks: dict[str, dict] = {}
    unknown_cats: dict[str, int] = {}  # category name -> annotations left out
    twice: dict[str, str] = {}  # instance token -> the first sample that holds two of its annotations
    flat_cats: set[str] = set()
    n_cam = 0  # keyframes with a CAM_FRONT sample_data (their file may still be missing)
    for s in samples:
        data = db.field("sample", s, "data", dict)
        if "LIDAR_TOP" not in data:
            has = sorted(data)
            raise SceneDataError(
                f"{name}: sample {s['token']} has no LIDAR_TOP keyframe (ego poses come from it) — "
                + (f"its keyframes are of {', '.join(has)}: a dataset whose lidar has another channel name "
                   f"needs it renamed LIDAR_TOP in sensor.json" if has else
                   "it has no keyframe sample_data at all: sample_data.json is incomplete"))
        sd = db.get("sample_data", data["LIDAR_TOP"], db.ref("sample", s, "data.LIDAR_TOP"))
        pose = db.get("ego_pose", db.field("sample_data", sd, "ego_pose_token", str),
                      db.ref("sample_data", sd, "ego_pose_token"))
        px, py, _ = db.numbers("ego_pose", pose, "translation", 3)
        pose_us = pose.get("timestamp")
        if isinstance(pose_us, int) and not isinstance(pose_us, bool):  # nuScenes': the keyframe's own time
            pose_off.append((pose_us - int(s["timestamp"])) / 1e6)
        ex.append(px)
        ey.append(py)
        eyaw.append(yaw_of(db.numbers("ego_pose", pose, "rotation", 4)))
        cam = data.get("CAM_FRONT")
        if cam is not None:
            n_cam += 1
            cam_sd = db.get("sample_data", cam, db.ref("sample", s, "data.CAM_FRONT"))
            path = Path(dataroot) / db.field("sample_data", cam_sd, "filename", str)
            images.append(str(path) if path.is_file() else None)
        else:
            images.append(None)
        for ann_tok in db.field("sample", s, "anns", list):
            ann = db.get("sample_annotation", ann_tok, db.ref("sample", s, "anns"))
            raw_cat = db.field("sample_annotation", ann, "category_name", str)
            cat = object_category(raw_cat)
            if cat is None:
                if not raw_cat.startswith(NON_ROAD_USER_PREFIXES):
                    unknown_cats[raw_cat] = unknown_cats.get(raw_cat, 0) + 1
                continue
            if cat != raw_cat:
                flat_cats.add(raw_cat)
            inst = db.field("sample_annotation", ann, "instance_token", str)
            size = db.numbers("sample_annotation", ann, "size", 3)
            tr = tracks.setdefault(inst, {"category": cat, "size": [], "t": [], "x": [], "y": [], "yaw": [],
                                          "ego_dist": []})
            tr["size"].append(size)
            ax, ay, _ = db.numbers("sample_annotation", ann, "translation", 3)
            tr["ego_dist"].append(math.hypot(ax - px, ay - py))  # from the ego at this keyframe
            if tr["t"] and tr["t"][-1] == int(s["timestamp"]):
                twice.setdefault(inst, s["token"])  # two boxes of one instance in one sample
            tr["t"].append(int(s["timestamp"]))
            tr["x"].append(ax)
            tr["y"].append(ay)
            tr["yaw"].append(yaw_of(db.numbers("sample_annotation", ann, "rotation", 4)))
    bad = [i for i in range(len(ts)) if not (math.isfinite(ex[i]) and math.isfinite(ey[i]))]
    if bad:
        raise SceneDataError(f"{name}: ego_pose.json has NaN/inf translations at keyframes {bad}")
    off = np.abs(np.array(pose_off))
    if len(off) and off.max() > POSE_TIME_OFF:
        notes.append(f"ego poses not at the keyframes' times: ego_pose.json's timestamp is up to {off.max():.3f} s "
                     f"off sample.json's at {int((off > POSE_TIME_OFF).sum())} of {len(off)} keyframes (median "
                     f"{float(np.median(off)):.3f} s); each pose is read as the keyframe's (nuScenes' LIDAR_TOP pose "
                     f"is at the keyframe's own time), so the ego is placed v·Δt off — re-export the poses at "
                     f"the keyframes' times")
    bad = [i for i in range(len(ts)) if not math.isfinite(eyaw[i])]
    if bad:
        raise SceneDataError(f"{name}: ego_pose.json has zero (or NaN) rotation quaternions at keyframes {bad[:8]}"
                             f"{' …' if len(bad) > 8 else ''} — a rotation is a quaternion [w, x, y, z] of "
                             f"non-zero norm")
    bad_tr = [inst for inst, tr in tracks.items()
              if not (np.all(np.isfinite(tr["x"])) and np.all(np.isfinite(tr["y"])) and np.all(np.isfinite(tr["yaw"]))
                      and all(math.isfinite(v) and v > 0 for size in tr["size"] for v in size))]
    if bad_tr:  # one broken annotation loses that object, not the scene
        notes.append(f"{len(bad_tr)} object(s) left out: sample_annotation.json gives NaN/inf translations, "
                     f"a zero rotation or a size ≤ 0 for instance(s) "
                     f"{', '.join(i + ' (' + tracks[i]['category'] + ')' for i in bad_tr[:5])}"
                     f"{' ...' if len(bad_tr) > 5 else ''} — they are neither obstacles nor contacts")
        for inst in bad_tr:
            del tracks[inst]
    if twice:  # two objects under one instance token: its track would zig-zag between them
        notes.append(f"{len(twice)} object(s) left out: sample_annotation.json has two annotations of one instance in "
                     f"one sample (instance {', '.join(f'{i} in sample {k}' for i, k in list(twice.items())[:3])}"
                     f"{' ...' if len(twice) > 3 else ''}) — two objects share an instance token, so neither their "
                     f"positions nor a speed can be told apart; give each object its own instance")
        for inst in twice:
            del tracks[inst]
    if unknown_cats:
        notes.append(f"{sum(unknown_cats.values())} annotation(s) left out, of categories that are neither nuScenes "
                     f"road users (vehicle.*, human.pedestrian.*) nor known flat names "
                     f"({', '.join(sorted(FLAT_CATEGORIES))}): "
                     f"{', '.join(f'{k!r} ({n})' for k, n in sorted(unknown_cats.items())[:8])} — no leader, "
                     f"obstacle or contact comes from them; rename them in category.json (and "
                     f"sample_annotation.json) if they are vehicles or pedestrians")
    if flat_cats:  # expected of such a dataset, not a flaw of this scene's data: logged, not a data note
        log.info("%s: flat category names read as nuScenes classes: %s", name,
                 ", ".join(f"{c} → {FLAT_CATEGORIES[c.strip().lower()]}" for c in sorted(flat_cats)))
    image_note = _image_note(len(samples), len(samples) - n_cam,
                             sum(1 for im in images if im is None) - (len(samples) - n_cam),
                             n_cam, Path(dataroot) / "samples" / "CAM_FRONT")
    if image_note:
        notes.append(image_note)
    if not nusc.sample_annotation:  # nuScenes' v1.0-test withholds its labels
        notes.append(f"no annotation at all: {db.vdir / 'sample_annotation.json'} is empty (nuScenes' v1.0-test "
                     f"withholds its labels), so no leader, obstacle or contact comes from any scene of this "
                     f"version — its PET, headway and collision counts are those of an empty road")
    dists = np.array([d for tr in tracks.values() for d in tr["ego_dist"]])
    far = dists > FAR_ANNOTATION
    if len(dists) and far.mean() > 0.5:
        notes.append(f"{int(far.sum())} of {len(dists)} annotations lie more than {FAR_ANNOTATION:g} m from the ego at "
                     f"their own keyframe (median {float(np.median(dists)):.0f} m), beyond any sensor of the car: "
                     f"sample_annotation.json's translations must be in the global frame, as ego_pose.json's are "
                     f"(nuScenes) — in another frame (the ego's, a sensor's) no box is where it is, and no leader, "
                     f"obstacle or contact comes from them")
    t0 = ts[0]
    raw_tracks = []
    long_boxes = []  # road users longer than any road vehicle: sizes in another unit
    heading_steps = heading_off = 0  # vehicle keyframe steps faster than HEADING_CHECK_SPEED; boxes off their motion
    heading_offs: list[float] = []
    resized = {}  # instance -> (min, max) box length over its track, where the size changes
    wide = []  # vehicles wider than long: a size written [length, width, height]
    gaps = []  # (longest gap s, instance, its start s) of tracks with an annotation gap
    for inst, tr in tracks.items():
        # one box size per track (the gap is bumper to bumper): the median of its annotations, not
        # the first (other exports re-fit the box in every sample; a first, distant one is the worst)
        sizes = np.array(tr["size"])
        w, length = float(np.median(sizes[:, 0])), float(np.median(sizes[:, 1]))
        if np.ptp(sizes[:, 0]) > SIZE_SPREAD or np.ptp(sizes[:, 1]) > SIZE_SPREAD:
            resized[inst] = (float(sizes[:, 1].min()), float(sizes[:, 1].max()))
        if tr["category"].startswith("vehicle.") and w > length + SIZE_SPREAD:
            wide.append(f"instance {inst} ({tr['category']}: {w:.2f} m wide, {length:.2f} m long)")
        if max(w, length) > MAX_VEHICLE_LENGTH:
            long_boxes.append(f"instance {inst} ({tr['category']}: {w:.3g} × {length:.3g} m)")
        tt = (np.array(tr["t"]) - t0) / 1e6
        if tr["category"].startswith("vehicle.") and len(tt) > 1:
            dx, dy, dtt = np.diff(tr["x"]), np.diff(tr["y"]), np.diff(tt)
            fast = np.hypot(dx, dy) > HEADING_CHECK_SPEED * dtt
            if fast.any():
                yw = np.array(tr["yaw"])
                box = np.arctan2(np.sin(yw[:-1]) + np.sin(yw[1:]), np.cos(yw[:-1]) + np.cos(yw[1:]))[fast]
                off = np.abs((box - np.arctan2(dy, dx)[fast] + math.pi) % (2 * math.pi) - math.pi)
                heading_steps += int(fast.sum())
                heading_off += int((off > math.radians(HEADING_OFF_DEG)).sum())
                heading_offs += off.tolist()
        if len(tt) > 1 and float(np.diff(tt).max()) > gap_limit:
            j = int(np.argmax(np.diff(tt)))
            gaps.append((float(tt[j + 1] - tt[j]), inst, float(tt[j])))
        raw_tracks.append(RawTrack(instance_token=inst, category=tr["category"], length=float(length),
                                   width=float(w), t=tt, x=np.array(tr["x"]), y=np.array(tr["y"]),
                                   yaw=np.array(tr["yaw"])))
    if heading_steps >= HEADING_MIN_STEPS and heading_off > heading_steps / 2:
        notes.append(f"box headings contradict the motion: in {heading_off} of {heading_steps} keyframe steps of "
                     f"vehicles faster than {HEADING_CHECK_SPEED:g} m/s the box points more than "
                     f"{HEADING_OFF_DEG:g}° away from where it moves (median "
                     f"{math.degrees(float(np.median(heading_offs))):.0f}°) — sample_annotation.json's rotations "
                     f"look like another order or frame (nuScenes: a global [w, x, y, z] quaternion); contacts, "
                     f"the crossing rule (`sim.crossing_angle_deg` off the path) and the leader choice "
                     f"use the box heading, so cars driving along the road are read as crossing traffic; fix "
                     f"the rotations")
    if long_boxes:
        notes.append(f"{len(long_boxes)} box(es) longer than any road vehicle ({MAX_VEHICLE_LENGTH:g} m) in "
                     f"sample_annotation.json ({', '.join(long_boxes[:3])}{' ...' if len(long_boxes) > 3 else ''}): "
                     f"nuScenes' sizes are metres — sizes in another unit (cm) put the bumpers hundreds of metres "
                     f"off, so the leader is lost and such a box overlaps the ego; fix the sizes")
    if gaps:
        gaps.sort(reverse=True)
        notes.append(f"{len(gaps)} object(s) are not annotated for a while inside their track ("
                     f"{', '.join(f'instance {i}: {g:.1f} s from t = {a:.1f} s' for g, i, a in gaps[:3])}"
                     f"{' ...' if len(gaps) > 3 else ''}); each is interpolated linearly over its gap, so a "
                     f"leader that braked or turned meanwhile is placed where it was not")
    if resized:
        notes.append(f"{len(resized)} object(s) change their box size over the track by more than {SIZE_SPREAD:g} m "
                     f"(sample_annotation.json size; "
                     f"{', '.join(f'instance {i}: length {a:.2f}–{b:.2f} m' for i, (a, b) in list(resized.items())[:3])}"
                     f"{' ...' if len(resized) > 3 else ''}); each is one box of its median size, so a bumper gap "
                     f"to it can be off by up to half that change")
    if wide:
        notes.append(f"{len(wide)} vehicle(s) are wider than long in sample_annotation.json ({', '.join(wide[:3])}"
                     f"{' ...' if len(wide) > 3 else ''}): nuScenes' size is [width, length, height] — an export that "
                     f"wrote [length, width, height] puts cars of the next lane into the ego corridor and gets "
                     f"every bumper gap wrong; fix the sizes")
    can_speed = None
    if use_can_bus:
        can_speed, reason = can.speed(name, t0)
        if can_speed is None:
            log.info("%s: CAN-bus speed unavailable (%s); using a Savitzky-Golay fit of s(t)",
                     name, reason)
            if reason.startswith(UNREADABLE_CAN):  # a file that is there but cannot be read: say so
                notes.append(f"CAN-bus speed not used: {reason[len(UNREADABLE_CAN) + 2:]} — the speed is the "
                             f"Savitzky–Golay fit of the poses; re-extract can_bus.zip (or remove the file)")
    try:
        nmap = maps.get(location)
    except _NoMap as exc:
        nmap = None
        notes.append(f"no map: {exc.why}; loaded without map layers — no stop lines (none binds, none "
                     f"can be overrun), the intersection tag from the description only, and the path "
                     f"beyond the last logged pose goes straight instead of along the lanes")
    xs, ys = np.array(ex), np.array(ey)
    if nmap is None:
        sl_polys, map_inter, ahead = [], None, None
    else:
        sl_polys, map_inter = _map_layers(nmap, xs, ys)
        ahead = lane_extension(nmap, xs[-1], ys[-1], eyaw[-1]) if extend_with_lanes else None
    tags = tags_from(scene_rec["description"], map_intersection=map_inter)
    if not scene_rec["description"].strip():  # other exports (Lyft Level 5's) leave it empty
        notes.append(f"{UNTAGGED_NOTE}: scene.json gives {name} an empty description, so whether it is a rain, "
                     f"night or parking-lot scene is unknown (all false; intersection "
                     f"{'from the map' if nmap is not None else 'unknown, also false'}) — its memory cell is "
                     f"unknown; write its conditions into scene.description (e.g. 'Night, rain, ...')")
    try:
        scene = assemble_scene(token=scene_rec["token"], name=name, location=location,
                               description=scene_rec["description"], tags=tags,
                               timestamps_us=np.array(ts, dtype=np.int64), ego_x=xs, ego_y=ys,
                               ego_yaw=np.array(eyaw), tracks=raw_tracks,
                               stop_line_polygons=sl_polys, images=images, can_speed=can_speed,
                               ego=ego, params=params, path_ahead=ahead, source="nuscenes")
    except PathError as exc:
        raise SceneDataError(f"{name}: {exc}") from exc
    return dataclasses.replace(scene, data_notes=tuple(scene.data_notes) + tuple(notes)) if notes else scene


def _image_note(n_keyframes: int, no_keyframe: int, missing_files: int, n_cam: int,
                cam_dir: Path) -> str | None:
    """The data note of a scene with keyframes without a CAM_FRONT image, or None: ``no_keyframe``
    keyframes have no CAM_FRONT sample_data, ``missing_files`` of the ``n_cam`` listed files are
    not on disk. Worded like the authors' CSV loader's notes (``report.scene_notes``)."""
    k = no_keyframe + missing_files
    if k == 0:
        return None
    why = []
    if no_keyframe:
        why.append(f"{no_keyframe} not listed: sample_data.json has no CAM_FRONT keyframe there")
    if missing_files:
        why.append(f"{missing_files} of the {n_cam} listed files not under {cam_dir}: download the camera blobs "
                   f"(a set written by `vlmmpc synth --no-images` has none)")
    if k == n_keyframes:
        return (f"no camera image: CAM_FRONT files are missing at all {k} keyframes ({'; '.join(why)}); "
                f"images are None, so image-based controllers get no frame and E_t no description "
                f"(the MPC-only controllers are unaffected)")
    return (f"camera image missing at {k} of {n_keyframes} keyframes: CAM_FRONT files are missing there "
            f"({'; '.join(why)}); images are None there, so image-based controllers get no frame there")


def _map_layers(nmap, xs: np.ndarray, ys: np.ndarray) -> tuple[list, bool]:
    """Stop-line polygons ``(token, type, polygon)`` near the logged path, and whether the path
    crosses an intersection road segment."""
    from shapely.geometry import LineString

    pad = 60.0
    box = (xs.min() - pad, ys.min() - pad, xs.max() + pad, ys.max() + pad)
    recs = nmap.get_records_in_patch(box, ["stop_line", "road_segment"], mode="intersect")
    sl_polys = []
    for t_ in recs["stop_line"]:
        rec = nmap.get("stop_line", t_)
        sl_polys.append((t_, rec["stop_line_type"], nmap.extract_polygon(rec["polygon_token"])))
    logged = LineString(np.column_stack([xs, ys])) if len(xs) > 1 else None
    map_inter = False
    for t_ in recs["road_segment"]:
        rec = nmap.get("road_segment", t_)
        if rec.get("is_intersection") and logged is not None and logged.length > 0:
            if nmap.extract_polygon(rec["polygon_token"]).intersects(logged):
                map_inter = True
                break
    return sl_polys, map_inter


def load_scenes(dataroot: str | Path, version: str = "v1.0-mini", *,
                scene_names: Iterable[str] | None = None, params: SceneBuildParams | None = None,
                ego: EgoGeometry | None = None, use_can_bus: bool = True,
                cache_dir: str | Path | None = None, use_cache: bool = True, strict: bool = False,
                progress: Callable[[int, int, str], None] | None = None) -> SceneList:
    """Load scenes (all, or those named) in the order of ``scene.json``; the scenes skipped for
    bad data are listed in the result's ``skipped``.

    ``cache_dir`` defaults to :func:`~vlmmpc.data.cache.default_cache_dir`. ``progress(i, n,
    name)`` is called after each extracted scene. See the module docstring for errors.
    """
    dataroot = Path(dataroot)
    params = params or SceneBuildParams()
    ego = ego or EgoGeometry()
    check_layout(dataroot, version)
    wanted = list(scene_names) if scene_names is not None else None
    settings = {"params": asdict(params), "ego": asdict(ego), "can": use_can_bus,
                "loader": LOADER_VERSION}
    cache = SceneCache(Path(cache_dir) if cache_dir else default_cache_dir(),
                       dataset_key(dataroot, version, settings)) if use_cache else None
    cached_notes: dict[str, list[str]] = {}
    if cache is not None:
        index = cache.index()
        if index is not None:
            scenes = _from_index(cache, index, wanted, strict)
            if scenes is not None:
                return scenes
            cached_notes = {e["token"]: e.get("notes") or [] for e in index.get("scenes", [])}
    nusc = open_devkit(dataroot, version)
    all_names = [s["name"] for s in nusc.scene]
    if wanted is not None:
        unknown = [n for n in wanted if n not in all_names]
        if unknown:
            raise DatasetNotFoundError(f"{dataroot / version / 'scene.json'} has no scene(s) "
                                       f"{unknown}; available: {all_names[:12]}"
                                       f"{' …' if len(all_names) > 12 else ''}")
    maps, can = _Maps(dataroot), _CanBus(dataroot)
    out, entries, skipped = [], [], {}
    recs = [s for s in nusc.scene if wanted is None or s["name"] in wanted]
    tokens: dict[str, list[str]] = {}
    for rec in nusc.scene:
        tokens.setdefault(rec["name"], []).append(rec["token"])
    twice = [n for n in dict.fromkeys(r["name"] for r in recs) if len(tokens[n]) > 1]
    if twice:  # results, trajectories, the CAN-bus file and scenes.names are all by name
        raise TableError(f"{dataroot / version / 'scene.json'}: {len(twice)} scene name(s) name several scenes "
                         f"({', '.join(f'{n!r}: tokens {tokens[n]}' for n in twice[:3])}"
                         f"{' …' if len(twice) > 3 else ''}) — a run keys its results, trajectories and CAN-bus "
                         f"file by the scene's name, so one would overwrite the other; give each scene its own name")
    for i, rec in enumerate(recs):
        scene = cache.get(rec["token"]) if cache is not None else None
        if scene is not None:
            scene = _with_notes(scene, cached_notes.get(scene.token, []))
        if scene is None:
            try:
                scene = _extract(nusc, maps, can, rec, dataroot, params, ego, use_can_bus)
            except SceneDataError as exc:
                if strict:
                    raise
                warnings.warn(f"skipping {exc}", stacklevel=2)
                skipped[rec["name"]] = str(exc)
                if progress:
                    progress(i + 1, len(recs), rec["name"])
                continue
            if cache is not None:
                cache.put(scene)
        _warn_notes(scene)
        out.append(scene)
        entries.append({"token": scene.token, "name": scene.name, "notes": list(scene.data_notes)})
        if progress:
            progress(i + 1, len(recs), rec["name"])
    if cache is not None:
        old = cache.index() or {"scenes": [], "skipped": {}}
        known = {e["token"]: e for e in old["scenes"]}
        known.update({e["token"]: e for e in entries})
        order = [s["token"] for s in nusc.scene]
        old["skipped"].update(skipped)
        cache.write_index({"scenes": sorted(known.values(), key=lambda e: order.index(e["token"])),
                           "skipped": old["skipped"], "all_names": all_names})
    return SceneList(out, skipped)


def _from_index(cache: SceneCache, index: dict, wanted: list[str] | None,
                strict: bool) -> SceneList | None:
    """Scenes from the cache alone, or None when something must come from the devkit."""
    all_names = index.get("all_names")
    if all_names is None:
        return None
    names = wanted if wanted is not None else all_names
    by_name = {e["name"]: e for e in index["scenes"]}
    skipped = index.get("skipped", {})
    out = SceneList()
    for n in names:
        if n in skipped:
            if strict:
                raise SceneDataError(skipped[n])
            warnings.warn(f"skipping {skipped[n]}", stacklevel=3)
            out.skipped[n] = skipped[n]
            continue
        e = by_name.get(n)
        if e is None:
            return None
        sc = cache.get(e["token"])
        if sc is None:
            return None
        out.append(_with_notes(sc, e.get("notes") or []))
    for sc in out:  # warned only once the whole list came from the cache (else load_scenes does)
        _warn_notes(sc, stacklevel=4)
    return out


def _with_notes(scene: Scene, notes: list[str]) -> Scene:
    """``scene`` with the data notes the cache index kept for it (the .npz does not hold them)."""
    return dataclasses.replace(scene, data_notes=tuple(notes)) if notes else scene


def _warn_notes(scene: Scene, stacklevel: int = 3) -> None:
    """One warning per data note, naming the scene: the terminal hears it at every load."""
    for note in scene.data_notes:
        warnings.warn(f"{scene.name}: {note}", stacklevel=stacklevel)

"""Loader for the VLM-MPC authors' prepared scenes (``vehs_trj2.csv`` + ``cam_front/``).

The paper's authors published a few real nuScenes scenes as CSV files (see
``shared/data/authors-example-scenes/README.md``; nuScenes data, CC BY-NC-SA 4.0). A scene folder
holds

- ``vehs_trj2.csv`` with columns ``vehicle_id`` (``"ego_vehicle"`` or an instance token),
  ``timestamp`` (s, float; the real keyframe time), ``t`` (``timestamp`` rounded to 0.5 s — never
  used here), ``x``, ``y`` (global frame, m; the ego row is the rear-axle pose, other rows the box
  centre), ``delta_x``/``delta_y`` (forward/left offset in the ego frame), ``front_vehicle`` (1 =
  the authors' chosen preceding vehicle), ``stop_line_token`` and ``stop_line_need_stop`` (ego
  rows only);
- ``cam_front/frame_NN.jpg``, the CAM_FRONT image of keyframe ``NN`` (only the first 40 exist),
  or a single ``cam_front_data.png`` (the authors' own image file), then used for every keyframe.

The CSV carries no scene description, so a scene's tags (rain, night, intersection, parking lot),
location and description come from a user-editable **tags table** (:func:`read_tags_table`): a
CSV with the columns ``token, rain, night, intersection, parking_lot, location, description``, by
default ``scenes.csv`` beside the scene folders, or the file ``scenes.tags_table`` names. A scene
without a row is loaded *untagged* (every tag false) and reported, never silently.

:func:`load_authors_scene` reduces this to raw ego poses, object tracks and stop-line entries and
hands them to the shared assembler :func:`vlmmpc.data.scene_build.assemble_scene`, so the Frenet
projection, the speed estimate, the preceding-vehicle rule and the stop-line binding rule are the
same as for nuScenes. The authors' own choices (their ``front_vehicle`` flags and
``stop_line_need_stop``) are *not* used to build the scene; they are exposed by
:func:`authors_front_vehicle_flags` and :func:`authors_stop_lines` for comparison, and the
flagged front vehicle's position is carried as :attr:`Scene.authors_front_xy` so that the
logged drive's ``pet_paper`` in ``vlmmpc run`` is the authors' own number (SPEC §7).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from vlmmpc.data.errors import DataError, DatasetNotFoundError
from vlmmpc.data.frenet import build_path
from vlmmpc.data.scene_build import RawStopLine, RawTrack, SceneBuildParams, assemble_scene
from vlmmpc.metrics import pet_paper
from vlmmpc.types import EgoGeometry, Scene, SceneTags

__all__ = [
    "AuthorsSceneError",
    "AuthorsSceneMeta",
    "CSV_NAME",
    "EGO_ID",
    "SINGLE_IMAGE",
    "STOP_LINE_TYPE_UNKNOWN",
    "TAGS_TABLE",
    "TAGS_TABLE_COLUMNS",
    "authors_front_vehicle_flags",
    "authors_pet_paper_arrays",
    "authors_stop_lines",
    "find_authors_folders",
    "load_authors_dir",
    "load_authors_scene",
    "pet_paper_from_authors_csv",
    "read_tags_table",
]

CSV_NAME = "vehs_trj2.csv"
EGO_ID = "ego_vehicle"
IMAGE_DIR = "cam_front"
#: The authors' own single camera image of a scene, used for every keyframe when there are no
#: per-keyframe frames in ``cam_front/``.
SINGLE_IMAGE = "cam_front_data.png"
#: Default name of the tags table beside the scene folders.
TAGS_TABLE = "scenes.csv"
#: Columns of the tags table: ``token`` and the four tags are required, the rest optional.
TAGS_TABLE_COLUMNS = ("token", "rain", "night", "intersection", "parking_lot", "location", "description")
_TAG_COLUMNS = ("rain", "night", "intersection", "parking_lot")
_TRUE = {"1", "true", "yes", "y", "t"}
_FALSE = {"0", "false", "no", "n", "f"}
#: The authors' CSV does not carry the stop-line type of the map layer.
STOP_LINE_TYPE_UNKNOWN = "UNKNOWN"
#: Category of every non-ego track: the authors' CSV only holds vehicles, without a class.
OBJECT_CATEGORY = "vehicle.car"
#: Object rows are matched to the ego keyframe with the same timestamp within this tolerance, s.
TIMESTAMP_TOL = 1e-3

_BASE_COLUMNS = ("vehicle_id", "timestamp", "x", "y")
_LOADER_COLUMNS = _BASE_COLUMNS + ("stop_line_token",)


class AuthorsSceneError(DataError):
    """An authors' scene folder or its ``vehs_trj2.csv`` is missing or malformed."""


# --------------------------------------------------------------------------------------------
# reading and validation



#: the data note an untagged scene carries (first word): its tags are unknown, not all false
UNTAGGED_NOTE = "untagged"


def is_untagged(scene) -> bool:
    """Whether ``scene`` was loaded without tags (no row in the tags table): its memory cell is
    unknown — it must not count as a clear-day, non-intersection scene (SPEC §1)."""
    return any(str(n).startswith(UNTAGGED_NOTE + ":") for n in getattr(scene, "data_notes", ()))

def _csv_path(folder: str | Path) -> tuple[Path, Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise AuthorsSceneError(
            f"authors' scene folder {folder} does not exist or is not a directory; pass the "
            f"folder that holds {CSV_NAME} and cam_front/ (e.g. "
            f"shared/data/authors-example-scenes/<scene token>)")
    csv = folder / CSV_NAME
    if not csv.is_file():
        raise AuthorsSceneError(
            f"{csv} not found: an authors' scene folder must contain {CSV_NAME} (the file with "
            f"delta_x/front_vehicle/stop_line columns, not vehs_trj.csv)")
    return folder, csv


def _read_csv(folder: str | Path, required: tuple[str, ...]) -> tuple[Path, Path, pd.DataFrame]:
    folder, csv = _csv_path(folder)
    try:
        df = pd.read_csv(csv, dtype={"vehicle_id": str, "stop_line_token": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise AuthorsSceneError(f"{csv} cannot be read as CSV ({exc}); re-export it from the "
                                f"authors' data") from exc
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise AuthorsSceneError(
            f"{csv} lacks column(s) {missing}; it has {list(df.columns)}. Expected the authors' "
            f"vehs_trj2.csv layout (vehicle_id, timestamp, t, x, y, delta_x, delta_y, "
            f"front_vehicle, stop_line_token, stop_line_need_stop)")
    for col in ("timestamp", "x", "y"):
        try:
            df[col] = pd.to_numeric(df[col]).astype(float)
        except (ValueError, TypeError) as exc:
            raise AuthorsSceneError(f"{csv}: column {col!r} is not numeric ({exc})") from exc
    if df["vehicle_id"].isna().any():
        rows = (np.flatnonzero(df["vehicle_id"].isna().to_numpy()) + 2).tolist()
        raise AuthorsSceneError(f"{csv}: empty vehicle_id at line(s) {rows[:10]}")
    if not np.isfinite(df["timestamp"].to_numpy()).all():
        rows = (np.flatnonzero(~np.isfinite(df["timestamp"].to_numpy())) + 2).tolist()
        raise AuthorsSceneError(f"{csv}: NaN/empty timestamp at line(s) {rows[:10]}")
    return folder, csv, df


def _ego_rows(df: pd.DataFrame, csv: Path) -> pd.DataFrame:
    ego = df[df["vehicle_id"] == EGO_ID].sort_values("timestamp", kind="stable")
    ego = ego.reset_index(drop=True)
    if ego.empty:
        raise AuthorsSceneError(f"{csv} has no rows with vehicle_id == {EGO_ID!r}; the ego "
                                f"trajectory is required")
    bad = ~(np.isfinite(ego["x"].to_numpy()) & np.isfinite(ego["y"].to_numpy()))
    if bad.any():
        ts = ego.loc[bad, "timestamp"].tolist()
        raise AuthorsSceneError(f"{csv}: ego x/y is NaN at timestamp(s) {ts[:10]}; fix or drop "
                                f"those ego rows (the ego path needs every keyframe pose)")
    dup = ego["timestamp"].duplicated()
    if dup.any():
        ts = ego.loc[dup, "timestamp"].tolist()
        raise AuthorsSceneError(f"{csv}: duplicate ego timestamps {ts[:10]}; each keyframe must "
                                f"have one ego row")
    _check_seconds(ego["timestamp"].to_numpy(dtype=float), csv)
    return ego


#: the spacing of the ego keyframes (s) a scene in seconds can have: nuScenes keyframes are
#: ≈ 0.5 s apart; a median outside this range is another unit
KEYFRAME_SPACING_S = (0.05, 5.0)


def _check_seconds(ts: np.ndarray, csv: Path) -> None:
    """The ego ``timestamp`` column must be in seconds (the authors' scripts divide nuScenes' µs
    by 1e6): in µs the times overflowed to one value (duration 0) and the run failed far away; in
    ms or relative µs every speed came out 1000× too small, PET 1000× too large, silently."""
    if len(ts) < 2:
        return
    step = float(np.median(np.diff(np.sort(ts))))
    lo, hi = KEYFRAME_SPACING_S
    if not (lo <= step <= hi) or float(np.max(np.abs(ts))) > 1e11:
        unit = "µs" if step > 1e4 else "ms" if step > 50 else "another unit"
        raise AuthorsSceneError(
            f"{csv}: the ego rows' timestamp column is not in seconds: its keyframes are a median "
            f"{step:g} apart (≈ 0.5 s expected for nuScenes keyframes; this looks like {unit}) — "
            f"write timestamp in seconds (nuScenes µs / 1e6), as the authors' scripts do")


def _timestamps_us(ts: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(ts, dtype=float) * 1e6).astype(np.int64)


def _keyframe_index(ego_ts: np.ndarray, ts: np.ndarray, csv: Path) -> np.ndarray:
    """Index of the ego keyframe with the same timestamp (within ``TIMESTAMP_TOL``)."""
    if len(ego_ts) > 1:
        pos = np.clip(np.searchsorted(ego_ts, ts), 1, len(ego_ts) - 1)
        nearer_left = np.abs(ts - ego_ts[pos - 1]) <= np.abs(ts - ego_ts[pos])
        pos = np.where(nearer_left, pos - 1, pos)
    else:
        pos = np.zeros(len(ts), dtype=int)
    off = np.abs(ego_ts[pos] - ts)
    if (off > TIMESTAMP_TOL).any():
        bad = np.unique(ts[off > TIMESTAMP_TOL])
        raise AuthorsSceneError(
            f"{csv}: object rows at timestamp(s) {bad[:5].tolist()} match no ego keyframe "
            f"(tolerance {TIMESTAMP_TOL} s); every object row must share an ego row's timestamp")
    return pos


# --------------------------------------------------------------------------------------------
# the tags table


@dataclass(frozen=True)
class AuthorsSceneMeta:
    """One row of the tags table: the scene's tags, location and description."""

    token: str
    tags: SceneTags
    location: str = ""
    description: str = ""


def _parse_bool(value, *, path: Path, line: int, column: str) -> bool:
    text = "" if value is None or (isinstance(value, float) and np.isnan(value)) else str(value).strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise AuthorsSceneError(f"{path}, line {line}: column {column!r} must be 1/0 (or true/false, yes/no), "
                            f"got {value!r}" + (" (empty: write 0 for no)" if text == "" else ""))


def read_tags_table(path: str | Path) -> dict[str, AuthorsSceneMeta]:
    """The tags table of authors' scenes: scene token → :class:`AuthorsSceneMeta`.

    A CSV file (UTF-8, header row, one row per scene) with the columns

    - ``token`` (required): the scene folder name (the nuScenes scene token);
    - ``rain``, ``night``, ``intersection``, ``parking_lot`` (required): ``1``/``0`` (also
      ``true``/``false``, ``yes``/``no``); an empty cell is an error, not a silent "no";
    - ``location``, ``description`` (optional): free text (quote it when it holds a comma).

    ``(rain, night, intersection)`` is the scene's scenario cell (the memory lookup and the
    paper's tables). Other columns are an error (a misspelt tag would otherwise be ignored);
    so are duplicate tokens. Raises :class:`AuthorsSceneError` naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise AuthorsSceneError(f"tags table {path} not found; write a CSV with the columns "
                                f"{', '.join(TAGS_TABLE_COLUMNS)} (see data/README.md)")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise AuthorsSceneError(f"tags table {path} cannot be read as CSV ({exc})") from exc
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in ("token", *_TAG_COLUMNS) if c not in df.columns]
    unknown = [c for c in df.columns if c not in TAGS_TABLE_COLUMNS]
    if missing or unknown:
        raise AuthorsSceneError(
            f"tags table {path}: " + "; ".join(
                ([f"missing column(s) {missing}"] if missing else [])
                + ([f"unknown column(s) {unknown}"] if unknown else []))
            + f". Expected the columns {', '.join(TAGS_TABLE_COLUMNS)} (location and description optional)")
    out: dict[str, AuthorsSceneMeta] = {}
    for i, rec in enumerate(df.to_dict("records")):
        line = i + 2  # the header is line 1
        token = str(rec["token"]).strip()
        if not token:
            raise AuthorsSceneError(f"{path}, line {line}: empty token")
        if token in out:
            raise AuthorsSceneError(f"{path}, line {line}: token {token} appears twice")
        flags = {c: _parse_bool(rec[c], path=path, line=line, column=c) for c in _TAG_COLUMNS}
        out[token] = AuthorsSceneMeta(token=token, tags=SceneTags(**flags),
                                      location=str(rec.get("location", "")).strip(),
                                      description=str(rec.get("description", "")).strip())
    return out


def find_authors_folders(root: str | Path) -> list[Path]:
    """The authors' scene folders under ``root`` (every sub-folder holding ``vehs_trj2.csv``,
    sorted), or ``[root]`` when ``root`` is one itself; empty when there is none."""
    root = Path(root)
    if (root / CSV_NAME).is_file():
        return [root]
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if (p / CSV_NAME).is_file())


def load_authors_dir(root: str | Path, *, tags_table: str | Path | None = None,
                     names: list[str] | tuple[str, ...] = (), ego: EgoGeometry | None = None,
                     params: SceneBuildParams | None = None) -> list[Scene]:
    """Every authors' scene folder under ``root`` (or ``root`` itself if it is one).

    Tags, location and description come from the tags table (:func:`read_tags_table`):
    ``tags_table`` when given (it must exist), else ``scenes.csv`` beside the scene folders
    (in ``root``; for a single scene folder, in it or its parent) when there is one. A scene
    without a row in it — or with no table at all — is loaded **untagged** (every tag false, so
    the memory cell (0, 0, 0)): a warning says so and the scene's ``data_notes`` carry it into
    the run's manifest and report. ``names``: folder names to keep (all if empty).
    Raises :class:`~vlmmpc.data.errors.DatasetNotFoundError` when ``root`` holds no scene folder.
    """
    root = Path(root)
    folders = find_authors_folders(root)
    if not folders:
        raise DatasetNotFoundError(f"{root} holds no authors' scene folder (a folder with "
                                   f"{CSV_NAME}) — point scenes.dataroot at "
                                   f"shared/data/authors-example-scenes or one scene in it")
    if folders != [root]:  # sub-folders that look like scenes but lack the trajectory file
        lacking = sorted(p.name for p in root.iterdir() if p.is_dir() and not (p / CSV_NAME).is_file()
                         and (any((p / n).exists() for n in ("vehs_trj.csv", "best_MPC_parameter.csv", "cam_front"))))
        if lacking and not names or any(n in lacking for n in names):
            shown = [n for n in lacking if not names or n in names]
            warnings.warn(f"authors' scene folder(s) {', '.join(shown[:5])}{' …' if len(shown) > 5 else ''} under "
                          f"{root} have no {CSV_NAME} (the trajectories the loader reads): not loaded", stacklevel=2)
    if tags_table is not None:
        table_path: Path | None = Path(tags_table)
    else:
        beside = [root / TAGS_TABLE] + ([root.parent / TAGS_TABLE] if folders == [root] else [])
        table_path = next((p for p in beside if p.is_file()), None)
    table = read_tags_table(table_path) if table_path is not None else {}
    out = []
    for f in folders:
        if names and f.name not in names:
            continue
        meta = table.get(f.name)
        notes: list[str] = []
        if meta is None:
            where = (f"no row for it in the tags table {table_path}" if table_path is not None else
                     f"no tags table (put a {TAGS_TABLE} beside the scene folders or set scenes.tags_table)")
            note = (f"{UNTAGGED_NOTE}: {where}; its tags are all false (memory cell rain=0, night=0, "
                    f"intersection=0)")
            warnings.warn(f"authors' scene {f.name}: {note}", stacklevel=2)
            notes.append(note)
            meta = AuthorsSceneMeta(token=f.name, tags=SceneTags())
        scene = load_authors_scene(f, tags=meta.tags, description=meta.description, location=meta.location,
                                   ego=ego, params=params)
        if notes:
            scene = dataclasses.replace(scene, data_notes=tuple(notes) + scene.data_notes)
        out.append(scene)
    unmatched = sorted(set(table) - {f.name for f in folders})
    if unmatched and not names:
        warnings.warn(f"the tags table {table_path} lists scene(s) {', '.join(unmatched[:5])}"
                      f"{' …' if len(unmatched) > 5 else ''} that are no scene folder under {root}", stacklevel=2)
    return out


# --------------------------------------------------------------------------------------------
# the scene


def load_authors_scene(folder: str | Path, *, tags: SceneTags | None = None,
                       description: str = "", location: str = "",
                       ego: EgoGeometry | None = None, params: SceneBuildParams | None = None,
                       vehicle_length: float = 4.5, vehicle_width: float = 1.9) -> Scene:
    """Load one authors' scene folder as a :class:`~vlmmpc.types.Scene`.

    The scene token and name are the folder name; ``source`` is ``"authors_csv"``. Keyframes are
    the ego rows in ``timestamp`` order (the real timestamps, converted to int µs; the rounded
    ``t`` column is never used). The ego yaw is not in the CSV, so the path heading is used; there
    is no CAN bus, so ego speed/acceleration come from the Savitzky–Golay fit of s(t)
    (``speed_source == "savgol"``).

    **Objects.** Every non-ego ``vehicle_id`` is a track of category ``"vehicle.car"`` (the CSV
    only holds vehicles, without a class). The CSV carries **no object sizes**, so every object
    gets ``vehicle_length`` × ``vehicle_width`` (default 4.5 m × 1.9 m); bumper gaps are therefore
    approximate (a truck's true half-length is not known). Each object row is matched to the ego
    keyframe with the same ``timestamp``; its scene time is that timestamp minus the first ego
    timestamp. Object rows with NaN x/y are dropped with a warning; the object yaw is derived
    from its motion by the assembler. The scene's ``leader_tokens``/``leader_gap`` come from the
    assembler's corridor rule (SPEC §1), not from the authors' ``front_vehicle`` flags (their rule
    is a ±2 m band around the rear axle; see :func:`authors_front_vehicle_flags`).

    **Stop lines.** An ego row carries ``stop_line_token`` when the ego pose (rear axle) was inside
    that stop-line polygon. The polygon itself is not in the CSV, so its entry edge along the path
    is bracketed: if ``k`` is the first keyframe with the token, the rear axle was inside at
    ``s_k`` and outside at ``s_{k-1}``, so the entry edge lies in ``(s_{k-1}, s_k]`` (a polygon
    crossed once). ``s`` is the midpoint of that bracket — the estimate with the smallest
    worst-case error, half a keyframe of travel (≈1 m at 4 m/s), within the assembler's
    ``overshoot`` tolerance, so a driver who stopped with the front bumper at the line still makes
    it bind. (The lower bound would push the line up to a full keyframe of travel before the true
    edge and can un-bind such a stop; the upper bound places it past the true edge.) If the ego is
    inside at the first keyframe, ``s = s_0``. The type is ``"UNKNOWN"`` because the CSV does not
    carry it. Binding is decided by the assembler's rule from the logged ego stop, not by the
    authors' ``stop_line_need_stop`` flag (compare with :func:`authors_stop_lines`).

    **Images.** ``cam_front/frame_NN.jpg`` (``NN`` = keyframe index, two digits) where the file
    exists; else the folder's single ``cam_front_data.png`` (the authors' own image file) when it
    has one — with no ``cam_front/`` frames at all it is then the image of every call; else
    ``None``. Each such case is warned about and recorded in ``Scene.data_notes`` (a scene with
    no image at all is reported, never silently given to a "VLM" without one).

    **The authors' front vehicle.** ``Scene.authors_front_xy`` holds the centre of the vehicle
    flagged ``front_vehicle == 1`` at each keyframe (the nearest to the ego where several are
    flagged; NaN where none; ``None`` when the CSV has no ``front_vehicle`` column): the input of
    their "PET", so the logged drive's ``pet_paper`` reproduces their number.

    Raises :class:`AuthorsSceneError` for a missing folder/CSV, missing columns, no ego rows,
    NaN ego positions, duplicate ego timestamps or object rows that match no keyframe.
    """
    folder, csv, df = _read_csv(folder, _LOADER_COLUMNS)
    ego_df = _ego_rows(df, csv)
    ego_geom = ego or EgoGeometry()
    ego_ts = ego_df["timestamp"].to_numpy(dtype=float)
    ts_us = _timestamps_us(ego_ts)
    t_scene = (ts_us - ts_us[0]) / 1e6
    ex = ego_df["x"].to_numpy(dtype=float)
    ey = ego_df["y"].to_numpy(dtype=float)

    # objects
    obj = df[df["vehicle_id"] != EGO_ID]
    finite = np.isfinite(obj["x"].to_numpy()) & np.isfinite(obj["y"].to_numpy())
    if not finite.all():
        warnings.warn(f"{csv}: dropped {int((~finite).sum())} object row(s) with NaN x/y",
                      stacklevel=2)
        obj = obj[finite]
    tracks: list[RawTrack] = []
    if len(obj):
        kf = _keyframe_index(ego_ts, obj["timestamp"].to_numpy(dtype=float), csv)
        obj = obj.assign(_kf=kf)
        dup = obj.duplicated(["vehicle_id", "_kf"])
        if dup.any():
            ids = obj.loc[dup, "vehicle_id"].unique().tolist()
            raise AuthorsSceneError(f"{csv}: vehicle(s) {ids[:5]} have two rows at the same "
                                    f"keyframe; each object may appear once per keyframe")
        for vid, g in obj.groupby("vehicle_id", sort=False):
            g = g.sort_values("_kf")
            tracks.append(RawTrack(instance_token=str(vid), category=OBJECT_CATEGORY,
                                   length=float(vehicle_length), width=float(vehicle_width),
                                   t=t_scene[g["_kf"].to_numpy()], x=g["x"].to_numpy(dtype=float),
                                   y=g["y"].to_numpy(dtype=float)))

    images, image_notes = _images(folder, len(ego_df))

    # stop lines: entry edge bracketed by the rear-axle poses (same path as the assembler)
    es = _ego_s(ex, ey)
    first_inside = _inside_runs(ego_df)
    stop_lines = _stop_line_entries(first_inside, es, ego_geom.rear_axle_to_front)

    # the heading of an ego that never moves cannot come from its poses: the objects' forward /
    # left offsets (delta_x, delta_y) give it (the path pointed east before, losing the car ahead)
    notes: list[str] = []
    yaw = None
    if len(ex) and float(np.max(np.hypot(ex - ex[0], ey - ey[0]))) < 0.5:
        yaw = _implied_yaw(obj, ex, ey, ego_ts, csv)
        if yaw is None:
            notes.append("the ego never moves and no object row has delta_x/delta_y to give its heading: "
                         "the path is taken to point east (heading 0), so objects may be misplaced")

    def build(raw_sl: list[RawStopLine]) -> Scene:
        return assemble_scene(token=folder.name, name=folder.name, location=location,
                              description=description, tags=tags or SceneTags(),
                              timestamps_us=ts_us, ego_x=ex, ego_y=ey, ego_yaw=yaw,
                              tracks=tracks, stop_lines=raw_sl, images=images, ego=ego_geom,
                              params=params, source="authors_csv")

    scene = build(stop_lines)
    if stop_lines and not np.allclose(scene.ego_s, es, atol=1e-6):
        # the assembler built its path differently from build_path(x, y): recompute the entries
        # in its own frame so that s is consistent with scene.path
        scene = build(_stop_line_entries(first_inside, scene.ego_s, ego_geom.rear_axle_to_front))
    front_xy = (_front_vehicle_xy(df, ego_df, csv) if "front_vehicle" in df.columns else None)
    for note in notes + image_notes:
        warnings.warn(f"authors' scene {folder.name}: {note}", stacklevel=2)
    return dataclasses.replace(scene, authors_front_xy=front_xy,
                               data_notes=scene.data_notes + tuple(notes) + tuple(image_notes))


def _implied_yaw(obj: pd.DataFrame, ex: np.ndarray, ey: np.ndarray, ego_ts: np.ndarray,
                 csv: Path) -> np.ndarray | None:
    """The ego heading per keyframe (rad) implied by the object rows: the bearing of each object
    from the ego minus the bearing of its (delta_x forward, delta_y left) offset, averaged on the
    circle per keyframe (the scene's mean where a keyframe has none); None without usable rows.
    On the authors' two real scenes it agrees with the path heading within 0.3–0.6° (median)."""
    if not {"delta_x", "delta_y"} <= set(obj.columns) or not len(obj):
        return None
    dx = pd.to_numeric(obj["delta_x"], errors="coerce").to_numpy(dtype=float)
    dy = pd.to_numeric(obj["delta_y"], errors="coerce").to_numpy(dtype=float)
    ok = np.isfinite(dx) & np.isfinite(dy) & (np.hypot(dx, dy) > 1.0)
    if not ok.any():
        return None
    kf = _keyframe_index(ego_ts, obj["timestamp"].to_numpy(dtype=float)[ok], csv)
    ang = (np.arctan2(obj["y"].to_numpy(dtype=float)[ok] - ey[kf], obj["x"].to_numpy(dtype=float)[ok] - ex[kf])
           - np.arctan2(dy[ok], dx[ok]))
    c = np.bincount(kf, np.cos(ang), minlength=len(ex))
    s_ = np.bincount(kf, np.sin(ang), minlength=len(ex))
    mean = math.atan2(float(s_.sum()), float(c.sum()))
    has = np.bincount(kf, minlength=len(ex)) > 0
    return np.where(has, np.arctan2(s_, c), mean)


def _images(folder: Path, n: int) -> tuple[list[str | None], list[str]]:
    """Per-keyframe image files and the notes to report: ``cam_front/frame_NN.jpg`` where it
    exists; a keyframe without one gets the single ``cam_front_data.png`` when the folder has
    it; a scene with no image at all, or with one image for every keyframe, is noted."""
    img_dir = folder / IMAGE_DIR
    frames = [img_dir / f"frame_{i:02d}.jpg" for i in range(n)]
    have = [p.is_file() for p in frames]
    single = folder / SINGLE_IMAGE
    images: list[str | None] = [str(p) if ok else None for p, ok in zip(frames, have)]
    notes: list[str] = []
    if not all(have) and single.is_file():
        images = [im if im is not None else str(single) for im in images]
        if not any(have):
            notes.append(f"one camera image ({SINGLE_IMAGE}) is used for every keyframe: the "
                         f"upper layer sees the same frame at every call")
        else:
            notes.append(f"{SINGLE_IMAGE} stands in for the {n - sum(have)} of {n} keyframes "
                         f"without a {IMAGE_DIR}/frame_NN.jpg")
    elif not any(have):
        notes.append(f"no camera image (neither {IMAGE_DIR}/frame_NN.jpg nor {SINGLE_IMAGE}): "
                     f"image-based controllers get no frame and E_t no description")
    elif not all(have):
        notes.append(f"no camera image for {n - sum(have)} of {n} keyframes "
                     f"(no {IMAGE_DIR}/frame_NN.jpg there)")
    return images, notes


def _front_vehicle_xy(df: pd.DataFrame, ego_df: pd.DataFrame, csv: Path) -> np.ndarray:
    """Centre of the authors' flagged front vehicle per ego keyframe, (T, 2), NaN where none
    (the nearest to the ego where several are flagged), as :func:`authors_pet_paper_arrays`."""
    ego_xy = ego_df[["x", "y"]].to_numpy(dtype=float)
    ego_ts = ego_df["timestamp"].to_numpy(dtype=float)
    lead_xy = np.full_like(ego_xy, np.nan)
    flag = pd.to_numeric(df["front_vehicle"], errors="coerce").fillna(0).to_numpy() == 1
    f = df[flag & (df["vehicle_id"] != EGO_ID).to_numpy()]
    if not len(f):
        return lead_xy
    kf = _keyframe_index(ego_ts, f["timestamp"].to_numpy(dtype=float), csv)
    best = np.full(len(ego_xy), np.inf)
    for k, x, y in zip(kf, f["x"].to_numpy(dtype=float), f["y"].to_numpy(dtype=float)):
        dist = float(np.hypot(x - ego_xy[k, 0], y - ego_xy[k, 1]))
        if np.isfinite(dist) and dist < best[k]:
            best[k] = dist
            lead_xy[k] = (x, y)
    return lead_xy


def _ego_s(ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
    path = build_path(ex, ey, None)
    s, _ = path.project(np.column_stack([ex, ey]))
    return s


def _first_inside(ego_df: pd.DataFrame) -> dict[str, int]:
    """First keyframe index at which each stop-line token appears on an ego row."""
    out: dict[str, int] = {}
    for i, tok in enumerate(ego_df["stop_line_token"].tolist()):
        if isinstance(tok, str) and tok.strip() and tok not in out:
            out[tok] = i
    return out


def _inside_runs(ego_df: pd.DataFrame) -> dict[str, tuple[int, int]]:
    """Per stop-line token, the first keyframe on an ego row and the last one of that first
    stretch of consecutive rows (the pose inside the polygon)."""
    toks = ego_df["stop_line_token"].tolist()
    out: dict[str, tuple[int, int]] = {}
    for tok, k in _first_inside(ego_df).items():
        j = k
        while j + 1 < len(toks) and toks[j + 1] == tok:
            j += 1
        out[tok] = (k, j)
    return out


def _stop_line_entries(runs: dict[str, tuple[int, int]], es: np.ndarray,
                       open_end: float = EgoGeometry().rear_axle_to_front) -> list[RawStopLine]:
    """Entry and exit edges bracketed by the poses (midpoints of the keyframes either side). A
    polygon the rear axle is still inside at the last keyframe has no known exit edge: it is
    put ``open_end`` (m, the rear axle to front bumper) past that pose, so a driver still
    waiting there at the end of the scene stopped *at* the line and it binds (a lower bound on
    the edge, the rear axle's own position, made every stopped front bumper look past it)."""
    out = []
    for tok, (k, j) in runs.items():
        s_entry = float(es[k]) if k == 0 else 0.5 * float(es[k - 1] + es[k])
        s_exit = float(es[j]) + open_end if j + 1 >= len(es) else 0.5 * float(es[j] + es[j + 1])
        out.append(RawStopLine(token=tok, stop_line_type=STOP_LINE_TYPE_UNKNOWN, s=s_entry, s_exit=s_exit))
    return out


# --------------------------------------------------------------------------------------------
# the authors' own choices, for comparison


def authors_front_vehicle_flags(folder: str | Path) -> pd.DataFrame:
    """The authors' chosen preceding vehicles: the rows of ``vehs_trj2.csv`` with
    ``front_vehicle == 1``.

    Columns: ``timestamp`` (s, the CSV value), ``vehicle_id``, and for convenience ``keyframe``
    (index of the ego keyframe), ``t`` (scene time, s, from the real timestamps), ``x``, ``y``
    (global box centre, m), ``delta_x``/``delta_y`` (the authors' forward/left offset from the ego
    rear axle, m, where the CSV has them). Sorted by timestamp; several rows may share a keyframe.
    """
    folder, csv, df = _read_csv(folder, _BASE_COLUMNS + ("front_vehicle",))
    ego_df = _ego_rows(df, csv)
    ego_ts = ego_df["timestamp"].to_numpy(dtype=float)
    flag = pd.to_numeric(df["front_vehicle"], errors="coerce").fillna(0).to_numpy() == 1
    f = df[flag & (df["vehicle_id"] != EGO_ID).to_numpy()].sort_values("timestamp", kind="stable")
    kf = _keyframe_index(ego_ts, f["timestamp"].to_numpy(dtype=float), csv) if len(f) else \
        np.zeros(0, dtype=int)
    ts_us = _timestamps_us(ego_ts)
    out = pd.DataFrame({
        "timestamp": f["timestamp"].to_numpy(dtype=float),
        "vehicle_id": f["vehicle_id"].astype(str).to_numpy(),
        "keyframe": kf.astype(int),
        "t": (ts_us[kf] - ts_us[0]) / 1e6,
        "x": f["x"].to_numpy(dtype=float),
        "y": f["y"].to_numpy(dtype=float),
    })
    for col in ("delta_x", "delta_y"):
        if col in f.columns:
            out[col] = pd.to_numeric(f[col], errors="coerce").to_numpy(dtype=float)
    return out


def authors_stop_lines(folder: str | Path) -> pd.DataFrame:
    """The stop lines the authors recorded on ego rows, with their ``stop_line_need_stop`` flag.

    One row per token, in order of first appearance. Columns: ``token``, ``need_stop`` (the
    authors' flag at the first keyframe inside, as float; NaN where absent), ``first_keyframe``,
    ``last_keyframe`` (indices of the ego keyframes whose pose was inside), ``first_t`` (scene
    time, s). Compare ``need_stop`` with :attr:`vlmmpc.types.StopLine.binds` of the loaded scene,
    which comes from the logged ego stop instead.
    """
    folder, csv, df = _read_csv(folder, _LOADER_COLUMNS)
    ego_df = _ego_rows(df, csv)
    ts_us = _timestamps_us(ego_df["timestamp"].to_numpy(dtype=float))
    need = (pd.to_numeric(ego_df["stop_line_need_stop"], errors="coerce").to_numpy(dtype=float)
            if "stop_line_need_stop" in ego_df.columns else np.full(len(ego_df), np.nan))
    rows = []
    toks = ego_df["stop_line_token"].tolist()
    for tok, k in _first_inside(ego_df).items():
        idx = [i for i, x in enumerate(toks) if x == tok]
        rows.append({"token": tok, "need_stop": float(need[k]), "first_keyframe": k,
                     "last_keyframe": idx[-1], "first_t": (ts_us[k] - ts_us[0]) / 1e6})
    return pd.DataFrame(rows, columns=["token", "need_stop", "first_keyframe", "last_keyframe",
                                       "first_t"])


def authors_pet_paper_arrays(folder: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, ego_xy, lead_xy)`` for :func:`vlmmpc.metrics.pet_paper` from the authors' flags.

    ``t``: scene time of the ego keyframes (real timestamps), (T,). ``ego_xy``: ego rear-axle
    positions, (T, 2). ``lead_xy``: centre of the authors' flagged front vehicle at that keyframe
    (matched by ``timestamp``; the nearest to the ego where several are flagged), NaN where none.
    """
    folder, csv, df = _read_csv(folder, _BASE_COLUMNS + ("front_vehicle",))
    ego_df = _ego_rows(df, csv)
    ts_us = _timestamps_us(ego_df["timestamp"].to_numpy(dtype=float))
    t = (ts_us - ts_us[0]) / 1e6
    ego_xy = ego_df[["x", "y"]].to_numpy(dtype=float)
    return t, ego_xy, _front_vehicle_xy(df, ego_df, csv)


def pet_paper_from_authors_csv(folder: str | Path, *, nominal_dt: float | None = 0.5) -> float:
    """The authors' "PET" (centre time-headway, see :func:`vlmmpc.metrics.pet_paper`) of the
    logged trajectory in an authors' scene folder, with the authors' own front-vehicle flags."""
    t, ego_xy, lead_xy = authors_pet_paper_arrays(folder)
    return pet_paper(t, ego_xy, lead_xy, nominal_dt=nominal_dt)

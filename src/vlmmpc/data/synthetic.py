"""A synthetic dataset in the exact nuScenes on-disk format (SPEC §1).

``generate(out)`` writes ``out/<version>/*.json`` (all 13 tables), ``out/maps/<token>.png``,
``out/maps/expansion/<location>.json`` (map expansion version "1.3", all 19 top-level keys),
``out/can_bus/scene-XXXX_<message>.json`` and ``out/samples/CAM_FRONT/*.jpg`` (1600×900), which
the real ``nuscenes-devkit`` loads like the real data. The ego of each scene is driven by the
known car-following law of :mod:`vlmmpc.data.scenarios`; what the generator knows (law
parameters, per-keyframe leader and gap, stop lines and their release) is written to
``out/synthetic_ground_truth.json`` so that the data layer and the calibration can be checked.

What is *not* synthesised: LIDAR/RADAR files and the other five cameras (their
``sample_data`` rows are not written either; only ``LIDAR_TOP`` poses and ``CAM_FRONT`` frames
exist), sweeps, and the semantic-prior map PNG is a small placeholder (the devkit only checks
that it exists; use the map expansion). Output is byte-identical for a given seed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from vlmmpc.data.scenarios import (CROSS_ARM, MOVING_LEADER, ObjectScript, Scenario, SceneSpec,
                                   SynthMix, cell_law, drive, plan_scenes)
from vlmmpc.fileio import atomic_write_text
from vlmmpc.types import EgoGeometry

LOCATIONS = ["singapore-onenorth", "boston-seaport", "singapore-queenstown",
             "singapore-hollandvillage"]
MAP_TOKENS = {"singapore-onenorth": "53992ee3023e5494b90c316c183be829",
              "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
              "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
              "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3"}
CANVAS = {"singapore-onenorth": (1585.6, 2025.0), "singapore-hollandvillage": (2808.3, 2922.9),
          "singapore-queenstown": (3228.6, 3687.1), "boston-seaport": (2979.5, 2118.1)}
# Real v1.0-mini names first (so nuscenes.utils.splits stays meaningful), then others; none of
# the devkit's CAN-bus (161-176, 309-314) or route blacklists.
_CAN_BLACKLIST = set(range(161, 177)) | set(range(309, 315))
_ROUTE_BLACKLIST = {71, 73, 74, 75, 76, 85, 100, 101, 106, 107, 108, 109, 110, 112, 113, 114, 115,
                    116, 117, 118, 119, 261, 262, 263, 264, 276, 302, 303, 304, 305, 306, 334, 388,
                    389, 390, 436, 499, 500, 501, 502, 504, 505, 506, 507, 508, 509, 510, 511, 512,
                    513, 514, 515, 517, 518, 547, 548, 549, 550, 551, 556, 557, 558, 559, 560, 561,
                    562, 563, 564, 565, 730, 731, 733, 734, 735, 736, 737, 738, 778, 780, 781, 782,
                    783, 784, 904, 905, 1073, 1074, 419}
_MINI_NUMBERS = [61, 103, 553, 655, 757, 796, 916, 1077, 1094, 1100]

CATEGORIES = [
    ("human.pedestrian.adult", "Adult subcategory."), ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs."), ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.personal_mobility", "Personal mobility devices."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."), ("animal", "Animals."),
    ("vehicle.car", "Vehicle designed primarily for personal use."), ("vehicle.motorcycle", "Motorcycles."),
    ("vehicle.bicycle", "Bicycles."), ("vehicle.bus.bendy", "Bendy bus."), ("vehicle.bus.rigid", "Rigid bus."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("vehicle.construction", "Construction vehicles."), ("vehicle.emergency.ambulance", "Ambulance."),
    ("vehicle.emergency.police", "Police vehicle."), ("vehicle.trailer", "Trailers."),
    ("movable_object.barrier", "Temporary road barrier."), ("movable_object.trafficcone", "Traffic cones."),
    ("movable_object.pushable_pullable", "Pushable/pullable objects."),
    ("movable_object.debris", "Debris."), ("static_object.bicycle_rack", "Bicycle racks."),
]
ATTRIBUTES = ["vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider",
              "cycle.without_rider", "pedestrian.sitting_lying_down", "pedestrian.standing",
              "pedestrian.moving"]
VISIBILITY = [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]
SENSORS = [("CAM_FRONT", "camera"), ("CAM_FRONT_RIGHT", "camera"), ("CAM_FRONT_LEFT", "camera"),
           ("CAM_BACK", "camera"), ("CAM_BACK_LEFT", "camera"), ("CAM_BACK_RIGHT", "camera"),
           ("LIDAR_TOP", "lidar"), ("RADAR_FRONT", "radar"), ("RADAR_FRONT_LEFT", "radar"),
           ("RADAR_FRONT_RIGHT", "radar"), ("RADAR_BACK_LEFT", "radar"), ("RADAR_BACK_RIGHT", "radar")]
CAM_INTRINSIC = [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]
CAM_TRANSLATION = [1.70, 0.0, 1.51]
CAM_ROTATION = [0.5, -0.5, 0.5, -0.5]  # camera z forward, x right, y down in the ego frame
LIDAR_TRANSLATION = [0.943713, 0.0, 1.84023]
LIDAR_ROTATION = [math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)]
CAM_DELAY_US = 35_000  # CAM_FRONT keyframe is ~35 ms before the LIDAR_TOP one in real data

LANE_WIDTH = 3.5
ANNOTATION_RANGE = 70.0  # m: objects farther from the ego are not annotated
ROAD_S = (-40.0, 325.0)  # m: road centreline extent along s (the ego starts at s ~ 0)
LAYOUT_MARGIN = 15.0  # m: from the canvas edge to the first scene
LAYOUT_GAP = 8.0  # m: between the map footprints of two scenes
GROUND_TRUTH_FILE = "synthetic_ground_truth.json"


class SynthError(ValueError):
    """The requested synthetic dataset cannot be generated (e.g. too many scenes)."""


@dataclass(frozen=True)
class SynthSummary:
    """What :func:`generate` wrote."""

    root: Path
    version: str
    scene_names: list[str]
    n_images: int


def _quat_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _r(x: float, nd: int = 4) -> float:
    return round(float(x), nd)


class Road:
    """Centreline of the ego's lane: straight, or an S-bend (arc of R = 120 m over s 30–80 m,
    straight, the opposite arc over 130–180 m: 24° of heading change either way); s from
    ROAD_S[0]. ``turn`` = +1 bends left first."""

    def __init__(self, x0: float, y0: float, heading: float, curved: bool, turn: int):
        self.s = np.arange(ROAD_S[0], ROAD_S[1] + 0.25, 0.25)
        kappa = np.zeros_like(self.s)
        if curved:
            kappa[(self.s >= 30.0) & (self.s < 80.0)] = turn / 120.0
            kappa[(self.s >= 130.0) & (self.s < 180.0)] = -turn / 120.0
        h = heading + np.concatenate([[0.0], np.cumsum(kappa[:-1] * np.diff(self.s))])
        i0 = int(np.argmin(np.abs(self.s)))
        h = h - h[i0] + heading
        dx, dy = np.cos(h), np.sin(h)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]) * np.diff(self.s))])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]) * np.diff(self.s))])
        self.x, self.y, self.h = x - x[i0] + x0, y - y[i0] + y0, h

    def heading(self, s):
        return np.interp(s, self.s, self.h)

    def to_xy(self, s, d) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=float)
        h = self.heading(s)
        x = np.interp(s, self.s, self.x) - np.sin(h) * d
        y = np.interp(s, self.s, self.y) + np.cos(h) * d
        return x, y

    def band(self, s0: float, s1: float, d0: float, d1: float, step: float = 2.0) -> list:
        """Polygon (list of (x, y)) covering s∈[s0,s1], d∈[d0,d1]."""
        ss = np.linspace(s0, s1, max(2, int(abs(s1 - s0) / step) + 1))
        xl, yl = self.to_xy(ss, np.full_like(ss, d0))
        xr, yr = self.to_xy(ss[::-1], np.full_like(ss, d1))
        return [(_r(a, 3), _r(b, 3)) for a, b in zip(np.r_[xl, xr], np.r_[yl, yr])]


class _MapBuilder:
    """Accumulates the 19 layers of one map-expansion file."""

    LAYERS = ["node", "polygon", "line", "drivable_area", "road_segment", "road_block", "lane",
              "lane_connector", "ped_crossing", "walkway", "stop_line", "carpark_area",
              "road_divider", "lane_divider", "traffic_light"]

    def __init__(self, location: str, tok: Callable[..., str]):
        self.location = location
        self.tok = tok
        self.layers: dict[str, list] = {k: [] for k in self.LAYERS}
        self.arcline: dict[str, list] = {}
        self.connectivity: dict[str, dict] = {}

    def polygon(self, coords: list, key: str) -> str:
        nodes = []
        for i, (x, y) in enumerate(coords):
            nt = self.tok("node", key, i)
            self.layers["node"].append({"token": nt, "x": x, "y": y})
            nodes.append(nt)
        pt = self.tok("polygon", key)
        self.layers["polygon"].append({"token": pt, "exterior_node_tokens": nodes, "holes": []})
        return pt

    def line(self, coords: list, key: str) -> tuple[str, list[str]]:
        nodes = []
        for i, (x, y) in enumerate(coords):
            nt = self.tok("lnode", key, i)
            self.layers["node"].append({"token": nt, "x": x, "y": y})
            nodes.append(nt)
        lt = self.tok("line", key)
        self.layers["line"].append({"token": lt, "node_tokens": nodes})
        return lt, nodes

    def to_json(self) -> dict:
        w, h = CANVAS[self.location]
        out: dict = {"version": "1.3", "canvas_edge": [w, h]}
        out.update(self.layers)
        out["arcline_path_3"] = self.arcline
        out["connectivity"] = self.connectivity
        return out


def _scene_numbers_pool() -> list[int]:
    """Real v1.0-mini numbers first, then 1..9999 without the devkit's blacklists."""
    mini = set(_MINI_NUMBERS)
    return list(_MINI_NUMBERS) + [k for k in range(1, 10000) if k not in mini
                                  and k not in _CAN_BLACKLIST and k not in _ROUTE_BLACKLIST]


def _scene_numbers(n: int) -> list[int]:
    return _scene_numbers_pool()[:n]


def _lateral_extent(spec: SceneSpec) -> tuple[float, float]:
    """d range (m, left positive) of everything a scene adds to the map."""
    right, left = -LANE_WIDTH / 2, LANE_WIDTH / 2 + LANE_WIDTH
    if spec.cell[2]:
        return right - CROSS_ARM, left + CROSS_ARM
    return (right - 30.5 if spec.parking_lot else right - 3.5), left + 1.0


def _footprint(spec: SceneSpec) -> tuple[float, float, float, float]:
    """Bounding box (x_lo, y_lo, x_hi, y_hi) of a scene's map features relative to its ego
    start, for a road heading north (+y)."""
    road = Road(0.0, 0.0, math.pi / 2, spec.curved, spec.turn)
    d_lo, d_hi = _lateral_extent(spec)
    # lateral offsets point along -x (left) / +x (right) for a northbound road, and pick up a
    # y component of at most sin(24°) on the bend
    ext_y = 0.41 * max(abs(d_lo), abs(d_hi)) if spec.curved else 0.0
    return (float(road.x.min()) - d_hi - 1.0, float(road.y.min()) - ext_y - 1.0,
            float(road.x.max()) - d_lo + 1.0, float(road.y.max()) + ext_y + 1.0)


class _Layout:
    """Places scene footprints side by side in rows (shelves) on the four canvases, without
    overlap, so no scene's map features reach another scene's path."""

    def __init__(self) -> None:
        variants = [SceneSpec(cell=(False, False, inter), kind="", curved=c, turn=tn, parking_lot=lot)
                    for inter in (False, True) for c in (False, True) for tn in (1, -1)
                    for lot in (False, True)]
        self.row_h = max(f[3] - f[1] for f in map(_footprint, variants))
        self.rows = {loc: int((CANVAS[loc][1] - 2 * LAYOUT_MARGIN) // (self.row_h + LAYOUT_GAP))
                     for loc in LOCATIONS}
        self.cursor = {loc: (0, LAYOUT_MARGIN) for loc in LOCATIONS}  # (row, x)

    def place(self, spec: SceneSpec, prefer: int) -> tuple[str, float, float] | None:
        """(location, x0, y0) of the ego start, or None when no canvas has room left."""
        x_lo, y_lo, x_hi, _ = _footprint(spec)
        w = x_hi - x_lo
        for j in range(len(LOCATIONS)):
            loc = LOCATIONS[(prefer + j) % len(LOCATIONS)]
            row, x = self.cursor[loc]
            if x + w > CANVAS[loc][0] - LAYOUT_MARGIN:
                row, x = row + 1, LAYOUT_MARGIN
            if row >= self.rows[loc]:
                continue
            self.cursor[loc] = (row, x + w + LAYOUT_GAP)
            y_base = LAYOUT_MARGIN + row * (self.row_h + LAYOUT_GAP)
            return loc, x - x_lo, y_base - y_lo
        return None


def _keyframe_times(rng: np.random.Generator, duration: float) -> np.ndarray:
    ts = [0.0]
    while True:
        nxt = ts[-1] + float(rng.uniform(0.42, 0.58))
        if nxt > duration - 0.3:
            break
        ts.append(nxt)
    return np.array(ts)


def _annotated(ob: ObjectScript, k: int, ego_s: float) -> bool:
    if ob.max_abs_d is not None and abs(ob.d[k]) > ob.max_abs_d:
        return False
    return (abs(ob.s[k] - ego_s) < ANNOTATION_RANGE and abs(ob.d[k]) < ANNOTATION_RANGE
            and ROAD_S[0] + 1.0 < ob.s[k] < ROAD_S[1] - 1.0)


def _description(cell: tuple[bool, bool, bool], sc: Scenario, after_rain: bool) -> str:
    """Comma-separated tags like the real descriptions (night, rain, parking lot first)."""
    rain, night, inter = cell
    words = []
    if night:
        words.append("night")
    if rain:
        words.append("rain")
    elif after_rain:
        words.append("after rain")
    if sc.parking_lot:
        words.append("parking lot")
    if inter and not any("intersection" in p for p in sc.phrases):
        words.append("intersection")
    words += sc.phrases
    text = ", ".join(words)
    return text[0].upper() + text[1:]


def plan_layout(specs: list[SceneSpec]) -> list[tuple[str, float, float]]:
    """Map and ego start (location, x0, y0) of each scene; SynthError when they do not fit."""
    layout = _Layout()
    out = []
    for i, spec in enumerate(specs):
        placed = layout.place(spec, prefer=i % len(LOCATIONS))
        if placed is None:
            raise SynthError(f"the four maps are full after {i} of {len(specs)} synthetic scenes "
                             f"with this mix (each scene keeps its own stretch of road; "
                             f"intersections take the most room)")
        out.append(placed)
    return out


#: what a nuScenes-format dataset root holds besides the tables' version folder (``v1.0-*``)
DATASET_PARTS = ("maps", "can_bus", "samples", "sweeps")


def foreign_dataset_parts(root: str | Path) -> list[str]:
    """The parts of a nuScenes-format dataset in ``root`` that ``vlmmpc synth`` did not write (no
    ground-truth file beside them): its ``v1.0-*`` tables folders and those of
    :data:`DATASET_PARTS`, as ``name/``; [] for a set synth wrote, or a folder with none."""
    root = Path(root)
    if not root.is_dir() or (root / GROUND_TRUTH_FILE).is_file():
        return []
    return sorted(p.name + "/" for p in root.iterdir()
                  if p.is_dir() and (p.name.startswith("v1.0-") or p.name in DATASET_PARTS))


def replace_problem(out: str | Path, *, n_scenes: int, seed: int, version: str, noise: float,
                    force: bool = False) -> str | None:
    """Why writing a synthetic set into ``out`` would destroy something, or None: a folder holding
    a nuScenes-format dataset that ``vlmmpc synth`` did not write (its tables, map expansion and
    CAN-bus files share the real set's names and would be replaced; never written into, not even
    with ``force``), or, unless ``force``, another synthetic set (other scene count, seed, noise
    or version)."""
    root = Path(out)
    parts = foreign_dataset_parts(root)
    if parts:
        return (f"{root} holds a nuScenes-format dataset that `vlmmpc synth` did not write ({', '.join(parts)}; "
                f"no {GROUND_TRUTH_FILE}): a synthetic set written there replaces its tables, map-expansion and "
                f"CAN-bus files, which share the real set's names. Choose an empty folder for --out")
    gt = root / GROUND_TRUTH_FILE
    if force or not gt.is_file():
        return None
    try:
        old = json.loads(gt.read_text())
        have = (int(old.get("n_scenes", len(old.get("scenes", [])))), old.get("seed"), old.get("version"),
                float(old.get("noise", 1.0)))
    except (OSError, ValueError, TypeError, AttributeError):
        return f"{root} holds a synthetic set whose {GROUND_TRUTH_FILE} cannot be read: pass --force to replace it"
    want = (int(n_scenes), int(seed), str(version), float(noise))
    if have != want:
        return (f"{root} holds another synthetic set ({have[0]} scenes, seed {have[1]}, {have[2]}, noise {have[3]:g}); "
                f"writing {want[0]} scenes, seed {want[1]}, {want[2]}, noise {want[3]:g} there replaces it — "
                f"pass --force to replace it, or choose another --out")
    return None


def generate(out: str | Path, *, n_scenes: int = 16, seed: int = 0, version: str = "v1.0-mini",
             noise: float = 1.0, duration: float = 20.0, images: bool = True,
             mix: SynthMix | None = None,
             progress: Callable[[int, int, str], None] | None = None,
             workers: int | None = None) -> SynthSummary:
    """Write the dataset under ``out`` and return a summary.

    The first 16 scenes are the default set (:data:`vlmmpc.data.scenarios.DEFAULT_SET`: two per
    (rain, night, intersection) cell, each cell with a moving leader); more scenes are allotted
    to cells and scenario kinds by ``mix`` (:class:`SynthMix`; default: every cell equally,
    mostly car following) — distinct scenes, each on its own stretch of road. ``noise`` scales
    the driver's acceleration noise and the annotation jitter (0 = noise-free);
    ``images=False`` skips the CAM_FRONT JPEGs (the tables still reference them).
    ``progress(i, n, scene_name)`` is called after each scene (with its images).
    ``workers``: processes that render the JPEGs (default: the CPUs this process may use, at
    most 8; 1 renders in this process). Each frame is rendered from its own seed, so the bytes
    do not depend on ``workers``.
    """
    if n_scenes < 1:
        raise SynthError(f"--scenes must be at least 1, got {n_scenes}")
    try:
        specs = plan_scenes(n_scenes, seed, mix)
    except ValueError as exc:
        raise SynthError(f"synthetic mix: {exc}") from exc
    if n_scenes > len(_scene_numbers_pool()):
        raise SynthError(f"at most {len(_scene_numbers_pool())} synthetic scene numbers are free "
                         f"of the devkit's CAN-bus and route blacklists, asked for {n_scenes}")
    placements = plan_layout(specs)
    root = Path(out)
    # an interrupted generation must never read as a set: scene.json (what the loaders look for)
    # is removed first and written last, and until then the ground-truth file says "incomplete"
    # (so `vlmmpc synth --out` recognises the folder as its own and writes it again)
    (root / version / "scene.json").unlink(missing_ok=True)
    _write_json(root / GROUND_TRUTH_FILE, {"generator": "vlmmpc synth", "format": 1, "complete": False,
                                           "n_scenes": n_scenes, "seed": seed, "noise": noise,
                                           "version": version, "duration": duration, "scenes": []}, indent=1)
    salt = f"vlmmpc-synth/{seed}/"

    def tok(*parts) -> str:
        return hashlib.md5((salt + "/".join(map(str, parts))).encode()).hexdigest()

    tables: dict[str, list] = {k: [] for k in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
        "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    for name, desc in CATEGORIES:
        tables["category"].append({"token": tok("category", name), "name": name, "description": desc})
    for name in ATTRIBUTES:
        tables["attribute"].append({"token": tok("attribute", name), "name": name, "description": name})
    for t_, lvl in VISIBILITY:
        tables["visibility"].append({"token": t_, "level": lvl,
                                     "description": f"visibility of whole object is {lvl[1:]} %"})
    for ch, mod in SENSORS:
        tables["sensor"].append({"token": tok("sensor", ch), "channel": ch, "modality": mod})
    cat_tok = {n: tok("category", n) for n, _ in CATEGORIES}
    attr_tok = {n: tok("attribute", n) for n in ATTRIBUTES}

    maps = {loc: _MapBuilder(loc, tok) for loc in LOCATIONS}
    map_logs: dict[str, list[str]] = {loc: [] for loc in LOCATIONS}
    numbers = _scene_numbers(n_scenes)
    truth_scenes = []
    n_images = 0
    (root / "can_bus").mkdir(parents=True, exist_ok=True)
    writer = _ImageWriter(workers, n_scenes, progress) if images else None  # JPEGs in worker processes
    ctx = _SynthContext(root=root, seed=seed, noise=noise, duration=duration, tok=tok, tables=tables, maps=maps,
                        map_logs=map_logs, cat_tok=cat_tok, attr_tok=attr_tok, writer=writer,
                        truth_scenes=truth_scenes)
    try:
        for i, spec in enumerate(specs):
            name = f"scene-{numbers[i]:04d}"
            n_images += _write_scene(ctx, i, spec, name, placements[i])
            if writer is not None:
                writer.scene_done(name)
            elif progress is not None:
                progress(i + 1, n_scenes, name)
    except BaseException:
        if writer is not None:
            writer.close(failing=True)
        raise
    if writer is not None:
        writer.close()

    for loc in LOCATIONS:
        if not map_logs[loc]:
            continue
        tables["map"].append({"token": MAP_TOKENS[loc], "log_tokens": map_logs[loc],
                              "category": "semantic_prior", "filename": f"maps/{MAP_TOKENS[loc]}.png"})
        _write_json(root / "maps" / "expansion" / f"{loc}.json", maps[loc].to_json())
        _write_map_png(root / "maps" / f"{MAP_TOKENS[loc]}.png")
    for name, rows in tables.items():
        if name != "scene":
            _write_json(root / version / f"{name}.json", rows, indent=0)
    _write_json(root / GROUND_TRUTH_FILE, {
        "generator": "vlmmpc synth", "format": 1, "seed": seed, "noise": noise,
        "version": version, "duration": duration, "scenes": truth_scenes}, indent=1)
    _write_json(root / version / "scene.json", tables["scene"], indent=0)  # last: the set is complete
    return SynthSummary(root=root, version=version, scene_names=[s["name"] for s in truth_scenes],
                        n_images=n_images)


@dataclass
class _SynthContext:
    """What every scene of one :func:`generate` call writes into: the tables, the maps, the
    camera-frame writer (None without images), the ground truth; and the call's settings."""

    root: Path
    seed: int
    noise: float
    duration: float
    tok: Callable[..., str]
    tables: dict[str, list]
    maps: dict[str, "_MapBuilder"]
    map_logs: dict[str, list[str]]
    cat_tok: dict[str, str]
    attr_tok: dict[str, str]
    writer: "_ImageWriter | None"
    truth_scenes: list[dict] = field(default_factory=list)


def _write_scene(ctx: _SynthContext, i: int, spec: SceneSpec, name: str, placement: tuple[str, float, float]) -> int:
    """Drive scene ``i`` of the plan (``spec``, named ``name``, at ``placement`` on a map) and
    write its rows into ``ctx.tables``, its map elements, CAN bus files and camera frames, and
    its ground truth into ``ctx.truth_scenes``; returns the number of camera frames queued."""
    seed, noise, duration, root, tok = ctx.seed, ctx.noise, ctx.duration, ctx.root, ctx.tok
    tables, maps, map_logs, cat_tok, attr_tok = ctx.tables, ctx.maps, ctx.map_logs, ctx.cat_tok, ctx.attr_tok
    writer, truth_scenes = ctx.writer, ctx.truth_scenes
    n_images = 0
    cell, kind, curved = spec.cell, spec.kind, spec.curved
    rng = np.random.default_rng([seed, i])
    law = cell_law(cell, noise)
    sc, sim = drive(kind, curved, law, rng, duration)
    sc.parking_lot = spec.parking_lot
    follower = next((ob for ob in sc.objects if ob.key == "follower"), None)
    location, x0, y0 = placement
    road = Road(x0, y0, math.pi / 2, curved, turn=spec.turn)
    scene_tok = tok("scene", name)
    # ---- log / time base ----
    boston = location.startswith("boston")
    hour = 20 if cell[1] else (17 if (kind == "crossing_vehicle" and not cell[0]) else 11)
    day = _dt.datetime(2018, 8 if boston else 11, 1 + i % 27, hour, 5 + i % 50, 17 + i % 40)
    tz = _dt.timezone(_dt.timedelta(hours=-4 if boston else 8))
    day = day.replace(tzinfo=tz)
    logfile = ("n008-" if boston else "n015-") + day.strftime("%Y-%m-%d-%H-%M-%S") + (
        "-0400" if boston else "+0800")
    log_tok = tok("log", name)
    tables["log"].append({"token": log_tok, "logfile": logfile,
                          "vehicle": "n008" if boston else "n015",
                          "date_captured": day.strftime("%Y-%m-%d"), "location": location})
    map_logs[location].append(log_tok)
    t0_us = int(day.timestamp() * 1e6) + 60_000_000 + int(rng.integers(0, 999_999))
    kt = _keyframe_times(rng, duration)
    ts_us = t0_us + np.round(kt * 1e6).astype(np.int64)
    grid = sc.t
    # ---- calibrated sensors ----
    cs_cam, cs_lidar = tok("cs", name, "CAM_FRONT"), tok("cs", name, "LIDAR_TOP")
    tables["calibrated_sensor"] += [
        {"token": cs_cam, "sensor_token": tok("sensor", "CAM_FRONT"), "translation": CAM_TRANSLATION,
         "rotation": CAM_ROTATION, "camera_intrinsic": CAM_INTRINSIC},
        {"token": cs_lidar, "sensor_token": tok("sensor", "LIDAR_TOP"),
         "translation": LIDAR_TRANSLATION, "rotation": LIDAR_ROTATION, "camera_intrinsic": []}]

    def ego_at(tt: float) -> tuple[float, float, float, float, float]:
        s = float(np.interp(tt, grid, sim["s"]))
        x, y = road.to_xy(s, 0.0)
        return s, float(x), float(y), float(road.heading(s)), float(np.interp(tt, grid, sim["v"]))

    sample_toks = [tok("sample", name, k) for k in range(len(kt))]
    inst_anns: dict[int, list[tuple[int, str]]] = {}
    scene_anns: list[dict] = []
    truth_leaders, truth_gaps, truth_s, truth_v, truth_a = [], [], [], [], []
    ego_s0 = ego_at(0.0)[0]
    jit = noise * 0.03
    lidar_sd, cam_sd = [], []
    for k, tk in enumerate(kt):
        es, ex, ey, eh, ev = ego_at(tk)
        truth_s.append(_r(es - ego_s0))
        truth_v.append(_r(ev))
        truth_a.append(_r(np.interp(tk, grid, sim["a"])))
        sd_l, sd_c = tok("sd", name, "LIDAR_TOP", k), tok("sd", name, "CAM_FRONT", k)
        tables["sample"].append({"token": sample_toks[k], "timestamp": int(ts_us[k]),
                                 "prev": sample_toks[k - 1] if k else "",
                                 "next": sample_toks[k + 1] if k + 1 < len(kt) else "",
                                 "scene_token": scene_tok})
        tables["ego_pose"].append({"token": sd_l, "translation": [_r(ex, 6), _r(ey, 6), 0.0],
                                   "rotation": [_r(q, 8) for q in _quat_yaw(eh)],
                                   "timestamp": int(ts_us[k])})
        tc = tk - CAM_DELAY_US / 1e6
        _, cx, cy, ch, _ = ego_at(tc)
        tables["ego_pose"].append({"token": sd_c, "translation": [_r(cx, 6), _r(cy, 6), 0.0],
                                   "rotation": [_r(q, 8) for q in _quat_yaw(ch)],
                                   "timestamp": int(ts_us[k]) - CAM_DELAY_US})
        cam_file = f"samples/CAM_FRONT/{logfile}__CAM_FRONT__{int(ts_us[k]) - CAM_DELAY_US}.jpg"
        lidar_sd.append({"token": sd_l, "sample_token": sample_toks[k], "ego_pose_token": sd_l,
                         "calibrated_sensor_token": cs_lidar,
                         "filename": f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{int(ts_us[k])}.pcd.bin",
                         "fileformat": "pcd", "width": 0, "height": 0, "timestamp": int(ts_us[k]),
                         "is_key_frame": True})
        cam_sd.append({"token": sd_c, "sample_token": sample_toks[k], "ego_pose_token": sd_c,
                       "calibrated_sensor_token": cs_cam, "filename": cam_file, "fileformat": "jpg",
                       "width": 1600, "height": 900, "timestamp": int(ts_us[k]) - CAM_DELAY_US,
                       "is_key_frame": True})
        # annotations at the sample time
        kg = float(np.interp(tk, grid, np.arange(len(grid))))
        front = es + EgoGeometry().rear_axle_to_front
        best, best_gap = None, math.inf
        for oi, ob in enumerate(sc.objects):
            ks = int(round(kg))
            if not _annotated(ob, ks, es):
                continue
            s_o = float(np.interp(tk, grid, ob.s))
            d_o = float(np.interp(tk, grid, ob.d))
            yaw_o = float(np.interp(tk, grid, ob.yaw_rel))
            if ob.category.startswith("vehicle."):
                gap = s_o - ob.length / 2 - front
                if gap > 0 and abs(d_o) - ob.width / 2 < 1.5 and gap < best_gap:
                    best, best_gap = oi, gap
            xo, yo = road.to_xy(s_o, d_o)
            xo = float(xo) + (jit * rng.standard_normal() if jit else 0.0)
            yo = float(yo) + (jit * rng.standard_normal() if jit else 0.0)
            yaw_g = float(road.heading(s_o)) + yaw_o
            dist = math.hypot(s_o - es, d_o)
            ann = tok("ann", name, ob.key, k)
            inst_anns.setdefault(oi, []).append((k, ann))
            scene_anns.append({
                "token": ann, "sample_token": sample_toks[k],
                "instance_token": tok("instance", name, ob.key),
                "visibility_token": "4" if dist < 40 else ("3" if dist < 55 else "2"),
                "attribute_tokens": [attr_tok[ob.attribute]],
                "translation": [_r(xo), _r(yo), _r(ob.height / 2)],
                "size": [ob.width, ob.length, ob.height],
                "rotation": [_r(q, 8) for q in _quat_yaw(yaw_g)],
                "prev": "", "next": "",
                "num_lidar_pts": int(max(1, 30000 / max(dist, 3.0) ** 2)),
                "num_radar_pts": int(dist < 60)})
        truth_leaders.append(tok("instance", name, sc.objects[best].key) if best is not None else None)
        truth_gaps.append(_r(best_gap) if best is not None else None)
        if writer is not None:
            writer.add(_render_frame(sc, road, grid, tc, cx, cy, ch, cell, i, k, seed), root / cam_file)
            n_images += 1
    tables["sample_annotation"] += scene_anns
    for chain in (lidar_sd, cam_sd):
        for k, rec in enumerate(chain):
            rec["prev"] = chain[k - 1]["token"] if k else ""
            rec["next"] = chain[k + 1]["token"] if k + 1 < len(chain) else ""
        tables["sample_data"] += chain
    ann_index = {a["token"]: a for a in scene_anns}
    for oi, anns in sorted(inst_anns.items()):
        ob = sc.objects[oi]
        for j, (_, at) in enumerate(anns):
            ann_index[at]["prev"] = anns[j - 1][1] if j else ""
            ann_index[at]["next"] = anns[j + 1][1] if j + 1 < len(anns) else ""
        tables["instance"].append({"token": tok("instance", name, ob.key),
                                   "category_token": cat_tok[ob.category],
                                   "nbr_annotations": len(anns),
                                   "first_annotation_token": anns[0][1],
                                   "last_annotation_token": anns[-1][1]})
    tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(kt),
                            "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                            "name": name,
                            "description": _description(cell, sc, after_rain=spec.after_rain)})
    sl_truth = _write_scene_map(maps[location], sc, road, name, tok)
    for rec in sl_truth:
        rec["s"] = _r(rec.pop("s_road") - ego_s0)
        if rec["binds"]:
            after = (grid > sc.red_until) & (sim["v"] > 0.5)
            rec["moved_off"] = _r(grid[np.argmax(after)]) if after.any() else None
    _write_can_bus(root / "can_bus", name, sc, sim, road, t0_us)
    truth_scenes.append({
        "token": scene_tok, "name": name, "location": location, "scenario": kind,
        "curved": curved, "rain": cell[0], "night": cell[1], "intersection": cell[2],
        "parking_lot": sc.parking_lot, "moving_leader": kind in MOVING_LEADER,
        "follower": follower is not None, "law": law.as_dict(),
        "instances": {ob.key: tok("instance", name, ob.key) for ob in sc.objects},
        "keyframes": {"timestamp_us": [int(v) for v in ts_us], "ego_s": truth_s,
                      "ego_v": truth_v, "ego_a": truth_a, "leader": truth_leaders,
                      "leader_gap": truth_gaps},
        "stop_lines": sl_truth})
    return n_images


def _render_batch(jobs: list) -> int:
    """Render and write one scene's CAM_FRONT frames (in a worker process or in this one)."""
    from vlmmpc.data.render import render_cam_front, save_jpeg

    for frame, path in jobs:
        save_jpeg(render_cam_front(frame), path)
    return len(jobs)


class _ImageWriter:
    """Renders the CAM_FRONT JPEGs scene by scene, in ``workers`` processes while the tables of
    the next scenes are built (or in this process with one worker), and reports a scene's
    progress once its images are on disk. The bytes do not depend on the number of workers:
    each frame carries its own seed."""

    def __init__(self, workers: int | None, n_scenes: int, progress: Callable[[int, int, str], None] | None):
        from vlmmpc.procs import default_workers, process_pool

        self.workers = max(1, min(int(workers), n_scenes)) if workers else default_workers(n_scenes)
        self.n, self.progress, self.done = n_scenes, progress, 0
        self.jobs: list = []
        self.pending: list = []
        self.pool = process_pool(self.workers) if self.workers > 1 else None

    def add(self, frame, path: Path) -> None:
        self.jobs.append((frame, path))

    def _report(self, name: str) -> None:
        self.done += 1
        if self.progress is not None:
            self.progress(self.done, self.n, name)

    def scene_done(self, name: str) -> None:
        jobs, self.jobs = self.jobs, []
        if self.pool is None:
            _render_batch(jobs)
            self._report(name)
            return
        self.pending.append((self.pool.submit(_render_batch, jobs), name))
        self._harvest(block=len(self.pending) > 2 * self.workers)  # bounded: frames wait in memory

    def _harvest(self, block: bool) -> None:
        while self.pending and (block or self.pending[0][0].done()):
            fut, name = self.pending.pop(0)
            fut.result()  # a rendering error surfaces here, in the scene's order
            self._report(name)
            block = False

    def close(self, failing: bool = False) -> None:
        """Wait for every image — or, ``failing``, drop the frames not yet rendered."""
        if self.pool is None:
            return
        try:
            if not failing:
                while self.pending:
                    self._harvest(block=True)
        finally:
            self.pool.shutdown(wait=True, cancel_futures=failing)
            self.pool = None


def _write_json(path: Path, obj, indent: int | None = None) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, separators=(",", ":") if indent is None else None))


def _write_map_png(path: Path) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("L", (64, 64), 0).save(path, format="PNG")


def _write_scene_map(mb: _MapBuilder, sc: Scenario, road: Road, name: str, tok) -> list[dict]:
    """Add one scene's roads, lanes, stop line etc. to the map; return stop-line ground truth."""
    L = mb.layers
    right, left = -LANE_WIDTH / 2, LANE_WIDTH / 2 + LANE_WIDTH
    pieces = [(ROAD_S[0], ROAD_S[1], False)]
    if sc.intersection is not None:
        a, b = sc.intersection
        pieces = [(ROAD_S[0], a, False), (a, b, True), (b, ROAD_S[1], False)]
    seg_polys = []
    lanes = []
    for j, (s0, s1, is_int) in enumerate(pieces):
        key = f"{name}/seg{j}"
        d_lo, d_hi = (right - 6.0, left + 6.0) if is_int else (right - 0.5, left + 0.5)
        poly = mb.polygon(road.band(s0, s1, d_lo, d_hi), key)
        seg_polys.append(poly)
        seg_tok = tok("road_segment", key)
        L["road_segment"].append({"token": seg_tok, "polygon_token": poly, "is_intersection": is_int,
                                  "drivable_area_token": tok("drivable_area", name)})
        lane_poly = mb.polygon(road.band(s0, s1, -LANE_WIDTH / 2, LANE_WIDTH / 2), key + "/lane")
        lane_tok = tok("lane", key)
        if is_int:
            L["lane_connector"].append({"token": lane_tok, "polygon_token": lane_poly})
        else:
            rb = tok("road_block", key)
            L["road_block"].append({"token": rb, "polygon_token": poly, "from_edge_line_token": "",
                                    "to_edge_line_token": "", "road_segment_token": seg_tok})
            L["lane"].append({"token": lane_tok, "polygon_token": lane_poly, "lane_type": "CAR",
                              "from_edge_line_token": "", "to_edge_line_token": "",
                              "left_lane_divider_segments": [], "right_lane_divider_segments": []})
            div_line, div_nodes = mb.line(road.band(s0, s1, LANE_WIDTH / 2, LANE_WIDTH / 2, 5.0)[: max(
                2, int((s1 - s0) / 5.0) + 1)], key + "/div")
            L["lane_divider"].append({"token": tok("lane_divider", key), "line_token": div_line,
                                      "lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                                for n in div_nodes]})
        # centreline as straight chords of <= 5 m (arcline shape LSL with only the S part)
        ss = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / 5.0)) + 1))
        xs, ys = road.to_xy(ss, np.zeros_like(ss))
        arcs = []
        for m in range(len(ss) - 1):
            yaw = math.atan2(ys[m + 1] - ys[m], xs[m + 1] - xs[m])
            arcs.append({"start_pose": [_r(xs[m], 3), _r(ys[m], 3), _r(yaw, 5)],
                         "end_pose": [_r(xs[m + 1], 3), _r(ys[m + 1], 3), _r(yaw, 5)],
                         "shape": "LSL", "radius": 999.999,
                         "segment_length": [0.0, _r(math.hypot(xs[m + 1] - xs[m], ys[m + 1] - ys[m]), 4), 0.0]})
        mb.arcline[lane_tok] = arcs
        lanes.append(lane_tok)
    for j, lt in enumerate(lanes):
        mb.connectivity[lt] = {"incoming": [lanes[j - 1]] if j else [],
                               "outgoing": [lanes[j + 1]] if j + 1 < len(lanes) else []}
    if sc.intersection is not None:  # the crossing road, both arms
        a, b = sc.intersection
        mid = 0.5 * (a + b)
        for side, (d0, d1) in enumerate([(right - CROSS_ARM, right - 6.0), (left + 6.0, left + CROSS_ARM)]):
            key = f"{name}/cross{side}"
            poly = mb.polygon(road.band(mid - 3.5, mid + 3.5, d0, d1), key)
            seg_polys.append(poly)
            L["road_segment"].append({"token": tok("road_segment", key), "polygon_token": poly,
                                      "is_intersection": False,
                                      "drivable_area_token": tok("drivable_area", name)})
    L["drivable_area"].append({"token": tok("drivable_area", name), "polygon_tokens": seg_polys})
    if sc.crosswalk_s is not None:
        key = f"{name}/crosswalk"
        poly = mb.polygon(road.band(sc.crosswalk_s, sc.crosswalk_s + 4.0, right - 0.5, left + 0.5), key)
        L["ped_crossing"].append({"token": tok("ped_crossing", key), "polygon_token": poly,
                                  "road_segment_token": ""})
    if sc.parking_lot:
        key = f"{name}/carpark"
        poly = mb.polygon(road.band(20.0, 120.0, right - 30.0, right - 6.0, 5.0), key)
        L["carpark_area"].append({"token": tok("carpark_area", key), "polygon_token": poly,
                                  "orientation": _r(float(road.heading(70.0)), 4), "road_block_token": ""})
    truth = []
    if sc.stop_line_s is not None:
        key = f"{name}/stopline"
        poly = mb.polygon(road.band(sc.stop_line_s, sc.stop_line_s + 1.0, right, LANE_WIDTH / 2, 0.5), key)
        tl_tok = tok("traffic_light", key)
        lx, ly = road.to_xy(np.array([sc.stop_line_s + 20.0, sc.stop_line_s + 20.0]), np.array([right - 2.0, right - 2.4]))
        tl_line, _ = mb.line([(_r(lx[0], 3), _r(ly[0], 3)), (_r(lx[1], 3), _r(ly[1], 3))], key + "/tl")
        L["traffic_light"].append({"token": tl_tok, "line_token": tl_line, "traffic_light_type": "VERTICAL",
                                   "from_road_block_token": "", "items": [
                                       {"color": c, "shape": "CIRCLE", "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": z,
                                                                                 "rx": 0.0, "ry": 0.0, "rz": 0.0},
                                        "to_road_block_tokens": []}
                                       for c, z in (("RED", 5.4), ("YELLOW", 5.1), ("GREEN", 4.8))],
                                   "pose": {"tx": _r(lx[0], 3), "ty": _r(ly[0], 3), "tz": 4.0,
                                            "rx": 0.0, "ry": 0.0, "rz": _r(float(road.heading(sc.stop_line_s)), 4)}})
        sl_tok = tok("stop_line", key)
        L["stop_line"].append({"token": sl_tok, "polygon_token": poly, "stop_line_type": "TRAFFIC_LIGHT",
                               "ped_crossing_tokens": [], "traffic_light_tokens": [tl_tok],
                               "road_block_token": ""})
        truth.append({"token": sl_tok, "s_road": sc.stop_line_s, "type": "TRAFFIC_LIGHT",
                      "binds": sc.red_until is not None, "red_until": sc.red_until})
    return truth


def _write_can_bus(folder: Path, name: str, sc: Scenario, sim: dict, road: Road, t0_us: int) -> None:
    """pose (50 Hz), vehicle_monitor (2 Hz), ms_imu (100 Hz), steeranglefeedback, route, meta."""
    grid = sc.t
    keep = grid >= -0.5
    s, v, a = sim["s"], sim["v"], sim["a"]
    h = road.heading(s)
    kappa = np.gradient(h, s + 1e-9 * np.arange(len(s)))
    x, y = road.to_xy(s, np.zeros_like(s))
    utime = (t0_us + np.round(grid * 1e6)).astype(np.int64)
    idx50 = [k for k in range(0, len(grid), 2) if keep[k]]
    idx100 = [k for k in range(len(grid)) if keep[k]]
    pose = [{"accel": [_r(a[k]), _r(v[k] ** 2 * kappa[k]), 9.81], "orientation": [_r(q, 8) for q in _quat_yaw(h[k])],
             "pos": [_r(x[k], 4), _r(y[k], 4), 0.0], "rotation_rate": [0.0, 0.0, _r(v[k] * kappa[k], 5)],
             "utime": int(utime[k]), "vel": [_r(v[k]), 0.0, 0.0]} for k in idx50]
    imu = [{"linear_accel": [_r(a[k]), _r(v[k] ** 2 * kappa[k]), 9.81],
            "q": [_r(qq, 8) for qq in _quat_yaw(h[k])], "rotation_rate": [0.0, 0.0, _r(v[k] * kappa[k], 5)],
            "utime": int(utime[k])} for k in idx100]
    steer = [{"utime": int(utime[k]), "value": _r(math.atan(2.588 * kappa[k]) * 15.0, 4)} for k in idx100]
    vm = []
    for m, tm in enumerate(np.arange(-0.48, grid[-1], 0.5)):
        k = int(np.argmin(np.abs(grid - tm)))
        vm.append({"available_distance": 120, "battery_level": 90, "brake": int(a[k] < -0.5) * 20,
                   "brake_switch": 1 if a[k] < -0.3 else 0, "gear_position": 7, "left_signal": 0,
                   "rear_left_rpm": _r(v[k] / 0.3 * 60 / (2 * math.pi), 2),
                   "rear_right_rpm": _r(v[k] / 0.3 * 60 / (2 * math.pi), 2), "right_signal": 0,
                   "steering": _r(math.degrees(math.atan(2.588 * kappa[k])) * 15.0, 1), "steering_speed": 0.0,
                   "throttle": int(max(a[k], 0) * 50), "utime": int(utime[k]),
                   "vehicle_speed": _r(v[k] * 3.6, 2), "yaw_rate": _r(math.degrees(v[k] * kappa[k]), 2)})
    route = [[_r(px, 3), _r(py, 3)] for px, py in zip(road.x[::20], road.y[::20])]
    msgs = {"pose": pose, "ms_imu": imu, "steeranglefeedback": steer, "vehicle_monitor": vm}
    meta = {}
    for key, rows in (("POSE", pose), ("MS_IMU", imu), ("SteerAngleFeedback", steer),
                      ("VEHICLE_MONITOR", vm)):
        span = (rows[-1]["utime"] - rows[0]["utime"]) / 1e6
        meta[key] = {"message_count": len(rows), "message_freq": _r(len(rows) / max(span, 1e-6), 2),
                     "timespan": _r(span, 3), "var_stats": {}}
    for msg, rows in msgs.items():
        _write_json(folder / f"{name}_{msg}.json", rows)
    _write_json(folder / f"{name}_route.json", route)
    _write_json(folder / f"{name}_meta.json", meta)


def _render_frame(sc: Scenario, road: Road, grid: np.ndarray, tc: float, ex: float, ey: float,
                  eh: float, cell, scene_idx: int, k: int, seed: int):
    """The world at camera time ``tc`` as the renderer's input."""
    from vlmmpc.data.render import RenderFrame, RenderObject

    s_e = road.s[int(np.argmin(np.hypot(road.x - ex, road.y - ey)))]
    objs = []
    kk = int(np.clip(np.searchsorted(grid, tc), 0, len(grid) - 1))
    for ob in sc.objects:
        s_o, d_o = float(np.interp(tc, grid, ob.s)), float(np.interp(tc, grid, ob.d))
        if not (-20 < s_o - s_e < 160) or abs(d_o) > 60 or not (ROAD_S[0] < s_o < ROAD_S[1]):
            continue
        if ob.max_abs_d is not None and abs(d_o) > ob.max_abs_d:
            continue
        xo, yo = road.to_xy(s_o, d_o)
        yaw = float(road.heading(s_o)) + float(np.interp(tc, grid, ob.yaw_rel))
        braking = bool(ob.braking[kk]) if ob.braking is not None else False
        objs.append(RenderObject(category=ob.category, x=float(xo), y=float(yo), yaw=yaw,
                                 length=ob.length, width=ob.width, height=ob.height, braking=braking))
    stop_lines, lights, crosswalks, crossing = [], [], [], []
    right = -LANE_WIDTH / 2
    if sc.stop_line_s is not None:
        stop_lines.append(np.array(road.band(sc.stop_line_s, sc.stop_line_s + 0.5, right, LANE_WIDTH / 2, 0.5)))
        red = sc.red_until is not None and tc < sc.red_until
        lx, ly = road.to_xy(sc.stop_line_s + 20.0, right - 2.0)
        lights.append((float(lx), float(ly), "red" if red else "green"))
    if sc.crosswalk_s is not None:
        crosswalks.append(np.array(road.band(sc.crosswalk_s, sc.crosswalk_s + 4.0, right - 0.5,
                                             LANE_WIDTH * 1.5 + 0.5, 1.0)))
    if sc.intersection is not None:
        mid = 0.5 * sum(sc.intersection)
        cx, cy = road.to_xy(mid, 0.0)
        crossing.append((float(cx), float(cy), float(road.heading(mid)) + math.pi / 2, 7.0))
    rain, night, _ = cell
    lighting = "night" if night else ("dusk" if scene_idx % 8 == 3 else "day")
    # the whole centreline: the renderer places dashes, lamps and buildings by distance from
    # its first point, so it must be the same in every frame of a scene
    return RenderFrame(ego_x=ex, ego_y=ey, ego_yaw=eh, road_xy=np.column_stack([road.x, road.y]),
                       lane_width=LANE_WIDTH, lanes_left=1, lanes_right=0,
                       crossing_roads=tuple(crossing), crosswalks=tuple(crosswalks),
                       stop_lines=tuple(stop_lines), traffic_lights=tuple(lights), objects=tuple(objs),
                       lighting=lighting, rain=rain, cloudy=rain or scene_idx % 5 == 2,
                       street_lights=True, seed=seed * 100_003 + scene_idx * 101 + k)

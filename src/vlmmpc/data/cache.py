"""Scene extraction cache: one ``.npz`` per scene plus an index per dataset.

Loading ``v1.0-trainval`` through the devkit takes tens of seconds and several GB of RAM; the
extracted :class:`~vlmmpc.types.Scene` objects are small. The cache key is the absolute
dataroot, the version, the size and mtime of every table file (``os.stat`` only, no table is
read), the loader's settings and :data:`CACHE_FORMAT`; any change gives a new key. Files are
written atomically (temporary file, then rename), so an interrupted run never leaves a partial
entry behind.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from vlmmpc.fileio import atomic_write
from vlmmpc.types import EgoGeometry, FrenetPath, ObstacleTrack, Scene, SceneTags, StopLine

CACHE_FORMAT = 2  # 2: stop lines carry s_overrun; the key sees samples/CAM_FRONT
_TRACK_FIELDS = ("t", "s", "d", "v", "yaw_rel", "x", "y")
_SCENE_ARRAYS = ("t", "timestamps_us", "ego_x", "ego_y", "ego_yaw", "ego_s", "ego_d", "ego_v",
                 "ego_a", "leader_gap")


def default_cache_dir() -> Path:
    """``$VLMMPC_CACHE`` or ``$XDG_CACHE_HOME/vlmmpc`` (``~/.cache/vlmmpc``), ``/scenes``."""
    base = os.environ.get("VLMMPC_CACHE")
    if base:
        return Path(base) / "scenes"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "vlmmpc" / "scenes"


def dataset_key(dataroot: Path, version: str, settings: dict) -> str:
    """Hash identifying one dataset state and one set of loader settings."""
    vdir = Path(dataroot).resolve() / version
    stats = []
    for f in sorted(vdir.glob("*.json")):
        st = f.stat()
        stats.append((f.name, st.st_size, st.st_mtime_ns))
    for sub in ("maps/expansion", "can_bus", "samples/CAM_FRONT"):  # a camera folder filled or emptied later
        d = Path(dataroot).resolve() / sub
        if d.is_dir():
            st = d.stat()
            stats.append((sub, st.st_mtime_ns))
    # each map file too: one repaired in place (a folder's mtime sees only files added or removed)
    # must not leave its scenes cached without map layers
    for f in sorted((Path(dataroot).resolve() / "maps" / "expansion").glob("*.json")):
        st = f.stat()
        stats.append((f"maps/expansion/{f.name}", st.st_size, st.st_mtime_ns))
    # and each CAN-bus speed file the loader reads: one edited in place kept its old speeds cached
    for f in sorted((Path(dataroot).resolve() / "can_bus").glob("*_vehicle_monitor.json")):
        st = f.stat()
        stats.append((f"can_bus/{f.name}", st.st_size, st.st_mtime_ns))
    blob = json.dumps({"root": str(Path(dataroot).resolve()), "version": version, "stats": stats,
                       "settings": settings, "format": CACHE_FORMAT}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def save_scene(scene: Scene, path: Path) -> None:
    """Write one scene as ``.npz`` (no pickles: arrays plus a JSON metadata string)."""
    arrays = {k: np.asarray(getattr(scene, k)) for k in _SCENE_ARRAYS}
    arrays["path_xy"] = scene.path.xy
    arrays["path_s"] = scene.path.s
    offsets = [0]
    for f in _TRACK_FIELDS:
        arrays[f"ob_{f}"] = (np.concatenate([getattr(o, f) for o in scene.obstacles])
                             if scene.obstacles else np.zeros(0))
    for o in scene.obstacles:
        offsets.append(offsets[-1] + len(o.t))
    arrays["ob_offsets"] = np.asarray(offsets, dtype=np.int64)
    meta = {"token": scene.token, "name": scene.name, "location": scene.location,
            "description": scene.description, "tags": scene.tags.as_dict(),
            "speed_source": scene.speed_source, "images": list(scene.images),
            "leader_tokens": list(scene.leader_tokens), "ego": asdict(scene.ego),
            "source": scene.source, "stop_lines": [asdict(s) for s in scene.stop_lines],
            "obstacles": [{"instance_token": o.instance_token, "category": o.category,
                           "length": o.length, "width": o.width} for o in scene.obstacles]}
    arrays["meta"] = np.array(json.dumps(meta))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    atomic_write(path, write)


def load_scene(path: Path) -> Scene:
    """Read a scene written by :func:`save_scene`."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arr = {k: z[k] for k in z.files if k != "meta"}
    off = arr["ob_offsets"]
    obstacles = []
    for i, om in enumerate(meta["obstacles"]):
        sl = slice(int(off[i]), int(off[i + 1]))
        obstacles.append(ObstacleTrack(**om, **{f: arr[f"ob_{f}"][sl] for f in _TRACK_FIELDS}))
    return Scene(token=meta["token"], name=meta["name"], location=meta["location"],
                 description=meta["description"], tags=SceneTags(**meta["tags"]),
                 path=FrenetPath(xy=arr["path_xy"], s=arr["path_s"]),
                 speed_source=meta["speed_source"], obstacles=tuple(obstacles),
                 stop_lines=tuple(StopLine(**s) for s in meta["stop_lines"]),
                 images=tuple(meta["images"]), leader_tokens=tuple(meta["leader_tokens"]),
                 ego=EgoGeometry(**meta["ego"]), source=meta["source"],
                 **{k: arr[k] for k in _SCENE_ARRAYS})


class SceneCache:
    """Per-dataset cache directory: ``<root>/<key>/index.json`` and ``<scene token>.npz``."""

    def __init__(self, root: Path, key: str):
        self.dir = Path(root) / key
        self.index_path = self.dir / "index.json"

    def index(self) -> dict | None:
        """``{"scenes": [{"token", "name"}...], "skipped": {...}}`` or None when absent."""
        try:
            return json.loads(self.index_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def write_index(self, index: dict) -> None:
        atomic_write(self.index_path, lambda tmp: tmp.write_text(json.dumps(index, indent=1)))

    def scene_path(self, token: str) -> Path:
        return self.dir / f"{token}.npz"

    def get(self, token: str) -> Scene | None:
        p = self.scene_path(token)
        if not p.exists():
            return None
        try:
            return load_scene(p)
        except (OSError, ValueError, KeyError):  # corrupt entry: ignore, it will be rewritten
            return None

    def put(self, scene: Scene) -> None:
        save_scene(scene, self.scene_path(scene.token))

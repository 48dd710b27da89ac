"""Scenes as a config names them: synthetic (generated on first use), nuScenes, or the authors'.

The one entry point every command uses, so ``vlmmpc scenes``, ``vlmmpc run`` and
``vlmmpc build-memory`` see the same scenes for the same config.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

from vlmmpc.config import ScenesConfig
from vlmmpc.data.authors_csv import CSV_NAME, load_authors_scene
from vlmmpc.data.errors import DatasetNotFoundError
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate
from vlmmpc.types import Scene, SceneTags

log = logging.getLogger(__name__)

Progress = Callable[[int, int, str], None]

# What is known of the two scenes the authors published (their README): place, local time and
# what the scene shows. The CSV carries no description, so the tags come from here.
AUTHORS_SCENE_META: dict[str, dict] = {
    "19640fe4b6894f97b16e0faad51432b4": {
        "location": "singapore", "description": "Night, two moving leaders, stop line not stopped at",
        "tags": SceneTags(rain=False, night=True, intersection=False)},
    "28e4134bcd664522907277f1ceec2893": {
        "location": "boston-seaport", "description": "Cloudy, intersection, stopped truck ahead",
        "tags": SceneTags(rain=False, night=False, intersection=True)},
}


def ensure_synthetic(cfg: ScenesConfig, progress: Progress | None = None) -> Path:
    """The synthetic dataroot, generated with ``cfg.synthetic`` if it has no tables yet."""
    root = cfg.resolved_dataroot()
    if not (root / cfg.version / "scene.json").is_file():
        syn = cfg.synthetic
        log.info("generating the synthetic set (%d scenes) into %s", syn.n_scenes, root)
        generate(root, n_scenes=syn.n_scenes, seed=syn.seed, version=cfg.version, noise=syn.noise,
                 duration=syn.duration, images=syn.images, progress=progress)
    return root


def load_authors_dir(root: Path, cfg: ScenesConfig) -> list[Scene]:
    """Every authors' scene folder under ``root`` (or ``root`` itself if it is one)."""
    root = Path(root)
    folders = [root] if (root / CSV_NAME).is_file() else sorted(
        p for p in root.iterdir() if (p / CSV_NAME).is_file()) if root.is_dir() else []
    if not folders:
        raise DatasetNotFoundError(f"{root} holds no authors' scene folder (a folder with "
                                   f"{CSV_NAME}) — point scenes.dataroot at "
                                   f"shared/data/authors-example-scenes or one scene in it")
    out = []
    for f in folders:
        if cfg.names and f.name not in cfg.names:
            continue
        meta = AUTHORS_SCENE_META.get(f.name, {})
        out.append(load_authors_scene(f, tags=meta.get("tags"), description=meta.get("description", ""),
                                      location=meta.get("location", ""), ego=cfg.ego.geometry(),
                                      params=cfg.build.params()))
    return out


def load_configured_scenes(cfg: ScenesConfig, progress: Progress | None = None) -> list[Scene]:
    """Load the scenes ``cfg`` names (see :class:`~vlmmpc.config.ScenesConfig`)."""
    if cfg.source == "authors":
        return load_authors_dir(cfg.resolved_dataroot(), cfg)
    if cfg.source == "synthetic":
        gen = (lambda i, n, name: progress(i, n, f"generating {name}")) if progress else None
        root = ensure_synthetic(cfg, gen)
    else:
        root = cfg.resolved_dataroot()
    return load_scenes(root, cfg.version, scene_names=cfg.names or None,
                       params=cfg.build.params(), ego=cfg.ego.geometry(),
                       use_can_bus=cfg.use_can_bus, cache_dir=cfg.cache_dir,
                       use_cache=cfg.use_cache, strict=cfg.strict, progress=progress)

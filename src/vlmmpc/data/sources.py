"""Scenes as a config names them: synthetic (generated on first use), nuScenes, or the authors'.

The one entry point every command uses, so ``vlmmpc scenes``, ``vlmmpc run`` and
``vlmmpc build-memory`` see the same scenes for the same config.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

from vlmmpc.config import ScenesConfig
from vlmmpc.data.authors_csv import load_authors_dir as _load_authors_dir
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import generate
from vlmmpc.types import Scene

log = logging.getLogger(__name__)

Progress = Callable[[int, int, str], None]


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
    """Every authors' scene folder under ``root`` (or ``root`` itself if it is one), tagged from
    ``cfg.tags_table`` or the ``scenes.csv`` beside the folders (see
    :func:`vlmmpc.data.authors_csv.load_authors_dir`; an untagged scene is warned about)."""
    return _load_authors_dir(root, tags_table=cfg.tags_table, names=cfg.names, ego=cfg.ego.geometry(),
                             params=cfg.build.params())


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

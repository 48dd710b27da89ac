"""Scenes as a config names them: synthetic (generated on first use when no dataroot is set),
nuScenes, or the authors'.

The one entry point every command uses, so ``vlmmpc scenes``, ``vlmmpc run`` and
``vlmmpc build-memory`` see the same scenes for the same config.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Callable

from vlmmpc.config import ScenesConfig
from vlmmpc.data.authors_csv import load_authors_dir as _load_authors_dir
from vlmmpc.data.errors import DatasetNotFoundError
from vlmmpc.data.nuscenes import load_scenes
from vlmmpc.data.synthetic import foreign_dataset_parts, generate
from vlmmpc.types import Scene

log = logging.getLogger(__name__)

Progress = Callable[[int, int, str], None]


def ensure_synthetic(cfg: ScenesConfig, progress: Progress | None = None) -> Path:
    """The synthetic dataroot. Left unset, it is :meth:`ScenesConfig.default_synthetic_root`,
    generated there on first use (and said so). Set, it must already hold a dataset: a
    misspelt folder is an error that says how to generate one there, never a new set written
    somewhere unexpected."""
    root = cfg.resolved_dataroot()
    if (root / cfg.version / "scene.json").is_file():
        return root
    syn = cfg.synthetic
    if cfg.dataroot is not None and foreign_dataset_parts(root):
        # a nuScenes copy under the default `source: synthetic` (`--set scenes.dataroot=`, a
        # config's `dataroot:`): read as the copy it is, with the loader's messages (the version
        # folders it has) — never told to run `vlmmpc synth` into it, which replaces its files
        return root
    if cfg.dataroot is not None:
        raise DatasetNotFoundError(_no_synthetic_set_message(cfg, root))
    warnings.warn(f"generating the synthetic set ({syn.n_scenes} scenes, seed {syn.seed}) into {root} — first "
                  f"use with scenes.dataroot unset; set scenes.dataroot to use a dataset of your own",
                  stacklevel=2)
    generate(root, n_scenes=syn.n_scenes, seed=syn.seed, version=cfg.version, noise=syn.noise,
             duration=syn.duration, images=syn.images, mix=syn.the_mix(), progress=progress)
    return root


def _no_synthetic_set_message(cfg: ScenesConfig, root: Path) -> str:
    syn = cfg.synthetic
    flags = f" --scenes {syn.n_scenes} --seed {syn.seed}" + (f" --noise {syn.noise:g}" if syn.noise != 1.0 else "") \
        + ("" if syn.images else " --no-images") + (f" --version {cfg.version}" if cfg.version != "v1.0-mini" else "")
    what = (f"has no {cfg.version}/scene.json" if (root / cfg.version).is_dir() else
            f"has no {cfg.version}/ folder" if root.is_dir() else "does not exist")
    near = ""
    if root.parent.is_dir():
        import difflib

        others = [p.name for p in root.parent.iterdir() if (p / cfg.version / "scene.json").is_file()]
        close = difflib.get_close_matches(root.name, others, n=3, cutoff=0.6)
        if close:
            near = f"; did you mean {', '.join(str(root.parent / c) for c in close)}?"
    return (f"scenes.dataroot {root} {what}, so it holds no synthetic dataset{near} — generate one there "
            f"with `vlmmpc synth --out {root}{flags}`, or leave scenes.dataroot unset to use the set "
            f"generated on first use in {cfg.default_synthetic_root()}")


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

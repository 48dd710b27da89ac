"""Reference memory M(E_t): scenario cell (rain, night, intersection) → θ̄ with provenance.

Stored as YAML (the paper's TABLE 2, the default, ships inside the package as
``package:memory/paper_table2.yaml`` — ``configs/memory/`` in a checkout links there;
``vlmmpc build-memory`` writes the same format with counts, spreads and p-values).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from vlmmpc import resources
from vlmmpc.fileio import atomic_write_text
from vlmmpc.config import ConfigError
from vlmmpc.types import DrivingParams, SceneTags

Cell = tuple[bool, bool, bool]
#: the paper's TABLE 2, shipped with the package
DEFAULT_MEMORY = resources.path("memory/paper_table2.yaml")


class _CellModel(BaseModel):
    model_config = ConfigDict(extra="allow")
    rain: bool
    night: bool
    intersection: bool
    N: int = Field(ge=5, le=30)
    Q: float = Field(gt=0)
    R: float = Field(gt=0, le=10)
    Q_h: float = Field(ge=0, le=10)
    v_d: float = Field(ge=0)
    h_d: float = Field(ge=0.5, le=5)


class _MemoryModel(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    source: str = ""
    cells: list[_CellModel]


class ReferenceMemory:
    """Lookup table of θ̄ per cell. ``cells[(rain, night, intersection)]`` → DrivingParams;
    ``extra[(...)]`` keeps per-cell provenance (n scenes, std, p-values…)."""

    def __init__(self, name: str, cells: dict[Cell, DrivingParams], *, source: str = "",
                 extra: dict[Cell, dict] | None = None, meta: dict | None = None,
                 path: Path | None = None):
        self.name, self.cells, self.source = name, dict(cells), source
        self.extra = extra or {}
        self.meta = meta or {}
        self.path = path

    @classmethod
    def load(cls, path: str | Path | None = None) -> "ReferenceMemory":
        """Read a memory YAML (default: the paper's TABLE 2; ``package:NAME``: a shipped file)."""
        path = resources.resolve(path) if path is not None else DEFAULT_MEMORY
        if path.is_dir():
            raise ConfigError(f"memory file {path} is a folder — set `memory:` to the memory YAML itself "
                              f"(e.g. {path / 'memory.yaml'}, what `vlmmpc build-memory` writes)")
        if not path.is_file():
            raise ConfigError(f"memory file {path} does not exist — set `memory:` to an existing memory "
                              f"YAML (a relative path in a config file is read from its folder, one given with --set from the current directory), leave it "
                              f"unset for the paper's TABLE 2, or write one with `vlmmpc build-memory`")
        try:
            raw = yaml.safe_load(path.read_text())
            if not isinstance(raw, dict):
                raise ConfigError(f"memory file {path}: the top level must be a mapping with `name:` and "
                                  f"`cells:` (a list of cells with rain, night, intersection, N, Q, R, Q_h, v_d, "
                                  f"h_d), got {type(raw).__name__}")
            model = _MemoryModel.model_validate(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"memory file {path} is not valid YAML: {exc}") from exc
        except ValidationError as exc:
            errs = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise ConfigError(f"memory file {path}: {errs}") from None
        cells: dict[Cell, DrivingParams] = {}
        extra: dict[Cell, dict] = {}
        for c in model.cells:
            key = (c.rain, c.night, c.intersection)
            if key in cells:
                raise ConfigError(f"memory file {path}: cell rain={key[0]} night={key[1]} "
                                  f"intersection={key[2]} appears twice")
            cells[key] = DrivingParams(N=c.N, Q=c.Q, R=c.R, Q_h=c.Q_h, v_d=c.v_d, h_d=c.h_d)
            extra[key] = dict(c.model_extra or {})
        meta = {k: v for k, v in (model.model_extra or {}).items()}
        return cls(model.name, cells, source=model.source, extra=extra, meta=meta, path=path)

    def lookup(self, key: SceneTags | Cell) -> DrivingParams:
        """θ̄ for a cell (or the cell of some tags). A cell the memory lacks is an error."""
        cell = key.cell if isinstance(key, SceneTags) else tuple(bool(k) for k in key)
        if cell not in self.cells:
            have = ", ".join(_cell_name(c) for c in sorted(self.cells))
            raise KeyError(f"memory {self.name!r} has no cell {_cell_name(cell)} (has: {have}); "
                           f"rebuild it with `vlmmpc build-memory` on data covering that cell")
        return self.cells[cell]

    def check(self, *, v_max: float, needed: dict[Cell, list[str]] | None = None) -> None:
        """Raise :class:`ConfigError` before any scene runs when a cell's θ̄ is outside the MPC's
        bounds (SPEC §4, ``v_d`` up to ``mpc.v_max``) or a cell that scenes need is absent.
        ``needed``: cell → names of the scenes that look it up."""
        where = f"memory file {self.path}" if self.path is not None else f"memory {self.name!r}"
        bad = [f"cell {_cell_name(c)}: {'; '.join(self.cells[c].problems(v_max))}"
               for c in sorted(self.cells) if self.cells[c].problems(v_max)]
        if bad:
            raise ConfigError(f"{where}: θ̄ outside the MPC's bounds (mpc.v_max = {v_max:g} m/s) — "
                              + "; ".join(bad) + " — correct those values in the file, or raise "
                              "mpc.v_max if the speed limit is what is wrong")
        missing = {c: names for c, names in (needed or {}).items() if c not in self.cells}
        if missing:
            have = ", ".join(_cell_name(c) for c in sorted(self.cells)) or "none"
            lst = "; ".join(f"{_cell_name(c)} (scenes {', '.join(sorted(n)[:5])}{' …' if len(n) > 5 else ''})"
                            for c, n in sorted(missing.items()))
            raise ConfigError(f"{where} has no cell for {lst} (it has: {have}) — add those cells to the "
                              f"file, rebuild it with `vlmmpc build-memory` on data covering them, or "
                              f"leave those scenes out with scenes.names")

    def to_yaml(self) -> str:
        rows: list[dict[str, Any]] = []
        for cell in sorted(self.cells):
            th = self.cells[cell]
            rows.append({"rain": cell[0], "night": cell[1], "intersection": cell[2], **th.as_dict(),
                         **self.extra.get(cell, {})})
        doc = {"name": self.name, "source": self.source, **self.meta, "cells": rows}
        return yaml.safe_dump(doc, sort_keys=False)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, self.to_yaml())  # a crash never leaves half a memory file
        return path


def _cell_name(cell: Cell) -> str:
    return f"(rain={int(cell[0])}, night={int(cell[1])}, intersection={int(cell[2])})"

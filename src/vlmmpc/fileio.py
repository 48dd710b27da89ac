"""Crash-safe file writes: a temporary file beside the target, then an atomic rename."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` and rename ``tmp`` onto ``path``: readers see the old file or the
    whole new one, never a partial one (the temporary name starts with a dot and ends in
    ``.tmp`` and is removed on failure)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text))


def save_figure(fig, path: str | Path, *, dpi: int = 120) -> Path:
    """Write a Matplotlib figure atomically (the format from ``path``'s suffix, default PNG)
    and close it; returns ``path``."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        atomic_write(path, lambda p: fig.savefig(p, dpi=dpi, format=fmt))
    finally:
        plt.close(fig)
    return path

"""Crash-safe file writes (a temporary file beside the target, then an atomic rename), checks of
output folders, and reads of stored JSON that name the file and the fix when it is corrupt."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from vlmmpc.data.errors import DataError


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


def atomic_write_text(path: str | Path, text: str, encoding: str | None = None) -> None:
    atomic_write(path, lambda p: p.write_text(text, encoding=encoding))


def atomic_write_csv(path: str | Path, df, **kwargs) -> None:
    """``df.to_csv(path, **kwargs)`` through :func:`atomic_write`: a run's summaries are
    rewritten by every re-run, and a Ctrl-C then left a truncated metrics.csv that
    ``vlmmpc.load_run`` read as the whole run (audit of 2026-12-25)."""
    atomic_write(path, lambda p: df.to_csv(p, **kwargs))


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


class CorruptFileError(DataError):
    """A stored file (manifest, result) that is truncated, edited or unreadable."""


class OutputError(ValueError):
    """An output folder that cannot be written (a file, under a file, read-only, full)."""


def os_error_message(exc: OSError) -> str:
    """``[Errno 13] Permission denied: 'x'`` → ``x: permission denied``."""
    what = exc.filename if exc.filename is not None else "a file"
    return f"{what}: {(exc.strerror or str(exc)).lower()}"


def ensure_writable_dir(path: str | Path, *, what: str = "--out", fix: str = "") -> Path:
    """Create ``path`` (and its parents) if needed and check that files can be written in it;
    raise :class:`OutputError` naming the folder, what is wrong and what to do instead (``fix``:
    a suggestion to append, default: choose another folder)."""
    path = Path(path)
    fix = fix or f"choose another {what}, e.g. a new folder under {Path.home()}"
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what} {path} is a file, not a folder — {fix}")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{what} {path} lies under {parent}, which is a file, not a folder — {fix}")
            break
    probe = path / f".vlmmpc-write-test.{os.getpid()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{what} {path} cannot be written ({os_error_message(exc)}) — {fix}") from None
    return path


def read_json(path: str | Path, *, fix: str, expect: type = dict):
    """A JSON file that must hold ``expect`` (a dict by default); a missing, unreadable or
    corrupt file raises :class:`CorruptFileError` naming it and ``fix``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CorruptFileError(f"{path} is not valid JSON ({exc.msg}: line {exc.lineno}, column "
                               f"{exc.colno}) — {fix}") from None
    except UnicodeDecodeError:
        raise CorruptFileError(f"{path} is not a text file — {fix}") from None
    except OSError as exc:
        raise CorruptFileError(f"{path} cannot be read ({os_error_message(exc)}) — {fix}") from None
    if not isinstance(data, expect):
        raise CorruptFileError(f"{path} holds a JSON {type(data).__name__}, expected a JSON "
                               f"{'object' if expect is dict else expect.__name__} — {fix}")
    return data


def is_file_system_error(exc: BaseException) -> bool:
    """An :class:`OSError` of the file system (permissions, a file where a folder should be, a
    full or read-only disk), not of the network."""
    return (isinstance(exc, OSError) and not isinstance(exc, (ConnectionError, TimeoutError))
            and exc.filename is not None)

"""Run independent tasks (one per scene) serially or in worker processes.

``run_tasks(fn, items, kind="process", workers=2)`` yields ``(index, result)`` as tasks finish,
so callers can write each result as soon as it exists; a task that raises yields a
:class:`TaskError` instead of killing the other tasks. ``fn`` must be a module-level function
and its arguments picklable (scenes and pydantic configs are).
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Literal, Sequence

ExecutorKind = Literal["serial", "process"]


@dataclass
class TaskError:
    """A task that raised: the exception text and its traceback."""

    message: str
    traceback: str


def _call(fn: Callable, item: Any):
    try:
        return fn(item)
    except Exception as exc:  # noqa: BLE001 - reported to the caller, never swallowed
        return TaskError(f"{type(exc).__name__}: {exc}", traceback.format_exc())


def run_tasks(fn: Callable[[Any], Any], items: Sequence[Any], *, kind: ExecutorKind = "serial",
              workers: int = 1) -> Iterator[tuple[int, Any]]:
    """Apply ``fn`` to every item; yield ``(index, result or TaskError)`` in completion order."""
    if kind == "serial" or workers <= 1 or len(items) <= 1:
        for i, item in enumerate(items):
            yield i, _call(fn, item)
        return
    if kind != "process":
        raise ValueError(f"unknown executor {kind!r}: use serial or process")
    ctx = mp.get_context("spawn")  # no fork of a parent holding solver state or threads
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(_call, fn, item): i for i, item in enumerate(items)}
        for fut in as_completed(futures):
            try:
                yield futures[fut], fut.result()
            except BrokenProcessPool as exc:
                raise RuntimeError(
                    "a worker process died (out of memory, or a script started the process "
                    "executor without an `if __name__ == \"__main__\":` guard — spawned workers "
                    "re-import the main module); use executor.kind=serial to debug") from exc

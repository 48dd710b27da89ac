"""Run independent tasks (one per scene × controller in ``vlmmpc run``, one per scene in
``build-memory``): serially, in threads, in worker processes, or on Ray.

``run_tasks(fn, items, kind="process", workers=2)`` yields ``(index, result)`` as tasks finish,
so callers can write each result as soon as it exists; a task that raises yields a
:class:`TaskError` instead of killing the other tasks. ``fn`` must be a module-level function
and its arguments picklable (scenes and pydantic configs are).

Kinds:

- ``serial``: in this process, in order.
- ``thread``: a pool of ``workers`` threads in this process (internal: ``vlmmpc run`` uses it
  for a serial run whose upper layer talks to a server, so several requests are in flight).
- ``process``: ``workers`` spawned worker processes.
- ``ray``: Ray tasks. A local Ray with ``workers`` CPUs is started (``ray.init(num_cpus=...)``)
  unless Ray is already initialised or ``address`` is given (``"auto"``, ``"ray://host:10001"``
  or ``host:6379``: join that cluster; ``RAY_ADDRESS`` in the environment counts as an address).
  Each task asks for ``1 / tasks_per_worker`` CPU, so ``tasks_per_worker`` tasks share a CPU.
  Ray is shut down at the end only when this call started it.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import multiprocessing as mp
import os
import traceback
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Literal, Sequence

from vlmmpc.procs import die_with_parent

ExecutorKind = Literal["serial", "thread", "process", "ray"]
KINDS = ("serial", "thread", "process", "ray")

RAY_MISSING = "executor.kind=ray needs Ray, which is not installed: pip install 'vlmmpc[ray]'"
_CRASH_HINT = "use executor.kind=serial to debug"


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


def ray_available() -> bool:
    return importlib.util.find_spec("ray") is not None


def run_tasks(fn: Callable[[Any], Any], items: Sequence[Any], *, kind: ExecutorKind = "serial",
              workers: int = 1, tasks_per_worker: int = 1,
              address: str | None = None) -> Iterator[tuple[int, Any]]:
    """Apply ``fn`` to every item; yield ``(index, result or TaskError)`` in completion order.

    ``workers``: threads (``thread``), processes (``process``) or the CPUs of a local Ray
    (``ray``; ignored when joining a cluster). ``tasks_per_worker`` and ``address``: Ray only.
    Bad arguments (and a missing Ray) raise here, before any task runs.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown executor {kind!r}: use {', '.join(KINDS)}")
    if workers < 1 or tasks_per_worker < 1:
        raise ValueError(f"workers and tasks_per_worker must be >= 1, got {workers} and {tasks_per_worker}")
    if address is not None and kind != "ray":
        raise ValueError(f"address is for the ray executor only, not {kind!r}")
    if kind == "ray":
        if not ray_available():
            raise RuntimeError(RAY_MISSING)
        return _run_ray(fn, items, workers, tasks_per_worker, address)
    if kind == "serial" or workers <= 1 or len(items) <= 1:
        return _run_serial(fn, items)
    if kind == "thread":
        return _run_threads(fn, items, workers)
    return _run_processes(fn, items, workers)


def _run_serial(fn, items) -> Iterator[tuple[int, Any]]:
    for i, item in enumerate(items):
        yield i, _call(fn, item)


def _run_threads(fn, items, workers: int) -> Iterator[tuple[int, Any]]:
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="vlmmpc-task") as pool:
        futures = {pool.submit(_call, fn, item): i for i, item in enumerate(items)}
        try:
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            for fut in futures:  # the caller stopped early (an error, Ctrl-C): start no more
                fut.cancel()


def _run_processes(fn, items, workers: int) -> Iterator[tuple[int, Any]]:
    ctx = mp.get_context("spawn")  # no fork of a parent holding solver state or threads
    # the workers end with this process, even if it is killed with SIGKILL (no orphan writes)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=die_with_parent,
                               initargs=(os.getpid(),))
    futures = {pool.submit(_call, fn, item): i for i, item in enumerate(items)}
    try:
        for fut in as_completed(futures):
            try:
                yield futures[fut], fut.result()
            except BrokenProcessPool as exc:
                raise RuntimeError(
                    "a worker process died (out of memory, or a script started the process "
                    "executor without an `if __name__ == \"__main__\":` guard — spawned workers "
                    f"re-import the main module); {_CRASH_HINT}") from exc
    except BaseException:  # Ctrl-C, SIGTERM, an error, or the caller closed us: stop the workers now
        _stop_pool(pool, futures)
        raise
    pool.shutdown(wait=True)


def _stop_pool(pool: ProcessPoolExecutor, futures) -> None:
    """Cancel what has not started and terminate the workers (their half-done scenes are lost,
    never stored), instead of waiting for the running tasks to finish."""
    for fut in futures:
        fut.cancel()
    procs = list(getattr(pool, "_processes", {}).values())
    for p in procs:
        if p.is_alive():
            p.terminate()
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.join(timeout=5)
    # let the pool's manager thread finish closing its wakeup pipe now: left running, it can close
    # the pipe while the interpreter's exit hook writes to it (Python 3.11), which printed
    # "OSError: Bad file descriptor" with a traceback after a Ctrl-C
    if manager is not None and manager.is_alive():
        manager.join(timeout=5)


def ray_task_cpus(tasks_per_worker: int) -> float:
    """CPU share of one Ray task so that ``tasks_per_worker`` of them fit on one CPU (Ray counts
    resources in units of 1e-4, so the share is rounded down)."""
    return math.floor(1e4 / tasks_per_worker) / 1e4


def _ray_init(ray, workers: int, address: str | None) -> bool:
    """Initialise Ray unless it already is; True when this call started (or joined) it."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True,
                                  logging_level=logging.WARNING)
    if address is None:
        kwargs["num_cpus"] = workers  # a local Ray sized like the process executor
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = f"join the Ray cluster at {address!r}" if address else "start a local Ray"
        raise RuntimeError(f"could not {where}: {exc}") from exc
    return True


def _run_ray(fn, items, workers: int, tasks_per_worker: int, address: str | None) -> Iterator[tuple[int, Any]]:
    if not items:
        return
    import ray
    from ray.exceptions import RayError, RayTaskError, TaskCancelledError

    started = _ray_init(ray, workers, address)
    pending: dict = {}
    try:
        # one retry of a task whose worker or node died (a spot node going away); the task is
        # deterministic, so a retried result is the same result
        remote = ray.remote(_call).options(num_cpus=ray_task_cpus(tasks_per_worker), max_retries=1,
                                           retry_exceptions=False)
        pending = {remote.remote(fn, item): i for i, item in enumerate(items)}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            i = pending.pop(ref)
            try:
                result = ray.get(ref)
            except RayTaskError as exc:  # a BaseException escaped _call (SystemExit, ...)
                result = TaskError(f"the Ray task raised: {exc}", str(exc))
            except TaskCancelledError:
                raise
            except RayError as exc:  # WorkerCrashedError, OutOfMemoryError, NodeDiedError, ...
                first = (str(exc).strip().splitlines() or [""])[0]
                result = TaskError(
                    f"the Ray worker running this task died ({type(exc).__name__}: {first}) — out of "
                    f"memory, a crash in native code, or a lost node; re-run to resume, or {_CRASH_HINT}",
                    "".join(traceback.format_exception(exc)))
            yield i, result
    finally:
        for ref in pending:  # the caller stopped early: cancel what has not run
            try:
                ray.cancel(ref, force=False)
            except Exception:  # noqa: BLE001 - best effort while unwinding
                pass
        if started:
            ray.shutdown()

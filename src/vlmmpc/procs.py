"""Small process pools for the embarrassingly parallel chores around a run (rendering the
synthetic set's camera frames, drawing scene cards): how many CPUs this process may use, and a
pool that starts safely from a script, a CLI with a progress display or a notebook."""

from __future__ import annotations

import os


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_workers(jobs: int, cap: int = 8) -> int:
    """Processes for ``jobs`` independent jobs: the available CPUs, at most ``cap`` and ``jobs``."""
    return max(1, min(available_cpus(), cap, int(jobs)))


def die_with_parent(parent_pid: int) -> None:
    """Pool initializer: the worker ends when the process that started it does. A driver killed
    with SIGKILL (``kill -9``, the OOM killer) cannot stop its pool, and its workers kept running
    the tasks handed to them and writing them into the run folder (audit of 2026-12-21). Linux:
    ``PR_SET_PDEATHSIG``; elsewhere, or if the parent is already gone, a watcher thread."""
    import signal
    import threading
    import time

    if os.getppid() != parent_pid:  # the parent died before this worker started
        os._exit(1)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0:  # PR_SET_PDEATHSIG = 1
            if os.getppid() == parent_pid:
                return
            os._exit(1)
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="vlmmpc-parent-watch", daemon=True).start()


def process_pool(workers: int):
    """A ``ProcessPoolExecutor`` of ``workers`` processes. Forked where this process runs a
    single thread (so it works from a script without a ``__main__`` guard), spawned where it
    runs more (a progress display, a notebook kernel), which a fork would copy half-way."""
    import concurrent.futures
    import multiprocessing
    import threading

    ctx = "fork" if threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods() else "spawn"
    return concurrent.futures.ProcessPoolExecutor(int(workers), mp_context=multiprocessing.get_context(ctx),
                                                  initializer=die_with_parent, initargs=(os.getpid(),))

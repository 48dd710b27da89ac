"""Stopping a long command cleanly (issue: runs that never store a wrong result).

Ctrl-C (SIGINT) and SIGTERM both raise in the main thread — :class:`KeyboardInterrupt` and its
subclass :class:`Terminated` — so the run unwinds through the normal ``finally`` blocks: worker
processes are terminated, the manifest is marked ``interrupted``, nothing half-done is kept
(every result is written atomically only once its scene finished), and the command exits with
the shell's conventional status (130 for SIGINT, 143 for SIGTERM). A solver that catches SIGINT
itself (IPOPT) reports it as a status, which the MPC turns back into a KeyboardInterrupt, so an
interrupted solve is never a result.
"""

from __future__ import annotations

import contextlib
import signal
import threading


class Terminated(KeyboardInterrupt):
    """SIGTERM received (a KeyboardInterrupt, so every Ctrl-C path handles it too)."""


def exit_status(exc: BaseException) -> int:
    """The shell's status for a stop by ``exc``: 143 (SIGTERM) or 130 (SIGINT)."""
    return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)


#: the last stop signal this process received (a solver that caught it reports only "interrupted")
_received: list[int] = []


def _raise_terminated(signum, frame):  # noqa: ARG001 - signal handler signature
    _received.append(signal.SIGTERM)
    raise Terminated("terminated (SIGTERM)")


def _raise_interrupt(signum, frame):  # noqa: ARG001 - signal handler signature
    _received.append(signal.SIGINT)
    raise KeyboardInterrupt


def check_stop() -> None:
    """Raise again a stop signal received inside :func:`stop_on_signals` whose exception a native
    library may have swallowed (a solver that catches the interrupt and carries on): a signal is
    never lost. Cheap: called after every MPC solve."""
    if _received:
        raise solver_interrupted("stopped by a signal")


def solver_interrupted(what: str) -> KeyboardInterrupt:
    """The exception for a solve that a stop signal interrupted (IPOPT and OSQP catch the signal
    and report a status): :class:`Terminated` when SIGTERM was received, else KeyboardInterrupt."""
    return Terminated(what) if _received and _received[-1] == signal.SIGTERM else KeyboardInterrupt(what)


@contextlib.contextmanager
def stop_on_signals():
    """While inside, SIGTERM raises :class:`Terminated` and SIGINT KeyboardInterrupt, and both are
    remembered (:func:`check_stop`). No-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received.clear()
    old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    old_int = signal.signal(signal.SIGINT, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
        _received.clear()

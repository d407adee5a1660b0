"""Process pools that stop promptly: what collection and the stage scheduler share.

A pool's workers start with :func:`worker_init`: Ctrl-C is left to the parent (which stops them),
and SIGTERM interrupts the task a worker is running as a ``KeyboardInterrupt`` (so it cleans up
and saves what it can) or ends an idle worker quietly. :func:`stop_pool` is what the parent does
when it is interrupted or a task fails for good: cancel what has not started, send SIGTERM to the
workers it started, and kill those still alive after a grace period.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

_busy = False


def _on_sigterm(signum, frame):
    if _busy:
        raise KeyboardInterrupt
    sys.exit(128 + signum)


def worker_init() -> None:
    """Pool initializer: SIGINT ignored (the parent stops its workers), SIGTERM a
    ``KeyboardInterrupt`` inside a task."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)


@contextlib.contextmanager
def task():
    """Around a task in a pool worker: SIGTERM interrupts it (else it ends the idle worker)."""
    global _busy
    _busy = True
    try:
        yield
    finally:
        _busy = False


def stop_pool(pool, grace: float = 60.0) -> None:
    """Stop a ``ProcessPoolExecutor`` now: cancel queued tasks, SIGTERM each of its workers (a
    training saves a checkpoint at its next step), SIGKILL those alive after ``grace`` s."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # public only in 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGKILL)
            p.join(5)


_last_signal = signal.SIGINT


def interrupt_on_sigterm() -> None:
    """In a command's main process: SIGTERM (timeout, Slurm, container runtimes) raises
    ``KeyboardInterrupt`` like Ctrl-C, so the command stops its workers and keeps its work."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


def _raise_interrupt(signum, frame):
    note_signal(signum)
    raise KeyboardInterrupt


def note_signal(signum: int) -> None:
    """Remember the signal that interrupts this process (for its exit code)."""
    global _last_signal
    _last_signal = signum


def last_signal() -> int:
    """The signal behind the last interruption (SIGINT unless SIGTERM raised it)."""
    return int(_last_signal)


def stop_with_parent(parent: int | None = None) -> None:
    """Get SIGTERM when the parent process dies (Linux ``PR_SET_PDEATHSIG``; elsewhere nothing),
    so that a worker never outlives a killed command. ``parent``: the pid the caller saw as its
    parent (default: the current one); if it is already gone, SIGTERM now."""
    parent = os.getppid() if parent is None else parent
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # it died before the call
        os.kill(os.getpid(), signal.SIGTERM)

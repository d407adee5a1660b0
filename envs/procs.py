"""Process pools that stop promptly: what collection and the stage scheduler share.

A pool's workers start with :func:`worker_init`: Ctrl-C is left to the parent (which stops them),
and SIGTERM interrupts the task a worker is running as a ``KeyboardInterrupt`` (so it cleans up
and saves what it can) or ends an idle worker quietly. :func:`stop_pool` is what the parent does
when it is interrupted or a task fails for good: cancel what has not started, send SIGTERM to the
workers it started, and kill those still alive after a grace period (:func:`stop_processes` for
processes started one by one). :func:`tree_rss` is the memory of a process and its descendants,
which a parent samples to say how much a worker held when it was killed.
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
    stop_processes(procs, grace)


def stop_processes(procs, grace: float = 60.0) -> None:
    """SIGTERM each ``multiprocessing.Process`` of ``procs`` still alive (by its pid), wait up to
    ``grace`` s for them all, SIGKILL those still alive."""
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


def tree_rss(pid: int) -> int:
    """The resident memory in bytes of process ``pid`` and all its descendants now (Linux
    ``/proc``; 0 elsewhere or when it is gone). Shared pages count once per process."""
    page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
    total = 0
    for p in _tree(pid):
        try:
            with open(f"/proc/{p}/statm", "rb") as f:
                total += int(f.read().split()[1]) * page
        except (OSError, ValueError, IndexError):
            pass
    return total


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (``/proc/<pid>/task/*/children``, else a scan of ``/proc``)."""
    if not os.path.exists(f"/proc/{pid}"):
        return []
    if not os.path.exists(f"/proc/{pid}/task/{pid}/children"):  # no CONFIG_PROC_CHILDREN
        return _tree_by_scan(pid)
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                with open(f"/proc/{p}/task/{t}/children", "rb") as f:
                    todo += [int(c) for c in f.read().split()]
            except (OSError, ValueError):
                pass
    return out


def _tree_by_scan(pid: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                ppid = int(f.read().rsplit(b")", 1)[1].split()[1])  # after the command name
        except (OSError, ValueError, IndexError):
            continue
        kids.setdefault(ppid, []).append(int(name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, [])
    return out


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

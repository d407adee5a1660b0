"""Sweep worker processes: each spawned with one torch thread, its output to its own log,
taking trials (:func:`sweeps.trials.work`) until the study's target; stopped by SIGTERM or
SIGINT (the trial is recorded as interrupted, training saves a checkpoint) or when its parent
dies. :func:`spawn_workers` starts and watches them for :func:`sweeps.run.run_sweep`."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing import connection, get_context
from pathlib import Path
from typing import Any

from envs.procs import stop_with_parent
from sweeps.storage import open_storage
from sweeps.studies import Study
from sweeps.trials import POLL_S, HostLock, work, work_study

STOP_GRACE_S = 10.0
"""After Ctrl-C or SIGTERM: seconds the workers get to record their trials before SIGKILL."""
REPEAT_S = 5.0
"""A worker ignores a repeated stop signal for this long (the same signal often arrives twice:
from a terminal or ``timeout`` to the whole process group, and from the parent); a later one
stops it at once."""


@dataclass(frozen=True)
class WorkerTask:
    """What a spawned worker needs (picklable)."""

    index: int
    spec: str
    key: str
    definition: Study
    objective: Any
    n_target: int
    heartbeat: tuple[int, int]
    lock: Path
    log: Path
    parent: int
    poll_s: float = POLL_S
    since: int = 0


_stop_signal: list[tuple[int, float]] = []


def _on_stop_signal(signum, _frame):
    """A worker's SIGTERM / SIGINT: the first raises KeyboardInterrupt (the trial is recorded as
    interrupted, training saves a checkpoint), repeats within REPEAT_S are ignored, a later one
    exits at once."""
    now = time.monotonic()
    if not _stop_signal:
        _stop_signal.append((signum, now))
        raise KeyboardInterrupt
    if now - _stop_signal[0][1] > REPEAT_S:
        os._exit(128 + signum)


def _log_to(path: Path, index: int) -> None:
    """This process's stdout and stderr to ``path`` (appended): the parent's terminal shows the
    sweep's progress, each worker's stage bars and tracebacks go to its log."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    print(f"--- worker {index}, pid {os.getpid()}, {time.strftime('%Y-%m-%d %H:%M:%S')}",
          file=sys.stderr, flush=True)


def _worker_main(task: WorkerTask) -> None:
    """Entry point of a spawned worker process."""
    _log_to(task.log, task.index)
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _on_stop_signal)
    try:
        stop_with_parent(task.parent)
        if getattr(task.objective, "uses_torch", False):
            from harness.logs import quiet_libraries
            from sweeps.objective import set_single_thread

            set_single_thread()
            quiet_libraries()
        storage = open_storage(task.spec, heartbeat=task.heartbeat)
        study = work_study(task.key, storage, task.definition)
        work(study, storage, task.definition, task.objective, task.n_target,
             rdb="://" in task.spec, lock=HostLock(task.lock), poll_s=task.poll_s,
             since=task.since)
        code = 0
    except KeyboardInterrupt:
        signum = _stop_signal[0][0] if _stop_signal else signal.SIGINT
        print(f"worker {task.index}: stopped ({time.strftime('%H:%M:%S')})", file=sys.stderr)
        code = 128 + signum
    # Everything is on disk and in the storage: skip the interpreter's teardown of torch and
    # friends (seconds on a busy machine), so that a stopped sweep is gone promptly.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or SIGINT) in the parent."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def stop_signals():
    """In the parent, while the sweep runs: SIGTERM and SIGINT raise :class:`Interrupted`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise Interrupted(signum)

    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for s in old:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def _wait(procs, timeout: float) -> None:
    """Wait until every process in ``procs`` has exited, at most ``timeout`` seconds; a further
    interrupt meanwhile changes nothing (the workers are stopping already)."""
    end = time.monotonic() + timeout
    while True:
        alive = [p for p in procs if p.exitcode is None]  # exitcode reaps an exited child
        left = end - time.monotonic()
        if not alive or left <= 0:
            return
        with contextlib.suppress(KeyboardInterrupt):
            connection.wait([p.sentinel for p in alive], timeout=left)


def stop_workers(procs, grace: float = STOP_GRACE_S) -> None:
    """Stop the workers after an interrupt: they may have had the signal too (a terminal's
    Ctrl-C, ``timeout``, Slurm signal the process group); the others get SIGTERM after a second;
    each records its trial (a training saves a checkpoint) and exits; SIGKILL after ``grace``
    seconds."""
    _wait(procs, 1.0)
    for p in procs:
        if p.exitcode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGTERM)
    _wait(procs, grace)
    for p in procs:
        if p.exitcode is None:
            p.kill()
    for p in procs:
        p.join()


def spawn_workers(tasks: list[WorkerTask], progress, poll_s: float
           ) -> tuple[list[int], set[int], int | None]:
    """Start a worker process per task and watch them until they exit, calling ``progress()``
    every ``poll_s`` seconds; return their exit codes, their pids and the signal that
    interrupted the run (None)."""
    ctx = get_context("spawn")
    procs = [ctx.Process(target=_worker_main, name=f"sweep-worker-{t.index}", args=(t,))
             for t in tasks]
    interrupted = None

    def show():
        nonlocal progress
        if progress is None:
            return
        try:
            progress()
        except Exception as e:  # a view that fails must not leave the workers unwatched
            print(f"progress view off: {type(e).__name__}: {e}", file=sys.stderr)
            progress = None

    try:
        for p in procs:
            p.start()
        while True:
            alive = [p for p in procs if p.exitcode is None]  # exitcode reaps an exited child
            if not alive:
                break
            show()
            connection.wait([p.sentinel for p in alive], timeout=poll_s)
        show()
    except KeyboardInterrupt as e:
        interrupted = getattr(e, "signum", signal.SIGINT)
        stop_workers([p for p in procs if p.pid is not None])
    except BaseException:
        stop_workers([p for p in procs if p.pid is not None])
        raise
    return [p.exitcode for p in procs], {p.pid for p in procs if p.pid}, interrupted

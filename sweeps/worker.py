"""Run a study: create it once, recover what a killed run left, then workers that take trials
until the study reaches its target, or a result that says why it did not.

``run_sweep`` is what ``harness sweep`` calls:

1. the study is created (or loaded) **once**, here in the parent, before any worker starts;
2. recovery (:func:`recover`): a RUNNING trial whose worker is dead is marked FAIL and queued
   again with Optuna's ``RetryHeartbeatStaleTrialCallback`` (:func:`reap`). With an RDB, death is
   Optuna's heartbeat (``fail_stale_trials``: no heartbeat for the grace period, any host); with
   the journal file, it is a process check of this host (the pid is gone, a zombie, or another
   process). Then a grid study queues every grid point that has no COMPLETE, PRUNED, RUNNING or
   WAITING trial (a failed or killed point runs again), and a TPE study the params of trials
   interrupted by Ctrl-C or SIGTERM. COMPLETE and PRUNED trials count toward ``n_trials`` and
   are never redone;
3. ``--workers K``: K spawned processes (one torch thread each), each taking trials
   (:func:`work`) until the study has ``n_trials`` COMPLETE or PRUNED trials. A grid study's
   workers only pop queued points, atomically (the storage's WAITING -> RUNNING), so no point
   runs twice; a TPE worker asks a new trial while fewer than ``n_trials`` are finished or
   running. A worker with nothing to take waits while other workers' trials run whose death it
   can detect (any RDB trial, this host's journal trials), and takes over their points if they
   die. ``workers=0`` works in this process. The parent watches the workers and reports
   progress (trials done / running / target, each running trial's stage and ETA, the best value:
   :mod:`sweeps.progress`);
4. Ctrl-C or SIGTERM (``timeout``, Slurm, container runtimes): the workers record their trials
   as interrupted (training saves a checkpoint) and exit; the parent sends its workers SIGTERM
   after a second, SIGKILL after STOP_GRACE_S; a worker whose parent dies gets SIGTERM;
5. the result says whether the target was reached, and if not, why (failed trials with their
   errors, workers that died, trials still running elsewhere).

Killing a sweep and running the same command again therefore continues it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import sys
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, field, replace
from multiprocessing import connection, get_context
from pathlib import Path
from typing import Any

from envs.procs import stop_with_parent
from harness.config import DEFAULT_PRESET, apply_overrides, make_config
from sweeps.studies import Study, StudyError, get_study

STALE_NO_OWNER_S = 120
"""A RUNNING trial with no worker record (killed within its first instant) counts as stale
after this many seconds."""
POLL_S = 2.0
"""How often an idle worker looks again, and the parent updates its progress view."""
STOP_GRACE_S = 10.0
"""After Ctrl-C or SIGTERM: seconds the workers get to record their trials before SIGKILL."""
REPEAT_S = 5.0
"""A worker ignores a repeated stop signal for this long (the same signal often arrives twice:
from a terminal or ``timeout`` to the whole process group, and from the parent); a later one
stops it at once."""
ERROR_CHARS = 600


# --- worker identity and liveness ----------------------------------------------------------------
def _proc_stat(pid: int) -> tuple[str, str] | None:
    """(state, start time in clock ticks since boot) of a process, from Linux /proc; None if
    there is no such process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return fields[0], fields[19]


def _proc_start(pid: int) -> str:
    """The start time of a process ('' if unknown); with the pid it identifies a process even
    after the pid is reused."""
    st = _proc_stat(pid)
    return st[1] if st else ""


def worker_identity() -> dict[str, Any]:
    pid = os.getpid()
    return {"host": socket.gethostname(), "pid": pid, "start": _proc_start(pid)}


def worker_alive(ident: dict[str, Any]) -> bool | None:
    """Is the worker that owns a trial alive? None: it ran on another host (cannot tell). A
    zombie (exited, not yet reaped by its parent) is dead."""
    if ident.get("host") != socket.gethostname():
        return None
    pid = int(ident.get("pid", -1))
    if pid <= 0:
        return False
    if Path("/proc").is_dir():
        st = _proc_stat(pid)
        if st is None or st[0] in ("Z", "X", "x"):
            return False
        return not ident.get("start") or st[1] == ident["start"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# --- params and counts ---------------------------------------------------------------------------
def _norm(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return v
    return float(v)


def params_key(params: dict[str, Any]) -> str:
    """A canonical key of a param dict (0 and 0.0 are the same point)."""
    return json.dumps({k: _norm(v) for k, v in params.items()}, sort_keys=True, default=str)


def trial_params(t) -> dict[str, Any]:
    """A trial's params; a WAITING (enqueued) trial has them as fixed params only."""
    return dict(t.params) or dict(t.system_attrs.get("fixed_params", {}))


@dataclass(frozen=True)
class Counts:
    done: int
    """COMPLETE + PRUNED (distinct points in a grid study): what counts toward the target."""
    complete: int
    pruned: int
    failed: int
    running: int
    waiting: int


def counts(trials, grid: bool) -> Counts:
    from optuna.trial import TrialState

    n = {s: 0 for s in TrialState}
    for t in trials:
        n[t.state] += 1
    finished = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    done = len({params_key(trial_params(t)) for t in finished}) if grid else len(finished)
    return Counts(done, n[TrialState.COMPLETE], n[TrialState.PRUNED], n[TrialState.FAIL],
                  n[TrialState.RUNNING], n[TrialState.WAITING])


# --- dead workers --------------------------------------------------------------------------------
def reap(study, storage, rdb: bool) -> list[int]:
    """Mark the RUNNING trials of dead workers FAIL and queue each again
    (:func:`sweeps.storage.retry_callback`); return their numbers. With an RDB this is Optuna's
    heartbeat (``fail_stale_trials`` with the storage's retry callback); with the journal file a
    process check of this host's workers (:func:`worker_alive`)."""
    import optuna
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    from sweeps.storage import retry_callback

    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    if not running:
        return []
    if rdb:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)
        now = {t.number: t.state for t in study.get_trials(deepcopy=False)}
        return [t.number for t in running if now.get(t.number) == TrialState.FAIL]
    lost, retry, now = [], retry_callback(), time.time()
    for t in running:
        ident = t.user_attrs.get("worker")
        if ident is None:
            age = now - t.datetime_start.timestamp() if t.datetime_start else 0.0
            dead = age > STALE_NO_OWNER_S
        else:
            dead = worker_alive(ident) is False
        if not dead:
            continue
        try:
            if not storage.set_trial_state_values(t._trial_id, TrialState.FAIL):
                continue
        except UpdateFinishedTrialError:  # another process got there first
            continue
        retry(study, storage.get_trial(t._trial_id))
        lost.append(t.number)
    return lost


def _watchable(trials, rdb: bool) -> list:
    """RUNNING trials whose worker's death this process would detect: with an RDB, every trial
    a sweep worker took (it records a heartbeat when it takes one); with the journal file, this
    host's trials (and trials without a worker, which turn stale)."""
    from optuna.trial import TrialState

    out = []
    for t in trials:
        if t.state != TrialState.RUNNING:
            continue
        ident = t.user_attrs.get("worker")
        if (ident is not None) if rdb else (ident is None or worker_alive(ident) is not None):
            out.append(t)
    return out


# --- recovery at the start of a run ----------------------------------------------------------------
@dataclass
class Recovery:
    stale: list[int] = field(default_factory=list)
    """Numbers of RUNNING trials found dead, marked FAIL and queued again."""
    retried: list[dict[str, Any]] = field(default_factory=list)
    """Params queued again: of lost, failed or interrupted trials."""
    queued: int = 0
    """Points queued in all (the retried ones and grid points that never ran)."""
    done: int = 0
    running: int = 0
    waiting: int = 0
    todo: int = 0
    """Trials left to start: n_target - done - running."""


def recover(study, storage, definition: Study, n_target: int, rdb: bool) -> Recovery:
    """Queue again what a killed or failed run left (see the module doc)."""
    from optuna.trial import TrialState

    rec = Recovery(stale=reap(study, storage, rdb))
    trials = study.get_trials(deepcopy=False)
    by_number = {t.number: t for t in trials}
    rec.retried = [trial_params(by_number[n]) for n in rec.stale]
    c = counts(trials, definition.is_grid)
    rec.done, rec.running, rec.waiting = c.done, c.running, c.waiting
    rec.todo = max(0, n_target - c.done - c.running)
    live = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
    covered = {params_key(trial_params(t)) for t in trials if t.state in live}
    failed: dict[str, Any] = {}  # params key -> the first failed trial worth retrying
    for t in trials:
        if t.state == TrialState.FAIL and set(t.params) == set(definition.space):
            if definition.is_grid or t.user_attrs.get("interrupted"):
                failed.setdefault(params_key(t.params), t)
    if definition.is_grid:  # every point a worker may run is queued: workers only pop
        cands = [p for p in definition.grid_points() if params_key(p) not in covered]
        cands.sort(key=lambda p: params_key(p) not in failed)  # the lost work first
    else:
        cands = [dict(t.params) for k, t in failed.items() if k not in covered]
    for p in cands[:max(0, rec.todo - rec.waiting)]:
        retry_of = failed.get(params_key(p))
        study.enqueue_trial(p, user_attrs={} if retry_of is None else
                            {"retry_of": retry_of.number})
        rec.queued += 1
        if retry_of is not None:
            rec.retried.append(p)
    rec.queued += len(rec.stale)
    return rec


# --- taking and running trials ---------------------------------------------------------------------
class HostLock:
    """An exclusive lock of this host's workers on a study (``flock`` on a file in the sweep
    folder): taking a trial and reaping dead workers' trials are one step at a time here."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fd: int | None = None

    def __enter__(self):
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        os.close(self._fd)  # releases the lock
        self._fd = None
        return False


def _pop_waiting(study, storage, study_id: int) -> int | None:
    """Take a queued trial (WAITING -> RUNNING, atomic in the storage); None if there is none."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    for t in storage.get_all_trials(study_id, deepcopy=False, states=(TrialState.WAITING,)):
        try:
            if storage.set_trial_state_values(t._trial_id, state=TrialState.RUNNING):
                return t._trial_id
        except UpdateFinishedTrialError:
            continue
    return None


def _take(study, storage, definition: Study, n_target: int, study_id: int, since: int = 0):
    """The next trial for this worker, marked with its identity; None if there is none to take:
    the target is met, or (grid) nothing is queued, or (TPE) enough trials are running or have
    failed with an error in this run (trial numbers >= ``since``), so that an objective that
    always fails ends the run rather than asking new trials for ever."""
    import optuna
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    c = counts(trials, definition.is_grid)
    if c.done >= n_target:
        return None
    errors = sum(t.state == TrialState.FAIL and t.number >= since and "error" in t.user_attrs
                 for t in trials)
    if definition.is_grid:
        tid = _pop_waiting(study, storage, study_id)
        if tid is None:
            return None
        trial = optuna.Trial(study, tid)
    elif c.waiting or c.done + c.running + errors < n_target:
        with warnings.catch_warnings():  # ask() outside optimize(), with a heartbeat storage
            warnings.filterwarnings("ignore", message=".*Heartbeat of storage.*")
            trial = study.ask()
    else:
        return None
    if getattr(storage, "get_heartbeat_interval", lambda: None)():
        storage.record_heartbeat(trial._trial_id)  # from now on its death is detectable
    trial.set_user_attr("worker", worker_identity())
    trial.set_user_attr("stage", None)
    return trial


@contextlib.contextmanager
def _heartbeat(storage, trial_id: int):
    """Record the trial's heartbeat every interval while it runs (RDB storages; Optuna's
    ``optimize`` does the same)."""
    interval = getattr(storage, "get_heartbeat_interval", lambda: None)()
    if not interval:
        yield
        return
    stop = threading.Event()

    def beat():
        while True:
            storage.record_heartbeat(trial_id)
            if stop.wait(interval):
                return

    th = threading.Thread(target=beat, name=f"heartbeat-{trial_id}", daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()


def run_trial(study, storage, trial, objective) -> None:
    """Run ``objective(trial)`` and tell the study: COMPLETE, PRUNED, or FAIL with the error in
    the ``error`` user attr (an interrupted trial: ``interrupted``, and the interrupt goes on)."""
    from optuna import TrialPruned
    from optuna.trial import TrialState

    with _heartbeat(storage, trial._trial_id):
        try:
            value = objective(trial)
        except TrialPruned:
            study.tell(trial, state=TrialState.PRUNED)
            return
        except KeyboardInterrupt:
            trial.set_user_attr("interrupted", True)
            study.tell(trial, state=TrialState.FAIL)
            raise
        except Exception as e:  # recorded on the trial; the sweep reports it
            traceback.print_exc()
            trial.set_user_attr("error", f"{type(e).__name__}: {e}"[:ERROR_CHARS])
            study.tell(trial, state=TrialState.FAIL)
            return
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        trial.set_user_attr("error", f"the objective returned {value!r}")
        study.tell(trial, state=TrialState.FAIL)
        return
    study.tell(trial, float(value))


def work(study, storage, definition: Study, objective, n_target: int, *, rdb: bool,
         lock: HostLock, poll_s: float = POLL_S, since: int = 0) -> int:
    """Take and run trials until the study has ``n_target`` finished ones, or until there is
    nothing to take and no running trial to wait for; return the number run here. ``since``:
    the first trial number of this run (see :func:`_take`)."""
    study_id = storage.get_study_id_from_name(study.study_name)
    ran = 0
    while True:
        with lock:
            reap(study, storage, rdb)
            trial = _take(study, storage, definition, n_target, study_id, since)
        if trial is not None:
            run_trial(study, storage, trial, objective)
            ran += 1
            continue
        trials = study.get_trials(deepcopy=False)
        if counts(trials, definition.is_grid).done >= n_target or not _watchable(trials, rdb):
            return ran
        time.sleep(poll_s)  # others' trials run: they may finish the study, or die


# --- worker processes ----------------------------------------------------------------------------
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


def work_study(key: str, storage, definition: Study):
    """The study as a worker loads it. A grid study's workers run queued points only, so its
    sampler is never asked (GridSampler's bookkeeping of points it handed out is not used)."""
    import optuna

    sampler = optuna.samplers.RandomSampler() if definition.is_grid else definition.sampler()
    return optuna.load_study(study_name=key, storage=storage, sampler=sampler,
                             pruner=definition.pruner())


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
    from sweeps.storage import open_storage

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
def _stop_signals():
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


def _fail_orphans(study, storage, pids: set[int]) -> None:
    """Trials still RUNNING under workers of this run that are now gone (killed): FAIL and
    ``interrupted``, so that the next run queues them again at once (with an RDB it would wait
    for the heartbeat's grace period)."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    host = socket.gethostname()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        ident = t.user_attrs.get("worker") or {}
        if ident.get("host") == host and ident.get("pid") in pids:
            with contextlib.suppress(UpdateFinishedTrialError):
                storage.set_trial_user_attr(t._trial_id, "interrupted", True)
                storage.set_trial_state_values(t._trial_id, TrialState.FAIL)


# --- the entry point -----------------------------------------------------------------------------
@dataclass
class SweepResult:
    key: str
    storage: str
    definition: Study
    study: Any  # optuna.Study
    n_target: int
    recovery: Recovery
    workers: int
    exitcodes: list[int]
    wall_s: float
    folder: Path
    notes: list[str] = field(default_factory=list)
    complete: bool = False
    """The study has n_target COMPLETE or PRUNED trials."""
    reasons: list[str] = field(default_factory=list)
    """Why not, when it has not."""
    interrupted: int | None = None
    """The signal that stopped the run (SIGINT, SIGTERM), if one did."""
    logs: list[Path] = field(default_factory=list)
    """The workers' log files."""


def _check_definition(study, definition: Study, preset: str, overrides) -> None:
    want = json.loads(json.dumps({"definition": definition.definition(), "preset": preset,
                                  "overrides": list(overrides)}))
    have = {k: study.user_attrs.get(k) for k in want}
    if have["definition"] is None:
        for k, v in want.items():
            study.set_user_attr(k, v)
        return
    if have != want:
        raise StudyError(f"study {study.study_name!r} in this storage was created with another "
                         f"definition ({have['definition']}); use another --storage or a new "
                         f"study name")


def _fmt_params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in params.items())


def shortfall(study, definition: Study, n_target: int, rdb: bool, pids: set[int],
              exitcodes: list[int]) -> list[str]:
    """Why the study has fewer than ``n_target`` finished trials (empty when it has them)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    c = counts(trials, definition.is_grid)
    if c.done >= n_target:
        return []
    why = [f"{c.done} of {n_target} trials finished ({c.complete} complete, {c.pruned} pruned, "
           f"{c.failed} failed, {c.running} running, {c.waiting} waiting)"]
    host = socket.gethostname()
    for i, code in enumerate(exitcodes):
        if code and code < 0:
            why.append(f"worker {i} was killed by signal {-code}")
        elif code and code not in (130, 143):
            why.append(f"worker {i} exited with code {code}")
    finished = {params_key(trial_params(t)) for t in trials
                if t.state in (TrialState.COMPLETE, TrialState.PRUNED)}
    for t in trials:
        ident = t.user_attrs.get("worker") or {}
        mine = ident.get("host") == host and ident.get("pid") in pids
        if t.state == TrialState.FAIL and mine and params_key(t.params) not in finished:
            err = t.user_attrs.get("error") or (
                "interrupted" if t.user_attrs.get("interrupted") else "its worker died")
            why.append(f"trial {t.number} ({_fmt_params(t.params)}) failed: {err}")
        elif t.state == TrialState.RUNNING and not mine:
            where = f"{ident.get('host', '?')} pid {ident.get('pid', '?')}"
            tell = "" if rdb or ident.get("host") == host else (
                " (another host: with the journal file its worker's death cannot be seen; "
                "use an RDB storage for several machines)")
            why.append(f"trial {t.number} is still running on {where}{tell}")
    return why


def run_sweep(study: str | Study = "default", *, preset: str = DEFAULT_PRESET,
              n_trials: int | None = None, storage: str | None = None, workers: int = 1,
              runs: str | Path | None = None, envs: list[str] | None = None,
              overrides: list[str] | tuple[str, ...] = (), objective=None, progress=None,
              heartbeat: tuple[int, int] | None = None, poll_s: float = POLL_S) -> SweepResult:
    """Run (or continue) a study until ``n_trials`` trials are COMPLETE or PRUNED.

    ``workers`` K >= 1 spawns K worker processes (``objective`` must then be picklable);
    ``workers=0`` runs the trials in this process. ``objective`` defaults to the harness
    objective (:class:`sweeps.objective.Objective`). ``progress(status)``, if given, is called
    every ``poll_s`` seconds while spawned workers run, with a :class:`sweeps.progress.Status`.
    ``heartbeat`` = (interval, grace) seconds of an RDB storage (default
    ``sweeps.storage.HEARTBEAT_S, GRACE_S``). SIGINT and SIGTERM stop the run and its workers
    (``result.interrupted``); ``result.complete`` and ``result.reasons`` tell whether the
    target was reached.
    """
    import optuna

    from envs import env_name
    from harness.runs import runs_root
    from sweeps.objective import make_objective
    from sweeps.progress import snapshot
    from sweeps.storage import GRACE_S, HEARTBEAT_S, is_rdb, open_storage, resolve, study_key
    from sweeps.storage import sweep_dir as sweep_folder

    t0 = time.perf_counter()
    definition = get_study(study) if isinstance(study, str) else study.validate()
    if n_trials is not None and n_trials < 1:
        raise StudyError(f"--n-trials must be >= 1, got {n_trials}")
    if workers < 0:
        raise StudyError(f"--workers must be >= 1, got {workers}")
    try:
        env_list = tuple(env_name(e) for e in (envs or definition.envs))
    except ValueError as e:
        raise StudyError(str(e)) from None
    default_envs = tuple(env_name(e) for e in definition.envs)
    definition = replace(definition, envs=env_list)
    overrides = tuple(overrides or ())
    for e in env_list:  # bad presets and overrides fail here, before any storage is touched
        apply_overrides(make_config(preset, e), list(overrides))
    heartbeat = heartbeat or (HEARTBEAT_S, GRACE_S)
    root = runs_root(runs)
    key = study_key(definition.name, preset, env_list, default_envs, overrides)
    spec = resolve(storage, root, key)
    rdb = is_rdb(spec)
    store = open_storage(spec, heartbeat=heartbeat)
    folder = sweep_folder(root, key)
    folder.mkdir(parents=True, exist_ok=True)
    notes = []
    n_target = n_trials or definition.default_trials()
    if definition.is_grid and n_target > definition.grid_size:
        notes.append(f"n-trials {n_target} capped at the grid size {definition.grid_size}")
        n_target = definition.grid_size
    ostudy = optuna.create_study(study_name=key, storage=store, sampler=definition.sampler(),
                                 pruner=definition.pruner(), direction="maximize",
                                 load_if_exists=True)
    _check_definition(ostudy, definition, preset, overrides)
    lock = HostLock(folder / "workers.lock")
    with lock:
        rec = recover(ostudy, store, definition, n_target, rdb)
    if objective is None:
        objective = make_objective(definition, preset, env_list, root, overrides)
    trials = ostudy.get_trials(deepcopy=False)
    since, wait_for = len(trials), len(_watchable(trials, rdb))
    k = min(workers, max(rec.todo, 1 if wait_for else 0)) if workers else 0
    codes: list[int] = []
    pids: set[int] = set()
    logs: list[Path] = []
    interrupted = None
    with _stop_signals():
        try:
            if workers == 0 and (rec.todo or wait_for):
                pids.add(os.getpid())
                if getattr(objective, "uses_torch", False):
                    from harness.logs import quiet_libraries

                    quiet_libraries()
                work(work_study(key, store, definition), store, definition, objective,
                     n_target, rdb=rdb, lock=lock, poll_s=poll_s, since=since)
            elif k > 0:
                logs = [folder / "logs" / f"worker-{i}.log" for i in range(k)]
                tasks = [WorkerTask(i, spec, key, definition, objective, n_target, heartbeat,
                                    lock.path, logs[i], os.getpid(), poll_s, since)
                         for i in range(k)]
                codes, pids, interrupted = _spawn(
                    tasks, None if progress is None else
                    (lambda: progress(snapshot(ostudy, definition, n_target, k, t0))), poll_s)
                _fail_orphans(ostudy, store, pids)  # trials of killed workers
        except Interrupted as e:
            interrupted = e.signum
        except KeyboardInterrupt:
            interrupted = signal.SIGINT
    table = trials_table(ostudy)
    if len(table):
        tmp = folder / "trials.csv.tmp"
        table.to_csv(tmp, index=False)
        tmp.replace(folder / "trials.csv")
    reasons = shortfall(ostudy, definition, n_target, rdb, pids, codes)
    for i, code in enumerate(codes):
        if code and code < 0 and not reasons:
            notes.append(f"worker {i} was killed by signal {-code}; its trial was run again")
    return SweepResult(key, spec, definition, ostudy, n_target, rec, k, codes,
                       round(time.perf_counter() - t0, 1), folder, notes, complete=not reasons,
                       reasons=reasons, interrupted=int(interrupted) if interrupted else None,
                       logs=logs)


def _spawn(tasks: list[WorkerTask], progress, poll_s: float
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


def trials_table(study):
    """One row per trial: number, state, SR, params, seeds reported, duration, worker."""
    import pandas as pd

    rows = []
    for t in study.get_trials(deepcopy=False):
        dur = (t.datetime_complete - t.datetime_start).total_seconds() \
            if t.datetime_complete and t.datetime_start else None
        rows.append({"number": t.number, "state": t.state.name, "sr": t.value,
                     **{f"params.{k}": v for k, v in trial_params(t).items()},
                     "seeds_done": len(t.intermediate_values), "duration_s": dur,
                     "retry_of": t.user_attrs.get("retry_of",
                                                  t.system_attrs.get("failed_trial")),
                     "error": t.user_attrs.get("error")})
    return pd.DataFrame(rows)

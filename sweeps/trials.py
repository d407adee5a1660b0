"""Taking and running trials: one at a time per host (``HostLock``), queued grid points popped
atomically, new TPE trials asked while the target is not met, each trial's heartbeat recorded
while it runs (RDB storages), its outcome told to the study."""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
import traceback
import warnings
from pathlib import Path

from sweeps.counts import counts, trial_id
from sweeps.liveness import worker_identity
from sweeps.recovery import reap, watchable
from sweeps.studies import Study

POLL_S = 2.0
"""How often an idle worker looks again, and the parent updates its progress view."""
ERROR_CHARS = 600
"""How much of a failed trial's error its ``error`` user attr keeps."""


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
            tid = trial_id(storage, study_id, t.number)
            if storage.set_trial_state_values(tid, state=TrialState.RUNNING):
                return tid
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
        storage.record_heartbeat(trial_id(storage, study_id, trial.number))  # from now on its death is detectable
    trial.set_user_attr("worker", worker_identity())
    trial.set_user_attr("stage", None)
    return trial


@contextlib.contextmanager
def _heartbeat(storage, tid: int):
    """Record the trial's heartbeat every interval while it runs (RDB storages; Optuna's
    ``optimize`` does the same)."""
    interval = getattr(storage, "get_heartbeat_interval", lambda: None)()
    if not interval:
        yield
        return
    stop = threading.Event()

    def beat():
        while True:
            storage.record_heartbeat(tid)
            if stop.wait(interval):
                return

    th = threading.Thread(target=beat, name=f"heartbeat-{tid}", daemon=True)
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

    study_id = storage.get_study_id_from_name(study.study_name)
    with _heartbeat(storage, trial_id(storage, study_id, trial.number)):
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
        if counts(trials, definition.is_grid).done >= n_target or not watchable(trials, rdb):
            return ran
        time.sleep(poll_s)  # others' trials run: they may finish the study, or die


def work_study(key: str, storage, definition: Study):
    """The study as a worker loads it. A grid study's workers run queued points only, so its
    sampler is never asked (GridSampler's bookkeeping of points it handed out is not used)."""
    import optuna

    sampler = optuna.samplers.RandomSampler() if definition.is_grid else definition.sampler()
    return optuna.load_study(study_name=key, storage=storage, sampler=sampler,
                             pruner=definition.pruner())

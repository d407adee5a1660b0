"""Trials whose worker died, and what a new run queues again (see :mod:`sweeps.run`)."""

from __future__ import annotations

import contextlib
import socket
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

from sweeps.counts import counts, params_key, trial_id, trial_params
from sweeps.liveness import worker_alive
from sweeps.storage import retry_callback
from sweeps.studies import Study

STALE_NO_OWNER_S = 120
"""A RUNNING trial with no worker record (killed within its first instant) counts as stale
after this many seconds."""


def reap(study, storage, rdb: bool) -> list[int]:
    """Mark the RUNNING trials of dead workers FAIL and queue each again
    (:func:`sweeps.storage.retry_callback`); return their numbers. With an RDB this is Optuna's
    heartbeat (``fail_stale_trials`` with the storage's retry callback); with the journal file a
    process check of this host's workers (:func:`worker_alive`)."""
    import optuna
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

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
    study_id = storage.get_study_id_from_name(study.study_name)
    for t in running:
        ident = t.user_attrs.get("worker")
        if ident is None:
            age = now - t.datetime_start.timestamp() if t.datetime_start else 0.0
            dead = age > STALE_NO_OWNER_S
        else:
            dead = worker_alive(ident) is False
        if not dead:
            continue
        tid = trial_id(storage, study_id, t.number)
        try:
            if not storage.set_trial_state_values(tid, TrialState.FAIL):
                continue
        except UpdateFinishedTrialError:  # another process got there first
            continue
        retry(study, storage.get_trial(tid))
        lost.append(t.number)
    return lost


def watchable(trials, rdb: bool) -> list:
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


def fail_orphans(study, storage, pids: set[int]) -> None:
    """Trials still RUNNING under workers of this run that are now gone (killed): FAIL and
    ``interrupted``, so that the next run queues them again at once (with an RDB it would wait
    for the heartbeat's grace period)."""
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    host = socket.gethostname()
    study_id = storage.get_study_id_from_name(study.study_name)
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        ident = t.user_attrs.get("worker") or {}
        if ident.get("host") == host and ident.get("pid") in pids:
            tid = trial_id(storage, study_id, t.number)
            with contextlib.suppress(UpdateFinishedTrialError):
                storage.set_trial_user_attr(tid, "interrupted", True)
                storage.set_trial_state_values(tid, TrialState.FAIL)

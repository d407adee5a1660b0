"""Run a study: create it once, recover what a killed run left, then workers that take trials
until the study reaches its target, or a result that says why it did not.

``run_sweep`` is what ``harness sweep`` calls:

1. the study is created (or loaded) **once**, here in the parent, before any worker starts;
2. recovery (:func:`sweeps.recovery.recover`): a RUNNING trial whose worker is dead is marked FAIL and queued
   again with Optuna's ``RetryHeartbeatStaleTrialCallback`` (:func:`sweeps.recovery.reap`). With an RDB, death is
   Optuna's heartbeat (``fail_stale_trials``: no heartbeat for the grace period, any host); with
   the journal file, it is a process check of this host (the pid is gone, a zombie, or another
   process). Then a grid study queues every grid point that has no COMPLETE, PRUNED, RUNNING or
   WAITING trial (a failed or killed point runs again), and a TPE study the params of trials
   interrupted by Ctrl-C or SIGTERM. COMPLETE and PRUNED trials count toward ``n_trials`` and
   are never redone;
3. ``--workers K``: K spawned processes (one torch thread each), each taking trials
   (:func:`sweeps.trials.work`) until the study has ``n_trials`` COMPLETE or PRUNED trials. A grid study's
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

import json
import os
import signal
import socket
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from envs import env_name
from harness.config import DEFAULT_PRESET, apply_overrides, make_config
from harness.runs import runs_root
from sweeps.counts import counts, params_key, trial_params, trials_table
from sweeps.objective import make_objective
from sweeps.progress import snapshot
from sweeps.recovery import Recovery, fail_orphans, recover, watchable
from sweeps.storage import GRACE_S, HEARTBEAT_S, is_rdb, open_storage, resolve, study_key
from sweeps.storage import sweep_dir as sweep_folder
from sweeps.studies import Study, StudyError, get_study
from sweeps.trials import POLL_S, HostLock, work, work_study
from sweeps.worker import Interrupted, WorkerTask, spawn_workers, stop_signals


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
              overrides: list[str] | tuple[str, ...] = (), method: str | None = None,
              objective=None, progress=None,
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
    other = method if method and method != definition.method else ""
    definition = replace(definition, envs=env_list, method=other or definition.method)
    if other:  # another method's SR is the objective (a plug-in's, say): validated as the study's
        definition.validate()
    overrides = tuple(overrides or ())
    clash = sorted(definition.varied_keys & {o.split("=", 1)[0].strip() for o in overrides})
    if clash:  # each trial would set it again, while the study recorded the user's value
        raise StudyError(f"--set {', '.join(clash)}: the study {definition.name} sweeps it "
                         "itself; choose another study or leave the override out")
    for e in env_list:  # bad presets and overrides fail here, before any storage is touched
        apply_overrides(make_config(preset, e), list(overrides))
    heartbeat = heartbeat or (HEARTBEAT_S, GRACE_S)
    root = runs_root(runs)
    key = study_key(definition.name, preset, env_list, default_envs, overrides, other)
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
    since, wait_for = len(trials), len(watchable(trials, rdb))
    k = min(workers, max(rec.todo, 1 if wait_for else 0)) if workers else 0
    codes: list[int] = []
    pids: set[int] = set()
    logs: list[Path] = []
    interrupted = None
    with stop_signals():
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
                codes, pids, interrupted = spawn_workers(
                    tasks, None if progress is None else
                    (lambda: progress(snapshot(ostudy, definition, n_target, k, t0))), poll_s)
                fail_orphans(ostudy, store, pids)  # trials of killed workers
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

"""Run a study: create it once, recover what a killed run left, then K worker processes.

``run_sweep`` is what ``harness sweep`` calls:

1. the study is created (or loaded) **once**, here in the parent, before any worker starts;
2. recovery: a RUNNING trial whose worker is gone (this host, dead pid) is marked FAIL; with an
   RDB, Optuna's heartbeat does the same for dead workers of other machines. Then the work left
   is ``n_trials - (COMPLETE + PRUNED) - RUNNING``: finished trials are never redone. For a grid
   study every grid point without a COMPLETE, PRUNED, RUNNING or WAITING trial is enqueued (a
   failed or killed point is retried; GridSampler alone would count a FAIL as visited); for a TPE
   study the params of killed or interrupted trials are enqueued again;
3. ``--workers K``: K spawned processes (one torch thread each), each running its share of the
   work with ``study.optimize(n_trials=1)`` per trial; enqueued trials are popped atomically by
   the storage, so two workers never run the same one. ``K = 1`` runs in this process.

Killing a sweep and running the same command again therefore continues it.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from harness.config import DEFAULT_PRESET, apply_overrides, make_config
from sweeps.studies import Study, StudyError, get_study

STALE_NO_OWNER_S = 120
"""A RUNNING trial with no worker record (killed within its first instant) counts as stale
after this many seconds."""


# --- worker identity and liveness ----------------------------------------------------------------
def _proc_start(pid: int) -> str:
    """The start time of a process (Linux /proc, clock ticks since boot); '' if unknown. With
    the pid it identifies a process even after the pid is reused."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[1].split()[19]


def worker_identity() -> dict[str, Any]:
    pid = os.getpid()
    return {"host": socket.gethostname(), "pid": pid, "start": _proc_start(pid)}


def worker_alive(ident: dict[str, Any]) -> bool | None:
    """Is the worker that owns a trial alive? None: it ran on another host (cannot tell)."""
    if ident.get("host") != socket.gethostname():
        return None
    pid = int(ident.get("pid", -1))
    if pid <= 0:
        return False
    if Path("/proc").is_dir():
        start = _proc_start(pid)
        return bool(start) and (not ident.get("start") or start == ident["start"])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class TrialRunner:
    """Wraps an objective: records the worker of each trial, and marks a trial interrupted by
    Ctrl-C (Optuna then records it as FAIL) so that a rerun asks it again."""

    def __init__(self, objective):
        self.objective = objective

    def __call__(self, trial) -> float:
        trial.set_user_attr("worker", worker_identity())
        try:
            return self.objective(trial)
        except KeyboardInterrupt:
            trial.set_user_attr("interrupted", True)
            raise


# --- params and recovery -------------------------------------------------------------------------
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


@dataclass
class Recovery:
    stale: list[int] = field(default_factory=list)
    """Numbers of RUNNING trials found dead and marked FAIL."""
    retried: list[dict[str, Any]] = field(default_factory=list)
    """Params enqueued again (failed / killed / missing grid points)."""
    done: int = 0
    running: int = 0
    waiting: int = 0
    todo: int = 0
    """Trials this invocation runs: n_target - done - running."""


def recover(study, storage, definition: Study, n_target: int, rdb: bool) -> Recovery:
    """Mark dead RUNNING trials FAIL and enqueue what must be run again (see module doc)."""
    from optuna.trial import TrialState

    rec = Recovery()
    now = time.time()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        ident = t.user_attrs.get("worker")
        if ident is None:
            age = now - t.datetime_start.timestamp() if t.datetime_start else 0.0
            dead = (not rdb) and age > STALE_NO_OWNER_S
        else:
            dead = worker_alive(ident) is False
        if dead:
            storage.set_trial_user_attr(t._trial_id, "failed", "worker died (RUNNING on restart)")
            storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
            rec.stale.append(t.number)
    trials = study.get_trials(deepcopy=False)
    states = [t.state for t in trials]
    rec.done = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
    rec.running = states.count(TrialState.RUNNING)
    rec.waiting = states.count(TrialState.WAITING)
    rec.todo = max(0, n_target - rec.done - rec.running)
    live = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
    covered = {params_key(trial_params(t)) for t in trials if t.state in live}
    failed: dict[str, Any] = {}  # params key -> the first failed trial worth retrying
    for t in trials:
        if t.state == TrialState.FAIL and set(t.params) == set(definition.space):
            if definition.is_grid or t.number in rec.stale or t.user_attrs.get("interrupted"):
                failed.setdefault(params_key(t.params), t)
    if definition.is_grid and trials:
        cands = [p for p in definition.grid_points() if params_key(p) not in covered]
        # failed points first (the work that was lost), then the never-started ones
        cands.sort(key=lambda p: params_key(p) not in failed)
    else:
        cands = [dict(t.params) for k, t in failed.items() if k not in covered]
    for p in cands[:max(0, rec.todo - rec.waiting)]:
        retry_of = failed.get(params_key(p))
        study.enqueue_trial(p, user_attrs={} if retry_of is None else
                            {"retry_of": retry_of.number})
        rec.retried.append(p)
    return rec


# --- the work loop -------------------------------------------------------------------------------
def _work(study, definition: Study, runner: TrialRunner, share: int, n_target: int) -> int:
    """Run up to ``share`` trials, one ``optimize(n_trials=1)`` each; stop early when the study
    is already full (other machines) or a grid has nothing left to pop."""
    from optuna.trial import TrialState

    ran = 0
    while ran < share:
        trials = study.get_trials(deepcopy=False)
        states = [t.state for t in trials]
        waiting = states.count(TrialState.WAITING)
        taken = sum(s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
                    for s in states)
        if taken >= n_target:
            break
        if definition.is_grid and waiting == 0 and len(trials) >= definition.grid_size:
            break  # a new trial number past the grid would re-evaluate a visited point
        study.optimize(runner, n_trials=1, catch=(Exception,))
        ran += 1
    return ran


def _worker_main(spec: str, key: str, definition: Study, objective, share: int,
                 n_target: int) -> None:
    """Entry point of a spawned worker process."""
    import optuna

    from sweeps.storage import open_storage

    try:
        if getattr(objective, "uses_torch", False):
            from harness.logs import quiet_libraries
            from sweeps.objective import set_single_thread

            set_single_thread()
            quiet_libraries()
        study = optuna.load_study(study_name=key, storage=open_storage(spec),
                                  sampler=definition.sampler(), pruner=definition.pruner())
        _work(study, definition, TrialRunner(objective), share, n_target)
    except KeyboardInterrupt:
        sys.exit(130)


def _spawn(spec: str, key: str, definition: Study, objective, shares: list[int],
           n_target: int) -> list[int]:
    """K spawned worker processes; returns their exit codes."""
    ctx = get_context("spawn")
    procs = [ctx.Process(target=_worker_main, name=f"sweep-worker-{i}",
                         args=(spec, key, definition, objective, share, n_target))
             for i, share in enumerate(shares)]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join()
    except KeyboardInterrupt:  # the workers got the same SIGINT: let them record their trials
        for p in procs:
            p.join(timeout=30)
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join()
        raise
    return [p.exitcode for p in procs]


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


def run_sweep(study: str | Study = "default", *, preset: str = DEFAULT_PRESET,
              n_trials: int | None = None, storage: str | None = None, workers: int = 1,
              runs: str | Path | None = None, envs: list[str] | None = None,
              overrides: list[str] | tuple[str, ...] = (), objective=None) -> SweepResult:
    """Run (or continue) a study until ``n_trials`` trials are COMPLETE or PRUNED.

    ``objective`` defaults to the harness objective (:class:`sweeps.objective.Objective`); it
    must be picklable when ``workers > 1``.
    """
    import optuna

    from envs import env_name
    from harness.runs import runs_root
    from sweeps.objective import make_objective
    from sweeps.storage import is_rdb, open_storage, resolve, study_key, sweep_dir

    t0 = time.perf_counter()
    definition = get_study(study) if isinstance(study, str) else study.validate()
    if n_trials is not None and n_trials < 1:
        raise StudyError(f"--n-trials must be >= 1, got {n_trials}")
    if workers < 1:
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
    root = runs_root(runs)
    key = study_key(definition.name, preset, env_list, default_envs, overrides)
    spec = resolve(storage, root, key)
    store = open_storage(spec)
    notes = []
    n_target = n_trials or definition.default_trials()
    if definition.is_grid and n_target > definition.grid_size:
        notes.append(f"n-trials {n_target} capped at the grid size {definition.grid_size}")
        n_target = definition.grid_size
    ostudy = optuna.create_study(study_name=key, storage=store, sampler=definition.sampler(),
                                 pruner=definition.pruner(), direction="maximize",
                                 load_if_exists=True)
    _check_definition(ostudy, definition, preset, overrides)
    rec = recover(ostudy, store, definition, n_target, is_rdb(spec))
    if objective is None:
        objective = make_objective(definition, preset, env_list, root, overrides)
    k = max(1, min(workers, rec.todo))
    codes: list[int] = []
    if rec.todo > 0:
        shares = [rec.todo // k + (1 if i < rec.todo % k else 0) for i in range(k)]
        if k == 1:
            if getattr(objective, "uses_torch", False):
                from harness.logs import quiet_libraries

                quiet_libraries()
            _work(ostudy, definition, TrialRunner(objective), shares[0], n_target)
        else:
            codes = _spawn(spec, key, definition, objective, shares, n_target)
    folder = sweep_dir(root, key)
    folder.mkdir(parents=True, exist_ok=True)
    table = trials_table(ostudy)
    if len(table):
        tmp = folder / "trials.csv.tmp"
        table.to_csv(tmp, index=False)
        tmp.replace(folder / "trials.csv")
    return SweepResult(key, spec, definition, ostudy, n_target, rec, k, codes,
                       round(time.perf_counter() - t0, 1), folder, notes)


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
                     "retry_of": t.user_attrs.get("retry_of")})
    return pd.DataFrame(rows)

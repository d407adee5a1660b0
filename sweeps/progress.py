"""What a running sweep shows: trials done / running / target, each running trial's stage and
ETA, the best value so far. Computed from the study's storage (so it covers the trials of every
worker and machine on it) and the artifact folders of the running stages; rendered by the CLI
(``harness.cli_sweep``).

A worker publishes, per trial, the user attrs ``stages`` (the kinds of the stages the trial will
run, in order: collect, train, eval), ``stage`` (the running one: ``index`` into ``stages``,
``label``, ``kind``, ``folder``, ``started``, ``steps`` for training) and ``stage_s`` (kind and
seconds of each finished stage); see :class:`sweeps.objective.Objective`. The ETA of a running
trial is the rest of its current stage (from its progress when the folder shows it: training
steps in ``metrics.csv``, evaluation seeds written; else from the typical time of that kind of
stage) plus the typical time of each stage still to come, where "typical" is the median of the
finished stages of that kind in this study. Unknown until a stage of each kind has finished.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sweeps.counts import counts, trial_params


@dataclass(frozen=True)
class RunningTrial:
    number: int
    params: dict[str, Any]
    stage: str
    """The running stage (``train pusht rwm s0``), or ``starting``."""
    index: int
    """Its position among the trial's stages (0-based)."""
    stages: int
    fraction: float | None
    """How much of the running stage is done, when its folder shows it."""
    elapsed_s: float
    eta_s: float | None
    eta_partial: bool
    """``eta_s`` is a lower bound (a later stage's time is not known yet)."""
    worker: str


@dataclass(frozen=True)
class Status:
    key: str
    n_target: int
    done: int
    complete: int
    pruned: int
    failed: int
    waiting: int
    running: list[RunningTrial] = field(default_factory=list)
    best: tuple[int, float, dict[str, Any]] | None = None
    """(number, value, params) of the best complete trial."""
    elapsed_s: float = 0.0
    eta_s: float | None = None
    """Of the whole sweep: the running trials' ETAs and the typical trial time for the rest."""
    eta_partial: bool = False


def last_step(path: Path) -> float | None:
    """The ``step`` of the last row of a metrics CSV (None if it has none yet)."""
    try:
        with open(path, "rb") as f:
            header = f.readline().decode(errors="replace").strip().split(",")
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 4096))
            tail = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    if "step" not in header:
        return None
    col = header.index("step")
    for line in reversed(tail):
        try:
            return float(line.split(",")[col])
        except (IndexError, ValueError):  # the header, a partial first line, an empty cell
            continue
    return None


def stage_fraction(stage: dict[str, Any]) -> float | None:
    """How far a running stage is, read from its artifact folder: the last logged step of
    ``metrics.csv`` over the training steps; the evaluation seeds written over all of them."""
    folder = Path(stage.get("folder") or "")
    if stage.get("kind") == "train" and stage.get("steps"):
        step = last_step(folder / "metrics.csv")
        return 0.0 if step is None else min(1.0, step / stage["steps"])
    if stage.get("kind") == "eval" and stage.get("seeds"):
        return min(1.0, len(list(folder.glob("seed*.parquet"))) / stage["seeds"])
    return None


def _typical(trials) -> dict[str, float]:
    """Median seconds of each kind of finished stage, over the study's trials."""
    by_kind: dict[str, list[float]] = {}
    for t in trials:
        for kind, s in t.user_attrs.get("stage_s") or []:
            by_kind.setdefault(kind, []).append(float(s))
    return {k: statistics.median(v) for k, v in by_kind.items()}


def trial_eta(stage: dict[str, Any] | None, kinds: list[str], typical: dict[str, float],
              fraction: float | None, now: float) -> tuple[float | None, bool]:
    """(seconds left in a running trial or None, whether that is a lower bound: the time of a
    later stage is not known yet)."""
    if not stage:
        return None, False
    spent = max(0.0, now - float(stage.get("started", now)))
    kind = stage.get("kind")
    if fraction is not None and fraction > 0.02:
        left = spent * (1 - fraction) / fraction
    elif kind in typical:
        left = max(0.0, typical[kind] - spent)
    else:
        return None, False
    partial = False
    for later in kinds[int(stage.get("index", 0)) + 1:]:
        if later in typical:
            left += typical[later]
        else:
            partial = True
    return left, partial


def snapshot(study, definition, n_target: int, workers: int, t0: float) -> Status:
    """The sweep's status now (``t0``: its ``time.perf_counter()`` at start)."""
    from optuna.trial import TrialState


    trials = study.get_trials(deepcopy=False)
    c = counts(trials, definition.is_grid)
    typical = _typical(trials)
    now = time.time()
    running = []
    for t in trials:
        if t.state != TrialState.RUNNING:
            continue
        stage = t.user_attrs.get("stage") or {}
        kinds = list(t.user_attrs.get("stages") or [])
        frac = stage_fraction(stage) if stage else None
        ident = t.user_attrs.get("worker") or {}
        start = t.datetime_start.timestamp() if t.datetime_start else now
        eta, partial = trial_eta(stage, kinds, typical, frac, now)
        running.append(RunningTrial(
            t.number, trial_params(t), stage.get("label", "starting"), int(stage.get("index", 0)),
            max(1, len(kinds)), frac, now - start, eta, partial,
            f"{ident.get('host', '?')}:{ident.get('pid', '?')}"))
    best = None
    done = [t for t in trials if t.state == TrialState.COMPLETE and t.value is not None]
    if done:
        b = max(done, key=lambda t: t.value)
        best = (b.number, float(b.value), trial_params(b))
    durations = [(t.datetime_complete - t.datetime_start).total_seconds() for t in trials
                 if t.state in (TrialState.COMPLETE, TrialState.PRUNED)
                 and t.datetime_complete and t.datetime_start]
    eta = None
    left = max(0, n_target - c.done - len(running))
    if all(r.eta_s is not None for r in running) and (durations or not left):
        per = statistics.median(durations) if durations else 0.0
        eta = (sum(r.eta_s for r in running) + left * per) / max(1, workers, len(running))
        eta = max(eta, max((r.eta_s for r in running), default=0.0))
    return Status(study.study_name, n_target, c.done, c.complete, c.pruned, c.failed, c.waiting,
                  running, best, time.perf_counter() - t0, eta,
                  any(r.eta_partial for r in running))

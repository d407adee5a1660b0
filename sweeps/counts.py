"""What a study's trials amount to: their params (a grid point is its params), the counts
toward the target, Optuna's storage id of a trial, and the table written after a run."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any


def trial_id(storage, study_id: int, number: int) -> int:
    """The storage's id of trial ``number`` of the study ``study_id`` (Optuna's public storage
    API; ``storage.get_study_id_from_name(study.study_name)`` gives the study's id)."""
    return storage.get_trial_id_from_study_id_trial_number(study_id, number)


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

"""The objective of every study: the evaluation SR of the harness pipeline, called in-process.

For a trial's params the objective builds one config per env (preset, then the sweep's ``--set``
overrides, then the trial's overrides), and for each training seed in turn it builds the
evaluation cell in this process with the harness runner (:func:`harness.scheduler.build`:
collect, train, evaluate, each skipped when complete). After each seed it reports the running
mean of the macro SR (``trial.report(sr, step=i)``, as cleanrl's tuner does) so that the pruner
can stop a poor trial after its first seed. Every artifact is content-addressed: a trial that
only changes ``plan.h`` reuses the trained model and the dataset, and a retried trial reuses what
its first attempt finished. Trials of parallel workers that need the same artifact wait on the
stage's lock rather than build it twice.

Per-trial user attrs: ``overrides`` and ``cells`` (env, seed, SR, hard-goal SR, model and eval
folders and their config hashes) and ``sr_per_seed`` (macro SR after each seed); for the sweep's
progress view (:mod:`sweeps.progress`) ``stages`` (the kinds of the stages left to build when
the trial started), ``stage`` (the one running) and ``stage_s`` (seconds of each finished one).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from harness.config import Config, apply_overrides, make_config, stable_hash
from harness.rows import read_rows
from harness.runs import eval_key, model_dir, model_key
from harness.scheduler import build, cell_jobs, merge
from harness.stages import is_done
from reports.aggregate import per_checkpoint
from sweeps.studies import Study


def cell_sr(episodes) -> tuple[float, float]:
    """(SR %, hard-goal SR %) of one (env, training seed) cell, aggregated as the report does
    (``reports.aggregate.per_checkpoint``: the mean over eval seeds of the per-eval-seed
    success rate)."""
    one = episodes.assign(env="", method="", train_seed=0)
    sr = float(per_checkpoint(one).sr.iloc[0])
    hard = per_checkpoint(one, hard_only=True)
    return sr, float(hard.sr.iloc[0]) if len(hard) else math.nan


@dataclass(frozen=True)
class Objective:
    """Picklable objective (spawned workers receive it): macro SR over ``envs`` in percent."""

    study: Study
    preset: str
    envs: tuple[str, ...]
    runs: str
    overrides: tuple[str, ...] = ()
    uses_torch: ClassVar[bool] = True
    """Workers set one torch thread before the first trial."""

    def configs(self, params: dict[str, Any]) -> dict[str, Config]:
        trial_over = self.study.overrides(params)
        return {e: apply_overrides(make_config(self.preset, e), list(self.overrides) + trial_over)
                for e in self.envs}

    def __call__(self, trial) -> float:
        import optuna

        runs, method = Path(self.runs), self.study.method
        params = self.study.suggest(trial)
        cfgs = self.configs(params)
        seeds = self.study.train_seeds(params, cfgs[self.envs[0]])
        trial.set_user_attr("overrides", list(self.overrides) + self.study.overrides(params))
        trial.set_user_attr("train_seeds", seeds)
        plan = merge([j for seed in seeds for cfg in cfgs.values()
                      for j in cell_jobs(cfg, method, seed, runs, "eval")])
        plan = [j for j in plan if not is_done(j.kind, j.folder)]
        trial.set_user_attr("stages", [j.kind for j in plan])
        progress = _StageLog(trial, plan)
        cells: list[dict[str, Any]] = []
        per_seed: list[float] = []
        sr_so_far = math.nan
        for i, seed in enumerate(seeds):
            srs = []
            for env, cfg in cfgs.items():
                edir = progress.build(cfg, method, seed, runs)
                mdir = model_dir(cfg, method, seed, runs)
                sr, sr_hard = cell_sr(read_rows("eval", edir)[["eval_seed", "success", "hard"]])
                srs.append(sr)
                cells.append({"env": env, "seed": seed, "sr": sr, "sr_hard": sr_hard,
                              "model": str(mdir), "eval": str(edir),
                              "model_hash": stable_hash(model_key(cfg, method, seed)),
                              "eval_hash": stable_hash(eval_key(cfg, method, seed))})
            per_seed.append(sum(srs) / len(srs))
            sr_so_far = sum(per_seed) / len(per_seed)
            trial.set_user_attr("cells", cells)
            trial.set_user_attr("sr_per_seed", per_seed)
            trial.report(sr_so_far, step=i)
            if i < len(seeds) - 1 and trial.should_prune():
                raise optuna.TrialPruned(f"SR {sr_so_far:.1f} after {i + 1} of {len(seeds)} "
                                         f"seeds is below the median")
        return sr_so_far


class _StageLog:
    """Tells the trial which stage of a cell runs and how long each took (the ``stage`` and
    ``stage_s`` user attrs) while ``harness.scheduler.build`` builds the cell in this process
    (the same loop, pre-run checks and executor interface as ``harness run``)."""

    def __init__(self, trial, plan):
        self.trial = trial
        self.index = {j.folder: i for i, j in enumerate(plan)}
        self.times: list[tuple[str, float]] = []

    def started(self, j) -> None:
        c = j.cfg
        self.trial.set_user_attr("stage", {
            "label": j.label(), "kind": j.kind, "folder": str(j.folder),
            "index": self.index.get(j.folder, 0), "started": time.time(),
            "steps": c.train.max_steps if j.kind == "train" and c.train.epochs == 0 else None,
            "seeds": len(c.eval.eval_seeds) if j.kind == "eval" else None})

    def ended(self, j, outcome) -> None:
        if outcome.ok:
            self.times.append((j.kind, outcome.wall_s))
            self.trial.set_user_attr("stage_s", self.times)

    def build(self, cfg: Config, method: str, seed: int, runs: Path) -> Path:
        return build(cfg, method, seed, runs, "eval", on_start=self.started, on_end=self.ended)


def make_objective(study: Study, preset: str, envs, runs: Path, overrides=()) -> Objective:
    return Objective(study, preset, tuple(envs), str(Path(runs).resolve()), tuple(overrides))


def set_single_thread() -> None:
    """One torch (and BLAS) thread in this process: K workers share K cores."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    import torch

    torch.set_num_threads(1)

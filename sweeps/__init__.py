"""Optuna sweeps over the harness runner (the ablation experiments live in
``harness.experiments``).

- :mod:`sweeps.studies`: the named studies (search spaces, sampler, pruner) and their validation;
- :mod:`sweeps.objective`: the objective, the evaluation SR of cells built in-process by
  ``harness.scheduler.build`` (cached datasets and checkpoints are reused);
- :mod:`sweeps.storage`: the embedded journal-file storage, or an RDB URL for many machines;
- :mod:`sweeps.run`: ``run_sweep`` (create once, recover, K worker processes that take trials
  until the target is reached, SIGTERM, a result that says why not), built on
  :mod:`sweeps.recovery` (dead workers' trials, what is queued again), :mod:`sweeps.trials`
  (taking and running trials), :mod:`sweeps.worker` (the worker processes),
  :mod:`sweeps.liveness` (whether a trial's worker is alive) and :mod:`sweeps.counts` (params,
  counts toward the target, the trials table);
- :mod:`sweeps.progress`: what a running sweep shows (trials, stages, ETAs, the best value).

Importing this package imports nothing heavy (no optuna, no torch).
"""

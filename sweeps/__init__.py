"""Optuna sweeps over the harness pipeline, and the paper's ablation experiments.

- :mod:`sweeps.studies`: the named studies (search spaces, sampler, pruner) and their validation;
- :mod:`sweeps.objective`: the objective, the evaluation SR computed in-process by
  ``harness.pipeline`` (cached datasets and checkpoints are reused);
- :mod:`sweeps.storage`: the embedded journal-file storage, or an RDB URL for many machines;
- :mod:`sweeps.worker`: ``run_sweep`` (create once, recover, K worker processes, resume);
- :mod:`sweeps.experiments`: ``harness run table3`` and ``harness run closeloop``.

Importing this package imports nothing heavy (no optuna, no torch).
"""

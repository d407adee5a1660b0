"""Frozen-encoder probes: features (encoded z and constructed z~, cached), the state and action
MLP probes with R^2 on an episode-split validation set, and physical-state decoding strips.

``probes.run.probe(pcfg, run_dir, ds, out, ...)`` probes the model of one finished run folder;
the harness's ``probes`` experiment and ``harness probe`` call it. Nothing here imports the
harness: outputs go to the paths given, progress to the callback given.
"""

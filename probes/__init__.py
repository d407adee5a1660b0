"""Frozen-encoder probes: features (encoded z and constructed z~, cached), the state and action
MLP probes with R^2 on an episode-split validation set, and physical-state decoding strips.

``probes.run.probe(cfg, method, seed, runs)`` probes one model; ``probes.run.run_probes`` is
``harness run probes``; ``harness probe --env ENV`` is the one-model command.
"""

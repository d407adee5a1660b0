"""The registry of methods: which module trains each learned method, which config sections it
reads, which planner plans with it; and the reference rows that need no training.

Adding a method is a module in ``models/`` (a ``WorldModelModule`` subclass and a planner
factory ``planner(module, plan, *, seed, device)``) plus one entry here; the harness derives its
training, evaluation, cache keys and experiment cells from the entry. Entry points are strings,
so importing this module imports no torch.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """A learned method."""

    name: str
    module: str
    """``package.module:Class`` of its LightningModule."""
    planner: str
    """``package.module:function``: ``planner(module, plan, *, seed, device) -> Planner``."""
    section: str
    """Its own config section (``models.config``); the module also reads ``model`` and
    ``train``."""
    plan_fields: tuple[str, ...] = ()
    """The ``plan`` fields its planner reads."""
    ignores: tuple[str, ...] = ()
    """``model`` fields it does not read (left out of its cache keys)."""
    trains_on: str = ""
    """A method whose trained model (same data, seed and shared sections) this one is trained
    on, e.g. GC-IDM on the frozen LeWM."""


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("rwm", "models.lit:RWMModule", "models.planners:rwm_planner", "rwm",
           plan_fields=("h", "horizon")),
    Method("lewm", "models.lewm:LeWMModule", "models.lewm:cem_planner", "lewm",
           plan_fields=("cem_samples", "cem_iters", "cem_topk", "cem_horizon", "cem_receding"),
           ignores=("latent_norm",)),
    Method("gcidm", "models.gcidm:GCIDMModule", "models.gcidm:gcidm_planner", "gcidm",
           ignores=("latent_norm",), trains_on="lewm"),
    Method("oracle", "models.oracle:OracleModule", "models.oracle:oracle_planner", "rwm",
           plan_fields=("h", "horizon"),
           ignores=("encoder", "latent_dim", "cnn_width", "latent_norm")),
)}
"""Learned methods by name (the order of Table 1's columns of work)."""

LIBERO_METHODS: dict[str, str] = {
    "rwm_libero": "models.libero:RWMLiberoModule",
    "bc_libero": "models.libero:BCModule",
}
"""Table 2's learned rows on LIBERO-Goal (``harness.table2``): RWM with the delta predictor and
the behaviour-cloning reference. Task-conditioned, not goal-image methods, so not in METHODS."""

REFERENCES: tuple[str, ...] = ("random", "noop")
"""Reference rows measured under the same protocol, untrained
(``models.planners.reference_planner``)."""


def load(path: str):
    """The object at a ``package.module:attr`` entry point."""
    mod, attr = path.split(":")
    return getattr(importlib.import_module(mod), attr)


def method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return METHODS[name]


def module_class(name: str):
    """The LightningModule class of a learned method."""
    return load(method(name).module)

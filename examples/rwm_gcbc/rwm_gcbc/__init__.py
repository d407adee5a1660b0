"""GCBC, an example plug-in method of the RWM harness (``docs/plugins.md``).

Goal-conditioned behaviour cloning: a one-step, model-free policy pi(a_i | z_i, z_{i+j}, j) whose
encoder and head are trained together on the offline data with hindsight goals (a later frame of
the same segment as the goal, the action block taken at the start as the target). No world model,
no planning: the same encoder settings as every method (pixels or, with ``model.encoder=mlp``, the
probe state), the same protocol, floors and report.

This module is what the entry point names: light (no torch), so the harness reads it at start-up.
"""

from models.methods import Method

METHOD = Method(
    "gcbc",
    module="rwm_gcbc.model:GCBCModule",
    planner="models.gcidm:gcidm_planner",  # acts every env step, as GC-IDM: first action only
    section="gcbc",
    section_class="rwm_gcbc.config:GCBCConfig",
    ignores=(),
)

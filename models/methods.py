"""The registry of methods: which module trains each learned method, which config sections it
reads, which planner plans with it; and the reference rows that need no training.

Adding a method is a module in ``models/`` (a ``WorldModelModule`` subclass and a planner
factory ``planner(module, plan, *, seed, device)``) plus one entry here; the harness derives its
training, evaluation, cache keys and experiment cells from the entry. Entry points are strings,
so importing this module imports no torch.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field, replace

from envs import env_spec
from envs.plugins import when_envs_loaded
from models.config import PIXEL_ENCODERS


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
    data: str = "models.data:SegmentDataModule"
    """``package.module:Class`` of the LightningDataModule it trains on (the constructor of
    ``models.data.SegmentDataModule``)."""
    section_class: str = ""
    """A plug-in's own config section: ``package.module:Class`` of its pydantic model (an
    ``envs.config.Section`` with a docstring per field), added to the config as ``section``
    (``--set <section>.<field>=...``). Empty for a section the harness has (rwm, lewm, gcidm)."""
    package: str = field(default="", compare=False)
    """``name==version`` of the plug-in package that registered it ("" for a built-in one); it
    enters the method's cache keys and each of its rows' provenance."""


ENCODER_FIELDS = ("encoder", "latent_dim", "cnn_width", "mlp_hidden", "mlp_layers",
                  "latent_norm")
"""The ``model`` fields of the learned encoder (the state oracles have none)."""
ENCODER_ONLY = {"cnn_width": ("cnn",), "mlp_hidden": ("mlp",), "mlp_layers": ("mlp",)}
"""``model`` fields read by one kind of encoder only (left out of the keys of the others)."""

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("rwm", "models.lit:RWMModule", "models.planners:rwm_planner", "rwm",
           plan_fields=("h", "horizon")),
    Method("lewm", "models.lewm:LeWMModule", "models.lewm:cem_planner", "lewm",
           plan_fields=("cem_samples", "cem_iters", "cem_topk", "cem_horizon", "cem_receding"),
           ignores=("latent_norm",)),
    Method("gcidm", "models.gcidm:GCIDMModule", "models.gcidm:gcidm_planner", "gcidm",
           ignores=("latent_norm",), trains_on="lewm"),
    Method("oracle", "models.oracle:OracleModule", "models.oracle:oracle_planner", "rwm",
           plan_fields=("h", "horizon"), ignores=ENCODER_FIELDS),
    Method("oracle_gc", "models.oracle:OracleGCModule", "models.gcidm:gcidm_planner", "gcidm",
           ignores=ENCODER_FIELDS),
)}
"""Learned methods by name (the order of Table 1's columns of work), then the plug-ins'."""

BUILTIN_METHODS: tuple[str, ...] = tuple(METHODS)
"""The harness's own learned methods: what an experiment runs when no ``--method`` is given (a
plug-in's method runs when it is named, so installing one never changes the default tables)."""
BUILTIN_SECTIONS = ("rwm", "lewm", "gcidm")
"""The method sections of the harness's config (``models.config``)."""
SECTION_CLASSES: dict[str, type] = {}
"""A plug-in section's name -> its pydantic class (``harness.config.Config`` adds it)."""

LIBERO_METHODS: dict[str, Method] = {m.name: m for m in (
    Method("rwm_libero", "models.libero:RWMLiberoModule", "models.libero:LiberoPolicy", "model",
           data="models.libero:LiberoDataModule"),
    Method("bc_libero", "models.libero:BCModule", "models.libero:LiberoPolicy", "model",
           data="models.libero:LiberoDataModule"),
)}
"""Table 2's learned rows on LIBERO-Goal: RWM with the delta predictor and the behaviour-cloning
reference. Task-conditioned, not goal-image methods, so not in METHODS; their only section is
``model`` (``models.config.LiberoModelConfig``), their planner the closed-loop policy."""

LIBERO_REFERENCES: tuple[str, ...] = ("random", "noop", "scripted")
"""Table 2's untrained rows: its floors (uniform random actions, the zero action) and its
ceiling (the scripted expert that collected the demonstrations, without its noise)."""

REFERENCES: tuple[str, ...] = ("random", "noop")
"""Reference rows measured under the same protocol, untrained
(``models.planners.reference_planner``)."""


def load(path: str):
    """The object at a ``package.module:attr`` entry point."""
    mod, attr = path.split(":")
    return getattr(importlib.import_module(mod), attr)


def method(name: str) -> Method:
    if name in LIBERO_METHODS:
        return LIBERO_METHODS[name]
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    return METHODS[name]


def learned(name: str) -> bool:
    """Is ``name`` a trained method (a goal-image one or Table 2's), not a reference row?"""
    return name in METHODS or name in LIBERO_METHODS


def reads_frames(name: str, model) -> bool:
    """Whether the method, with the ``model`` section ``model``, reads frames (a pixel
    encoder), rather than probe states (a state encoder, the state oracles)."""
    if name in LIBERO_METHODS:  # the state variant of Table 2 reads LIBERO's qpos
        return model.encoder != "mlp"
    return "encoder" not in method(name).ignores and model.encoder in PIXEL_ENCODERS


def encoder_inputs(name: str, model, env: str) -> dict:
    """The constructor arguments a method's state encoder needs (the env's probe-state size and
    angle indices); none for pixel encoders, the oracles and Table 2's methods."""
    if name in LIBERO_METHODS:
        return {}
    if "encoder" in method(name).ignores or model.encoder in PIXEL_ENCODERS:
        return {}

    spec = env_spec(env)
    return {"obs_dim": spec.probe_state_dim, "obs_angles": tuple(spec.probe_angles)}


def model_fields(name: str, model: dict) -> dict:
    """The ``model`` fields (plain values) that a method's training reads: less those it
    ignores and those of another kind of encoder (its cache key)."""
    ignores = method(name).ignores
    return {k: v for k, v in model.items() if k not in ignores
            and model.get("encoder") in ENCODER_ONLY.get(k, (model.get("encoder"),))}


def module_class(name: str):
    """The LightningModule class of a learned method."""
    return load(method(name).module)


# --- plug-ins (envs.plugins) ----------------------------------------------------------------------
def _check_plugin(m) -> str:
    from envs.config import Section
    from envs.plugins import require
    from models.config import PlanConfig

    require(m, Method, ("name", "module", "planner", "section"))
    bad = [f for f in m.plan_fields if f not in PlanConfig.model_fields]
    if bad:
        raise ValueError(f"plan_fields {', '.join(bad)} are not plan fields (choose from "
                         f"{', '.join(PlanConfig.model_fields)})")
    if m.trains_on and m.trains_on not in METHODS:
        raise ValueError(f"trains_on {m.trains_on!r} is not a method")
    if m.section in BUILTIN_SECTIONS or m.section in ("model", "train", "plan", "data", "eval",
                                                       "probe"):
        if m.section_class:
            raise ValueError(f"section {m.section!r} is the harness's own; name its own "
                             "section otherwise, or drop section_class to read the harness's")
        return m.name
    if not m.section_class:
        raise ValueError(f"section {m.section!r} needs its section_class "
                         "(package.module:Class of a pydantic envs.config.Section)")
    try:
        cls = load(m.section_class)
    except Exception as e:
        raise ValueError(f"section_class {m.section_class!r} cannot be imported "
                         f"({type(e).__name__}: {e})") from None
    if not (isinstance(cls, type) and issubclass(cls, Section)):
        raise TypeError(f"section_class {m.section_class!r} is not an envs.config.Section")
    known = SECTION_CLASSES.get(m.section)
    if known is not None and known is not cls:
        raise ValueError(f"section {m.section!r} is another plug-in's; name it otherwise")
    SECTION_CLASSES[m.section] = cls
    return m.name


def _register_plugins() -> None:
    from envs.plugins import load as load_plugins

    taken = set(METHODS) | set(LIBERO_METHODS) | set(REFERENCES) | set(LIBERO_REFERENCES)
    for m, pkg in load_plugins("methods", _check_plugin, taken):
        METHODS[m.name] = replace(m, package=pkg)


def plugin_methods() -> dict[str, Method]:
    """The learned methods that plug-ins registered."""
    return {k: m for k, m in METHODS.items() if m.package}


when_envs_loaded(_register_plugins)

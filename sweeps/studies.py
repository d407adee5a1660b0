"""Named Optuna studies: which envs a study measures, its search space, its sampler and pruner.

A search space maps a parameter to a **list** of choices (categorical) or a **(low, high)** range
(:class:`Range`, or a plain tuple ``(low, high)`` / ``(low, high, "log")``) whose type is the
config field's type. A parameter is a config key ``section.field`` (any int, float, bool or str
field of :class:`harness.config.Config`) or one of two special names:

- ``seed``: the training seed of the trial (instead of every ``eval.train_seeds``);
- ``loss_set``: a name of Table 3's loss sets (``harness.experiments.LOSS_SETS``), setting
  ``rwm.loss_int/loss_enc/loss_consist``.

A study whose parameters are all lists is a grid (:class:`optuna.samplers.GridSampler`, every
point once); any range makes it a TPE study. Every study prunes with a
:class:`optuna.pruners.MedianPruner` on the SR reported after each training seed.

Bad definitions (unknown study or key, empty choice list, a value of the wrong type, a bad range)
raise :class:`StudyError`, a ``ConfigError``, which the CLI prints as one line with exit code 2.
"""

from __future__ import annotations

import itertools
import math
import typing
from dataclasses import dataclass, field
from typing import Any

from envs import env_name
from harness.config import (
    DEFAULT_PRESET,
    PAPER_TRAIN_SEEDS,
    Config,
    ConfigError,
    apply_overrides,
    field_info,
    make_config,
)
from harness.experiments import H_VALUES, LOSS_SETS, loss_set_overrides
from models.methods import METHODS

SEED_PARAM = "seed"
LOSS_SET_PARAM = "loss_set"
SPECIAL_PARAMS = (SEED_PARAM, LOSS_SET_PARAM)
DEFAULT_TPE_TRIALS = 20
"""``--n-trials`` default of a study with a range (a grid defaults to its size)."""


class StudyError(ConfigError):
    """An unknown study, or a study definition that cannot run (bad key, choices or range)."""


@dataclass(frozen=True)
class Range:
    """A numeric range ``[low, high]`` (int or float, from the config field's type)."""

    low: float
    high: float
    log: bool = False
    """Sample on a log scale (low must be > 0)."""


def _field_type(key: str) -> type:
    """The Python type of a config key ``section.field`` (or a special parameter); a
    ``Literal`` of strings counts as ``str``."""
    if key == SEED_PARAM:
        return int
    if key == LOSS_SET_PARAM:
        return str
    try:
        typ = field_info(key).annotation
    except ConfigError as e:
        raise StudyError(f"bad search-space key {key!r} ({e}; or one of "
                         f"{', '.join(SPECIAL_PARAMS)})") from None
    if typing.get_origin(typ) is typing.Literal and all(isinstance(a, str)
                                                         for a in typing.get_args(typ)):
        typ = str
    if typ not in (int, float, bool, str):
        raise StudyError(f"search-space key {key!r} has type {typ}, which a sweep cannot vary "
                         f"(only int, float, bool and str fields)")
    return typ


def _type_ok(value: Any, typ: type) -> bool:
    if typ is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if typ is int:
        return isinstance(value, int)
    if typ is float:
        return isinstance(value, (int, float)) and math.isfinite(value)
    return isinstance(value, str)


def format_value(value: Any) -> str:
    """A choice as the right-hand side of a ``section.field=value`` override."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _as_range(key: str, spec: Any) -> Range | None:
    if isinstance(spec, Range):
        return spec
    if isinstance(spec, tuple):
        if len(spec) == 2 or (len(spec) == 3 and spec[2] in ("log", "linear")):
            return Range(spec[0], spec[1], log=len(spec) == 3 and spec[2] == "log")
        raise StudyError(f"bad range for {key!r}: {spec!r}; expected (low, high) or "
                         f"(low, high, 'log')")
    return None


def validate_space(space: dict[str, Any], env: str = "pusht") -> None:
    """Check every key, choice and range (against ``env``'s config); raise :class:`StudyError`
    naming the problem."""
    if not isinstance(space, dict) or not space:
        raise StudyError("a search space must be a non-empty dict of parameter -> choices")
    for key, spec in space.items():
        typ = _field_type(key)
        rng = _as_range(key, spec)
        if rng is not None:
            if typ not in (int, float):
                raise StudyError(f"{key!r} is a {typ.__name__} field: give a list of choices, "
                                 f"not a range")
            for bound in (rng.low, rng.high):
                if not _type_ok(bound, typ):
                    raise StudyError(f"bad range bound {bound!r} for {key!r}: expected "
                                     f"{typ.__name__}")
            if not rng.low < rng.high:
                raise StudyError(f"bad range for {key!r}: low {rng.low} must be < high {rng.high}")
            if rng.log and rng.low <= 0:
                raise StudyError(f"bad log range for {key!r}: low must be > 0")
            checks = [rng.low, rng.high]
        elif isinstance(spec, list):
            if not spec:
                raise StudyError(f"empty choice list for {key!r}")
            if len(set(map(repr, spec))) != len(spec):
                raise StudyError(f"duplicate choices for {key!r}: {spec!r}")
            for v in spec:
                if not _type_ok(v, typ):
                    raise StudyError(f"bad choice {v!r} for {key!r}: expected {typ.__name__}")
            checks = spec
        else:
            raise StudyError(f"bad search space for {key!r}: {spec!r}; expected a list of "
                             f"choices or a (low, high) range")
        base = make_config(DEFAULT_PRESET, env)
        for v in checks:  # the config's own validation (plan.h >= 1, known encoder, ...)
            if key == SEED_PARAM:
                if v < 0:
                    raise StudyError(f"bad choice {v!r} for {key!r}: seeds must be >= 0")
            elif key == LOSS_SET_PARAM:
                if v not in LOSS_SETS:
                    raise StudyError(f"unknown loss set {v!r}; choose from "
                                     f"{', '.join(LOSS_SETS)}")
            else:
                try:
                    apply_overrides(base, [f"{key}={format_value(v)}"])
                except ConfigError as e:
                    raise StudyError(f"bad choice {v!r} for {key!r}: {e}") from None


@dataclass(frozen=True)
class Study:
    """A named sweep: the envs its objective averages over and its search space."""

    name: str
    envs: tuple[str, ...]
    space: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    n_trials: int = 0
    """Default ``--n-trials`` (0: the grid size for a grid, else DEFAULT_TPE_TRIALS)."""
    method: str = "rwm"
    """The method whose evaluation SR is the objective."""

    # --- validation -------------------------------------------------------------------------
    def validate(self) -> Study:
        if not self.name or any(c in self.name for c in "/\\ "):
            raise StudyError(f"bad study name {self.name!r}")
        if not self.envs:
            raise StudyError(f"study {self.name!r} has no envs")
        for e in self.envs:
            try:
                env_name(e)
            except ValueError as err:
                raise StudyError(f"study {self.name!r}: {err}") from None
        validate_space(self.space, self.envs[0])

        if self.method not in METHODS:
            raise StudyError(f"unknown method {self.method!r}; choose from {', '.join(METHODS)}")
        return self

    # --- the sampler's view -----------------------------------------------------------------
    @property
    def is_grid(self) -> bool:
        return all(isinstance(v, list) for v in self.space.values())

    @property
    def grid_size(self) -> int:
        return math.prod(len(v) for v in self.space.values()) if self.is_grid else 0

    def grid_points(self) -> list[dict[str, Any]]:
        """Every point of a grid study (itertools.product order of the space)."""
        keys = list(self.space)
        return [dict(zip(keys, vals)) for vals in itertools.product(*self.space.values())]

    def default_trials(self) -> int:
        return self.n_trials or (self.grid_size if self.is_grid else DEFAULT_TPE_TRIALS)

    def sampler(self, seed: int | None = None):
        """GridSampler for a pure grid (the same shuffle in every worker), else TPE with the
        constant liar, so parallel workers do not all propose the same point."""
        import optuna

        if self.is_grid:
            return optuna.samplers.GridSampler({k: list(v) for k, v in self.space.items()})
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True,
                                          n_startup_trials=min(5, self.default_trials()))

    def pruner(self):
        """Median pruning on the SR reported after each training seed."""
        import optuna

        return optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=0)

    def suggest(self, trial) -> dict[str, Any]:
        """Ask ``trial`` for every parameter; return {param: value}."""
        out: dict[str, Any] = {}
        for key, spec in self.space.items():
            rng = _as_range(key, spec)
            if rng is None:
                out[key] = trial.suggest_categorical(key, list(spec))
            elif _field_type(key) is int:
                out[key] = trial.suggest_int(key, int(rng.low), int(rng.high), log=rng.log)
            else:
                out[key] = trial.suggest_float(key, float(rng.low), float(rng.high), log=rng.log)
        return out

    # --- the harness's view -----------------------------------------------------------------
    @property
    def varied_keys(self) -> set[str]:
        """The config keys its trials set (a ``--set`` of one would be replaced)."""
        out = set()
        for key in self.space:
            if key == SEED_PARAM:
                out.add("eval.train_seeds")
            elif key == LOSS_SET_PARAM:
                out |= {f"rwm.loss_{t}" for t in ("int", "enc", "consist")}
            else:
                out.add(key)
        return out

    def overrides(self, params: dict[str, Any]) -> list[str]:
        """``section.field=value`` overrides of a trial's params (``seed`` is not a config key)."""
        out = []
        for key, v in params.items():
            if key == SEED_PARAM:
                continue
            if key == LOSS_SET_PARAM:
                out += list(loss_set_overrides(v))
            else:
                out.append(f"{key}={format_value(v)}")
        return out

    def train_seeds(self, params: dict[str, Any], cfg: Config) -> list[int]:
        """The training seeds a trial averages over: its ``seed`` or every eval.train_seeds."""
        if SEED_PARAM in params:
            return [int(params[SEED_PARAM])]
        return list(cfg.eval.train_seeds)

    def definition(self) -> dict[str, Any]:
        """JSON-able definition, stored in the Optuna study to refuse a changed space on resume."""
        def enc(spec):
            rng = _as_range("", spec) if not isinstance(spec, list) else None
            return list(spec) if rng is None else {"low": rng.low, "high": rng.high,
                                                   "log": rng.log}

        return {"name": self.name, "envs": list(self.envs), "method": self.method,
                "space": {k: enc(v) for k, v in self.space.items()}}


STUDIES: dict[str, Study] = {s.name: s for s in (
    Study("seeds", ("pusht",), {SEED_PARAM: list(PAPER_TRAIN_SEEDS)},
          "SR of the default RWM per training seed (0, 42, 3072): the seed spread."),
    Study("loss_weights", ("pusht",),
          {"rwm.lambda_enc": [0.0, 0.1, 0.5, 1.0, 2.0],
           "rwm.lambda_consist": [0.0, 0.1, 0.5, 1.0, 2.0]},
          "Weights of L_enc and L_consist (the paper gives none), 5 x 5 grid."),
    Study("h", ("pusht", "reacher"), {"plan.h": list(H_VALUES)},
          "Closed-loop interval h; h is not in the model key, so no retraining."),
    Study("loss_sets", ("pusht",), {LOSS_SET_PARAM: list(LOSS_SETS)},
          "Table 3's five loss sets as one categorical parameter."),
    Study("default", ("pusht",),
          {"rwm.lambda_enc": [0.0, 0.5, 1.0], "rwm.lambda_consist": [0.0, 0.5, 1.0],
           "plan.h": [5, 15]},
          "lambda_enc x lambda_consist x h (3 x 3 x 2 = 18 points, 9 models per seed): "
          "sized for the quick preset."),
)}
"""The named studies (``harness sweep --study NAME``)."""

DEFAULT_STUDY = "default"


def get_study(name: str) -> Study:
    """The named study, validated; an unknown name is a StudyError listing the known ones."""
    if name not in STUDIES:
        raise StudyError(f"unknown study {name!r}; choose from {', '.join(STUDIES)}")
    return STUDIES[name].validate()

"""Config sections: frozen pydantic models, validated the same way wherever they come from.

Every package owns its sections (``envs``: :class:`DataConfig`; ``models``: model, rwm, lewm,
gcidm, train and plan; ``probes``: probe; ``harness``: eval and the composed ``Config``). A
section is a :class:`Section`: frozen, an unknown key is an error, the docstring under each field
is its documentation (``harness config`` prints it) and each field declares its valid range.
Values from the command line, a JSON file or a checkpoint all go through :func:`parse`, which
turns a pydantic ``ValidationError`` into a one-line :class:`ConfigError` naming the key and what
is valid.

pydantic rather than dataclasses: ``extra="forbid"`` and range constraints on the field itself
(``Field(ge=1)``, ``Literal[...]``) replace a hand-written validator per field, string values
from ``--set`` are coerced by the same rules as JSON values, and nested sections validate
recursively, so one code path serves the CLI, files and checkpoints.
"""

from __future__ import annotations

from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError


class ConfigError(ValueError):
    """Bad user input in a config: an unknown key, preset or env, or a value out of range."""


class Section(BaseModel):
    """A frozen config section whose field docstrings are its documentation."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True,
                              validate_default=True, allow_inf_nan=False)
    """Floats must be finite (a learning rate of ``inf`` or ``nan`` is an error)."""


S = TypeVar("S", bound=BaseModel)

_SHORT = {"bool_parsing": "expected bool", "bool_type": "expected bool",
          "int_parsing": "expected int", "int_type": "expected int",
          "int_from_float": "expected int", "float_parsing": "expected float",
          "float_type": "expected float", "string_type": "expected str"}


def _fields_at(cls: type[BaseModel], loc: tuple) -> list[str] | None:
    """The field names of the (nested) section at ``loc``, or None if it is not a section."""
    for part in loc:
        field = cls.model_fields.get(str(part))
        ann = getattr(field, "annotation", None)
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return None
        cls = ann
    return list(cls.model_fields)


def one_line(err: ValidationError, cls: type[BaseModel], prefix: str = "") -> str:
    """The first error of ``err`` as one line naming the key and what is valid."""
    e = err.errors()[0]
    loc = tuple(e["loc"])
    key = ".".join(str(p) for p in ((prefix,) if prefix else ()) + loc)
    typ, msg = e["type"], e["msg"]
    if typ == "extra_forbidden":
        valid = _fields_at(cls, loc[:-1]) or []
        where = ".".join(str(p) for p in ((prefix,) if prefix else ()) + loc[:-1])
        return f"unknown key {key!r}; valid {where + ' ' if where else ''}keys: {', '.join(valid)}"
    if typ == "missing":
        return f"missing key {key!r}"
    if typ == "value_error":  # a model validator's cross-field rule: its message says it all
        return msg.removeprefix("Value error, ")
    text = _SHORT.get(typ) or (msg[:1].lower() + msg[1:])
    return f"bad value {e.get('input')!r} for {key}: {text}"


def parse(cls: type[S], data: Any, prefix: str = "") -> S:
    """Validate ``data`` (a dict or an instance) as ``cls``; a bad value is a ConfigError."""
    if isinstance(data, cls):
        return data
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        raise ConfigError(one_line(e, cls, prefix)) from None


class DataConfig(Section):
    """How the offline dataset of one env is collected."""

    episodes: int = Field(60, ge=1)
    """Number of episodes to collect."""
    episode_steps: int = Field(200, ge=1)
    """Env steps per episode (each episode stores episode_steps + 1 observations)."""
    resolution: int = Field(64, ge=16, le=1024)
    """Image side in pixels (64 for the CPU presets, 224 for the paper preset)."""
    seed: int = Field(0, ge=0, lt=2**32)
    """Collection seed: the same seed gives identical data, whatever the number of workers."""
    workers: int = Field(2, ge=1)
    """Parallel collection processes (not part of the dataset's key: the data are identical)."""
    episodes_per_shard: int = Field(5, ge=1)
    """Episodes per Arrow shard (a shard is the unit of parallel work and of resumption)."""
    policy: str
    """Data-collection policy, one of the env's policies in ``envs.POLICIES`` (the presets
    fill in the env's default, ``envs.DEFAULT_POLICY``)."""
    policy_scale: float = Field(0.5, gt=0)
    """PushT ``weak`` policy only: its action scale (0.5 moves the block ~34 px per 25 steps)."""
    render: bool = True
    """Store images. ``false``: a render-free dataset for state encoders (``model.encoder=mlp``
    and the state oracles): physics only, no image is drawn, the shards hold no frames."""
    render_every: int = Field(1, ge=1)
    """Render an image only every this many env steps (a divisor of ``model.frame_skip``: the
    frames training reads); the simulation is unchanged. Cube's arm renders at ~17 frames/s on
    a CPU, so 5 buys five times the data for the same collection time."""
    supersample: int = Field(1, ge=1, le=8)
    """MuJoCo envs (Cube, Reacher): render at this many times the resolution and average down
    (antialiasing; the software renderer's multisampling is off for speed). Evaluation and
    probes render their frames and goal images the same way (the dataset records it)."""

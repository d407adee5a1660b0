"""Frozen, self-documenting configs, the named presets, and `--set section.field=value` overrides.

Every knob of the pipeline is a field of one of the dataclasses below, with a docstring under it
(the CLI's ``harness config`` prints them). A ``Config`` is built from a preset for one env
(``make_config("quick", "pusht")``) and then overridden (``apply_overrides(cfg, ["train.lr=1e-3"])``);
an unknown section or field, or a value of the wrong type, raises ``ConfigError`` naming the
valid choices.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass, field, fields, replace
from typing import Any

PRESETS = ("smoke", "quick", "paper")
DEFAULT_PRESET = "quick"
"""``harness run table1`` with no ``--preset`` uses this one (meaningful on 2 CPU cores)."""

METHODS = ("rwm", "lewm", "gcidm", "oracle")
"""Learned methods (``oracle``: RWM's planner and IDM on the true probe state, the ceiling);
the reference rows ``random`` and ``noop`` need no training."""
REFERENCE_METHODS = ("random", "noop")


class ConfigError(ValueError):
    """Bad user input in a config: an unknown key, preset, or a value of the wrong type."""


@dataclass(frozen=True)
class DataConfig:
    """How the offline dataset of one env is collected."""

    episodes: int = 60
    """Number of episodes to collect."""
    episode_steps: int = 200
    """Env steps per episode (each episode stores episode_steps + 1 observations)."""
    resolution: int = 64
    """Image side in pixels (64 for the CPU presets, 224 for the paper preset)."""
    seed: int = 0
    """Collection seed: the same seed gives identical data, whatever the number of workers."""
    workers: int = 2
    """Parallel collection processes."""
    episodes_per_shard: int = 5
    """Episodes per Arrow shard (a shard is the unit of parallel work and of resumption)."""
    policy: str = ""
    """Data-collection policy (``envs.POLICIES``); empty: the env's default (PushT ``expert``,
    the scripted stand-in for DINO-WM's demonstrations; ``weak`` is stable-worldmodel's random
    policy, kept as an ablation)."""
    render_every: int = 1
    """Render an image only every this many env steps (the frames training reads when it is a
    divisor of ``model.frame_skip``); the simulation is unchanged. Cube's arm renders at ~17
    frames/s on a CPU, so 5 buys five times the data for the same collection time."""
    supersample: int = 1
    """MuJoCo envs (Cube, Reacher): render at this many times the resolution and average down
    (antialiasing; the software renderer's multisampling is off for speed). Evaluation renders
    its observations and goal images the same way (the dataset records it)."""
    policy_scale: float = 0.5
    """PushT ``weak`` policy only: its action scale (0.5 moves the block ~34 px per 25 steps)."""


@dataclass(frozen=True)
class ModelConfig:
    """Encoder, IDM and the RWM objective."""

    encoder: str = "cnn"
    """Encoder architecture: ``cnn`` (GroupNorm CNN for 64 px) or ``vit_tiny`` (ViT-Tiny/14)."""
    latent_dim: int = 32
    """Output dimension of the encoder (the latent z)."""
    cnn_width: int = 16
    """Channels of the first CNN layer (doubling per layer, 4 layers: 16-32-64-128)."""
    latent_norm: str = "batchnorm"
    """Normalisation of z: ``batchnorm`` (per-dimension standardisation, affine off; keeps
    L_consist from being satisfied by shrinking z and commutes with interpolation),
    ``layernorm`` (per-sample, no affine) or ``none``."""
    idm_hidden: int = 256
    """Hidden width of the 3-layer IDM MLP."""
    history: int = 3
    """IDM observation history k: the IDM sees z_{i-k+1..i} and z_{i+1}."""
    segment: int = 5
    """Segment length u - t in model steps for the constructed path."""
    segment_min: int = 0
    """If in 1..segment-1, each training sample's path ends after a length drawn uniformly in
    segment_min..segment (the planner's shrinking horizon asks the IDM for paths of every length
    up to the goal); 0: every path is ``segment`` long (the paper is silent)."""
    frame_skip: int = 5
    """Env steps per model step; the action of a model step is the block of frame_skip actions."""
    loss_int: bool = True
    """Use L_int: IDM on neighbouring constructed points (the paper's main term)."""
    loss_enc: bool = True
    """Use L_enc: IDM on neighbouring encoded points."""
    loss_consist: bool = True
    """Use L_consist: |z~_i - z_i|^2 on the interior points."""
    lambda_enc: float = 1.0
    """Weight of L_enc (not given in the paper; a sweep dimension)."""
    lambda_consist: float = 1.0
    """Weight of L_consist (not given in the paper; a sweep dimension)."""
    consist_stopgrad: str = "none"
    """Gradient stopping in L_consist: ``none`` (both sides), ``encoded`` (stop-grad on z_i, so
    only the endpoints move) or ``constructed`` (stop-grad on z~_i). The paper is silent; ``none``
    is the literal reading of its loss."""
    # --- LeWM baseline (PROTOCOL.md: LeWM's yaml) -----------------------------------------------
    pred_layers: int = 2
    """LeWM predictor: causal transformer blocks (LeWM: 6)."""
    pred_heads: int = 4
    """LeWM predictor: attention heads (LeWM: 16)."""
    pred_dim_head: int = 16
    """LeWM predictor: dimension per head (LeWM: 64)."""
    pred_mlp: int = 256
    """LeWM predictor: MLP width (LeWM: 2048)."""
    pred_dropout: float = 0.1
    """LeWM predictor: dropout."""
    proj_hidden: int = 256
    """LeWM projector hidden width (LeWM: 2048)."""
    sigreg_weight: float = 0.09
    """Weight of SIGReg in the LeWM loss."""
    sigreg_dirs: int = 1024
    """SIGReg random projection directions."""
    gcidm_hidden: int = 256
    """GC-IDM MLP hidden width."""
    gcidm_max_horizon: int = 10
    """GC-IDM: largest remaining horizon (model steps) between state and goal when training."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (the paper's Table 4 for the paper preset)."""

    max_steps: int = 1500
    """Optimiser steps (the paper preset sets this from epochs instead)."""
    epochs: int = 0
    """If > 0, train for this many epochs and ignore max_steps."""
    batch_size: int = 128
    """Segments per batch."""
    lr: float = 5e-4
    """AdamW learning rate (paper: 5e-4, Reacher 5e-5)."""
    weight_decay: float = 1e-3
    """AdamW weight decay."""
    warmup_frac: float = 0.05
    """Fraction of the steps with linear warmup before the cosine decay."""
    grad_clip: float = 1.0
    """Gradient-norm clipping."""
    precision: str = "bf16-mixed"
    """Lightning precision (bf16 autocast on CPU and GPU)."""
    val_frac: float = 0.1
    """Sample-level validation split."""
    heldout_frac: float = 0.0
    """Fraction of episodes held out of training entirely (episode-level, seed 0), so that
    ``eval.start_split=heldout`` can start episodes from data the model never saw."""
    val_every: int = 250
    """Validate every this many optimiser steps."""
    num_workers: int = 1
    """DataLoader worker processes."""
    seed: int = 0
    """Training seed."""
    threads: int = 0
    """torch threads for training (0: leave torch's default)."""


@dataclass(frozen=True)
class PlanConfig:
    """Planning at evaluation time."""

    h: int = 5
    """Closed-loop interval: env steps executed between two replans (paper default 5)."""
    horizon: int = 0
    """Path length H in model steps. 0: the paper's shrinking horizon, H = max(1, model steps
    remaining to the goal's time index); > 0: a fixed H at every replan."""
    cem_samples: int = 300
    """CEM samples per iteration (LeWM)."""
    cem_iters: int = 30
    """CEM iterations (LeWM)."""
    cem_topk: int = 30
    """CEM elites (LeWM)."""
    cem_horizon: int = 5
    """CEM horizon in model steps (LeWM)."""
    cem_receding: int = 5
    """Model steps of each CEM plan executed before replanning (5 blocks = 25 env steps)."""


@dataclass(frozen=True)
class EvalConfig:
    """The evaluation protocol (PROTOCOL.md); every value is printed with the results."""

    goal_offset: int = 25
    """The goal is the same episode's state this many env steps after the start row."""
    budget: int = 50
    """Env steps per episode."""
    episodes: int = 100
    """Episodes per eval seed."""
    eval_seeds: tuple[int, ...] = (0, 1, 42)
    """Eval seeds (INTACT)."""
    train_seeds: tuple[int, ...] = (0, 42, 3072)
    """Training seeds (INTACT)."""
    start_split: str = "all"
    """Where start rows come from: ``all`` (the anchors' protocol) or ``heldout`` (only the
    episodes that ``train.heldout_frac`` kept out of training)."""
    num_envs: int = 10
    """Parallel environments per evaluation (the encoder is batched across them)."""
    strips: int = 3
    """Episodes per (env, method) drawn into the strip image."""


@dataclass(frozen=True)
class ProbeConfig:
    """Frozen-encoder probes."""

    epochs: int = 1
    """Probe training epochs (the paper: one)."""
    hidden: int = 128
    """Probe MLP hidden width."""
    lr: float = 1e-3
    """Probe learning rate."""
    batch_size: int = 256
    """Probe batch size."""
    val_frac: float = 0.2
    """Fraction of episodes in the episode-split validation set."""


@dataclass(frozen=True)
class Config:
    """Everything one (env, preset) needs; sections are overridable with ``--set``."""

    env: str = "pusht"
    preset: str = DEFAULT_PRESET
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)


SECTIONS = ("data", "model", "train", "plan", "eval", "probe")


# --- presets --------------------------------------------------------------------------------------
def _preset_sections(preset: str, env: str) -> dict[str, dict[str, Any]]:
    """Per-preset, per-env values (everything else is the dataclass default)."""
    reacher_lr = 5e-5
    if preset == "smoke":
        return {
            "data": dict(episodes=4, episode_steps=60, resolution=32, workers=1,
                         episodes_per_shard=2),
            "model": dict(latent_dim=8, cnn_width=8, idm_hidden=32, segment=3, pred_layers=1,
                          pred_heads=2, pred_dim_head=8, pred_mlp=32, proj_hidden=32,
                          sigreg_dirs=64, gcidm_hidden=32),
            "train": dict(max_steps=12, batch_size=16, val_every=6, num_workers=0,
                          lr=1e-3, warmup_frac=0.1),
            "plan": dict(cem_samples=16, cem_iters=2, cem_topk=4),
            "eval": dict(episodes=4, eval_seeds=(0,), train_seeds=(0,), num_envs=2, strips=1),
            "probe": dict(hidden=16, batch_size=64),
        }
    if preset == "quick":
        data = dict(episodes=200, episode_steps=200, resolution=64, workers=2)
        # Reacher: the paper's 5e-5 is for 10 epochs of a large dataset; 800 steps need more.
        train = dict(max_steps=800, batch_size=64, val_every=200,
                     lr=5e-4 if env != "reacher" else 3e-4)
        if env == "cube":
            # OGBench's arm meshes render at ~20 frames/s here: a smaller dataset keeps the
            # collection near 4 minutes on 2 cores.
            data.update(episodes=50)
        return {
            "data": data,
            "train": train,
            # One training seed keeps the default table1 (3 methods x 4 envs) under an hour on
            # 2 cores; add seeds with --set eval.train_seeds=0,42,3072 for mean +- std.
            "eval": dict(episodes=30, eval_seeds=(0, 1, 42), train_seeds=(0,), num_envs=10),
            # CEM 300 x 10 (LeWM's lighter setting) keeps a LeWM evaluation within minutes on
            # 2 cores; 300 x 30 costs ~3x more. The paper preset keeps 300 x 30.
            "plan": dict(cem_iters=10),
            # The paper's one epoch is on ~100x more data; on the quick datasets one epoch is
            # 30-150 optimiser steps and underfits (Cube state R^2 0.13 after 1 epoch).
            "probe": dict(epochs=10),
        }
    if preset == "paper":
        return {
            "data": dict(episodes=2000, resolution=224, workers=8),
            "model": dict(encoder="vit_tiny", latent_dim=192, idm_hidden=512, pred_layers=6,
                          pred_heads=16, pred_dim_head=64, pred_mlp=2048, proj_hidden=2048,
                          gcidm_hidden=512),
            "train": dict(epochs=10, batch_size=128, lr=5e-4 if env != "reacher" else reacher_lr,
                          num_workers=6),
            "eval": dict(episodes=100, eval_seeds=(0, 1, 42), train_seeds=(0, 42, 3072),
                         num_envs=20),
        }
    raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")


def make_config(preset: str = DEFAULT_PRESET, env: str = "pusht") -> Config:
    """The resolved config of ``preset`` for ``env`` (a short name or gymnasium id)."""
    from envs import env_name

    try:
        env = env_name(env)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    sections = _preset_sections(preset, env)
    base = Config(env=env, preset=preset)
    kw = {name: replace(getattr(base, name), **vals) for name, vals in sections.items()}
    return replace(base, **kw)


# --- overrides ------------------------------------------------------------------------------------
def _coerce(value: str, typ: Any, key: str) -> Any:
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = value.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if typ is int:
            return int(value)
        if typ is float:
            return float(value)
        if typ is str:
            return value
        if origin is tuple:
            (inner, *_rest) = typing.get_args(typ)
            parsed = ast.literal_eval(value) if value.strip().startswith(("(", "[")) else value
            items = parsed if isinstance(parsed, (list, tuple)) else str(parsed).split(",")
            return tuple(_coerce(str(v).strip(), inner, key) for v in items)
    except (ValueError, SyntaxError):
        pass
    name = getattr(typ, "__name__", str(typ))
    raise ConfigError(f"bad value {value!r} for {key}: expected {name}")


def _type_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
    """Apply ``section.field=value`` strings; unknown keys and bad values raise ConfigError."""
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"bad override {item!r}: expected section.field=value")
        key, value = item.split("=", 1)
        key = key.strip()
        if "." not in key:
            raise ConfigError(
                f"bad override key {key!r}: expected section.field with section in "
                f"{', '.join(SECTIONS)}"
            )
        section, name = key.split(".", 1)
        if section not in SECTIONS:
            raise ConfigError(f"unknown config section {section!r}; choose from {', '.join(SECTIONS)}")
        sub = getattr(cfg, section)
        hints = _type_hints(type(sub))
        if name not in hints:
            valid = ", ".join(f.name for f in fields(sub))
            raise ConfigError(f"unknown key {key!r}; valid {section} keys: {valid}")
        new = _coerce(value.strip(), hints[name], key)
        cfg = replace(cfg, **{section: replace(sub, **{name: new})})
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Range checks that a type check cannot express."""
    m, d, e, p = cfg.model, cfg.data, cfg.eval, cfg.plan
    checks = [
        (m.encoder in ("cnn", "vit_tiny"), "model.encoder must be cnn or vit_tiny"),
        (m.latent_norm in ("batchnorm", "layernorm", "none"),
         "model.latent_norm must be batchnorm, layernorm or none"),
        (m.consist_stopgrad in ("none", "encoded", "constructed"),
         "model.consist_stopgrad must be none, encoded or constructed"),
        (m.segment >= 2, "model.segment must be >= 2"),
        (0 <= m.segment_min <= m.segment, "model.segment_min must be in 0..model.segment"),
        (m.history >= 1, "model.history must be >= 1"),
        (m.frame_skip >= 1, "model.frame_skip must be >= 1"),
        (m.loss_int or m.loss_enc or m.loss_consist, "at least one RWM loss term must be on"),
        (m.lambda_enc >= 0 and m.lambda_consist >= 0, "loss weights must be >= 0"),
        (d.episodes >= 1 and d.episode_steps >= 1, "data.episodes and data.episode_steps >= 1"),
        (d.resolution >= 16, "data.resolution must be >= 16"),
        (d.workers >= 1, "data.workers must be >= 1"),
        (d.supersample >= 1 and (d.supersample == 1 or cfg.env in ("cube", "reacher")),
         "data.supersample must be >= 1, and > 1 only for the MuJoCo envs (cube, reacher)"),
        (d.render_every >= 1 and m.frame_skip % d.render_every == 0,
         "data.render_every must be >= 1 and divide model.frame_skip"),
        (e.start_split in ("all", "heldout"), "eval.start_split must be all or heldout"),
        (e.goal_offset >= 1 and e.budget >= 1 and e.episodes >= 1, "eval counts must be >= 1"),
        (p.h >= 1, "plan.h must be >= 1"),
        (p.horizon >= 0, "plan.horizon must be >= 0"),
        (cfg.train.batch_size >= 2, "train.batch_size must be >= 2"),
        (0 < cfg.train.val_frac < 1, "train.val_frac must be in (0, 1)"),
        (0 <= cfg.train.heldout_frac < 1, "train.heldout_frac must be in [0, 1)"),
        (e.start_split != "heldout" or cfg.train.heldout_frac > 0,
         "eval.start_split=heldout needs train.heldout_frac > 0 (episodes kept out of training)"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)


# --- serialisation and hashing --------------------------------------------------------------------
def to_dict(obj) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(obj)))


def from_dict(d: dict[str, Any]) -> Config:
    kw: dict[str, Any] = {"env": d["env"], "preset": d["preset"]}
    for name in SECTIONS:
        cls = type(getattr(Config(), name))
        hints = _type_hints(cls)
        vals = {}
        for k, v in d.get(name, {}).items():
            if k in hints:
                vals[k] = tuple(v) if typing.get_origin(hints[k]) is tuple else v
        kw[name] = cls(**vals)
    return Config(**kw)


def stable_hash(obj: Any, n: int = 10) -> str:
    """A short content hash of a JSON-able object (dataclasses are converted)."""
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:n]


def describe(section: str) -> list[tuple[str, str, str]]:
    """(field, default, docstring) for each field of a section, read from the class source."""
    import inspect
    import textwrap

    cls = type(getattr(Config(), section))
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr):
            if isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return [(f.name, repr(getattr(cls(), f.name)), docs.get(f.name, "")) for f in fields(cls)]

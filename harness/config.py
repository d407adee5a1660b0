"""The composed config, the named presets, ``--set section.field=value`` overrides and hashing.

Each package owns its sections (``envs.config``: data; ``models.config``: model, rwm, lewm,
gcidm, train, plan; ``probes.config``: probe); this module adds the evaluation protocol
(:class:`EvalConfig`) and composes them into one :class:`Config`. A ``Config`` is built from a
preset for one env (``make_config("quick", "pusht")``) and then overridden
(``apply_overrides(cfg, ["train.lr=1e-3"])``). Every value, from ``--set``, a JSON file or a
checkpoint, is validated by the same pydantic schema; a bad one is a one-line ``ConfigError``
naming the key and what is valid.
"""

from __future__ import annotations

import ast
import hashlib
import json
import typing
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, create_model, field_validator, model_validator
from pydantic.fields import FieldInfo

from envs import DEFAULT_POLICY, MUJOCO_ENVS, TASK_ENVS, check_policy, env_name
from envs.config import ConfigError, DataConfig, Section, parse
from envs.libero import N_TASKS
from envs.libero_demos import LiberoDataConfig
from models.config import (
    GCIDMConfig,
    LeWMConfig,
    LiberoModelConfig,
    ModelConfig,
    PlanConfig,
    RWMConfig,
    TrainConfig,
    check_logger,
)
from models.methods import LIBERO_METHODS, METHODS, SECTION_CLASSES
from probes.config import ProbeConfig

__all__ = ["ConfigError", "Config", "EvalConfig", "LiberoConfig", "LiberoEvalConfig", "PRESETS", "DEFAULT_PRESET", "SECTIONS",
           "make_config", "apply_overrides", "check_cell", "field_info", "from_dict", "to_dict",
           "stable_hash", "describe"]

Preset = Literal["smoke", "quick", "paper", "state", "state_smoke"]
PRESETS: tuple[str, ...] = typing.get_args(Preset)
DEFAULT_PRESET = "quick"
"""``harness run table1`` with no ``--preset`` uses this one (meaningful on 2 CPU cores)."""
PAPER_TRAIN_SEEDS: tuple[int, ...] = (0, 42, 3072)
"""The paper's training seeds (INTACT)."""

Seed = Annotated[int, Field(ge=0, lt=2**32)]
"""A training or eval seed: what numpy's and torch's generators all accept (below 2^32)."""


def distinct_seeds(v: tuple[int, ...], name: str) -> tuple[int, ...]:
    """``v`` if no seed repeats (a repeated seed would count its episodes twice)."""
    if len(set(v)) != len(v):
        dup = sorted({s for s in v if v.count(s) > 1})
        raise ValueError(f"eval.{name} repeats {', '.join(map(str, dup))}")
    return v


class EvalConfig(Section):
    """The evaluation protocol (PROTOCOL.md); every value is printed with the results."""

    goal_offset: int = Field(25, ge=1)
    """The goal is the same episode's state this many env steps after the start row."""
    budget: int = Field(50, ge=1)
    """Env steps per episode."""
    episodes: int = Field(100, ge=1)
    """Episodes per eval seed."""
    eval_seeds: tuple[Seed, ...] = Field((0, 1, 42), min_length=1)
    """Eval seeds (INTACT)."""
    train_seeds: tuple[Seed, ...] = Field(PAPER_TRAIN_SEEDS, min_length=1)
    """Training seeds (INTACT); the ablations use 3072 unless this is set explicitly."""
    start_split: Literal["all", "heldout"] = "all"
    """Where start rows come from: ``all`` (the anchors' protocol) or ``heldout`` (only the
    episodes that ``train.heldout_frac`` kept out of training)."""
    num_envs: int = Field(10, ge=1)
    """Parallel environments per evaluation (the encoder is batched across them)."""
    strips: int = Field(3, ge=0)
    """Episodes per (env, method) drawn into the strip image."""
    policy: str = ""
    """The ``external`` row's policy: ``package.module:factory``, called as
    ``factory(env, seed=eval_seed, frame_skip=model.frame_skip)`` and returning a planner
    (``models.planners.Planner``); ``harness eval --policy`` sets it. Read by that row only."""

    @field_validator("eval_seeds", "train_seeds")
    @classmethod
    def _distinct(cls, v: tuple[int, ...], info) -> tuple[int, ...]:
        return distinct_seeds(v, info.field_name)


class Config(Section):
    """Everything one (env, preset) needs; every section is overridable with ``--set``."""

    env: str
    """Short env name (pusht, tworoom, cube, reacher) or its gymnasium id."""
    preset: Preset = DEFAULT_PRESET
    """The preset the values were taken from."""
    data: DataConfig
    model: ModelConfig = ModelConfig()
    rwm: RWMConfig = RWMConfig()
    lewm: LeWMConfig = LeWMConfig()
    gcidm: GCIDMConfig = GCIDMConfig()
    train: TrainConfig = TrainConfig()
    plan: PlanConfig = PlanConfig()
    eval: EvalConfig = EvalConfig()
    probe: ProbeConfig = ProbeConfig()

    @field_validator("env")
    @classmethod
    def _known_env(cls, v: str) -> str:
        return env_name(v)  # a ValueError names the known envs

    @model_validator(mode="after")
    def _cross_section(self):
        check_policy(self.env, self.data.policy)
        if self.eval.start_split == "heldout" and self.train.heldout_frac <= 0:
            raise ValueError("eval.start_split=heldout needs train.heldout_frac > 0 (episodes "
                             "kept out of training)")
        if self.model.frame_skip % self.data.render_every:
            raise ValueError(f"data.render_every={self.data.render_every} must divide "
                             f"model.frame_skip={self.model.frame_skip} (training reads every "
                             "frame_skip-th frame)")

        if self.data.supersample > 1 and self.env not in MUJOCO_ENVS:
            raise ValueError(f"data.supersample applies to the MuJoCo envs "
                             f"({', '.join(MUJOCO_ENVS)}) only, not {self.env}")
        if self.model.encoder == "vit_tiny" and self.data.resolution % 14:
            raise ValueError(f"model.encoder=vit_tiny needs data.resolution a multiple of 14 "
                             f"(patch 14), got {self.data.resolution}")
        return self


def _with_plugin_sections(base: type[Section]) -> type[Section]:
    """``base`` with one more section per plug-in method that has its own
    (``models.methods.SECTION_CLASSES``), defaulting to its class's defaults."""
    if not SECTION_CLASSES:
        return base
    extra = {name: (cls, Field(default_factory=cls, description=(cls.__doc__ or "").strip()))
             for name, cls in SECTION_CLASSES.items()}
    return create_model("Config", __base__=base, __module__=__name__, **extra)


Config = _with_plugin_sections(Config)  # type: ignore[misc]

SECTIONS: tuple[str, ...] = tuple(k for k in Config.model_fields if k not in ("env", "preset"))


# --- LIBERO-Goal (Table 2) ------------------------------------------------------------------------
LIBERO_ENV = "libero_goal"
"""The task-conditioned env of Table 2 (``envs.TASK_ENVS``): its config is :class:`LiberoConfig`."""
LiberoPreset = Literal["smoke", "quick", "paper", "state", "state_smoke"]
LIBERO_PRESETS: tuple[str, ...] = typing.get_args(LiberoPreset)


class LiberoEvalConfig(Section):
    """The LIBERO-Goal evaluation protocol (RC-aux's: LIBERO's checker, 50 episodes per task,
    at most 600 steps)."""

    episodes: int = Field(50, ge=1)
    """Episodes per task and eval seed."""
    max_steps: int = Field(600, ge=1)
    """Env steps per episode at most (after the settling wait)."""
    wait_steps: int = Field(10, ge=0)
    """No-op steps after the reset while the objects settle (LIBERO's evaluation: 10)."""
    h: int = Field(5, ge=1)
    """Closed-loop interval: env steps executed between two replans; it divides
    ``model.frame_skip`` (5: one action block per replan; 1: a replan at every env step,
    executing the first action of each predicted block)."""
    eval_seeds: tuple[Seed, ...] = Field((0,), min_length=1)
    """Eval seeds (each draws its episodes' init states)."""
    train_seeds: tuple[Seed, ...] = Field(PAPER_TRAIN_SEEDS, min_length=1)
    """Training seeds of the learned rows."""
    tasks: tuple[int, ...] = Field(tuple(range(N_TASKS)), min_length=1)
    """Tasks evaluated (T0..T9)."""

    @field_validator("eval_seeds", "train_seeds")
    @classmethod
    def _distinct(cls, v: tuple[int, ...], info) -> tuple[int, ...]:
        return distinct_seeds(v, info.field_name)


class LiberoConfig(Section):
    """Everything Table 2 reads: the demonstrations (``envs.libero_demos``), the task-conditioned
    models (``models.config.LiberoModelConfig``), training and the LIBERO evaluation protocol;
    ``--set section.field=value`` overrides any field."""

    env: Literal["libero_goal"] = LIBERO_ENV
    preset: LiberoPreset = "quick"
    data: LiberoDataConfig = LiberoDataConfig()
    model: LiberoModelConfig = LiberoModelConfig()
    train: TrainConfig = TrainConfig()
    eval: LiberoEvalConfig = LiberoEvalConfig()

    @model_validator(mode="after")
    def _cross_section(self):
        if self.model.frame_skip % self.data.render_every:
            raise ValueError(f"data.render_every={self.data.render_every} must divide "
                             f"model.frame_skip={self.model.frame_skip}")
        if self.model.frame_skip % self.eval.h:
            raise ValueError(f"eval.h={self.eval.h} must divide model.frame_skip="
                             f"{self.model.frame_skip}: the policies read latents one model step "
                             "apart (h below it replans inside an action block)")
        if self.model.encoder == "vit_small" and self.data.resolution % 14:
            raise ValueError("model.encoder=vit_small needs data.resolution a multiple of 14")
        ids = self.eval.tasks + self.data.tasks
        if max(ids) >= N_TASKS or min(ids) < 0:
            raise ValueError(f"task ids must be in 0..{N_TASKS - 1}")
        if self.data.init_split >= 50:
            raise ValueError("data.init_split must leave init states for the evaluation (< 50)")
        return self


AnyConfig = Config | LiberoConfig
"""A cell's config: a goal-image env's or LIBERO-Goal's."""


def _libero_sections(preset: str) -> dict[str, dict[str, Any]]:
    """Table 2's presets (the data, model, training and evaluation of LIBERO-Goal)."""
    if preset in ("smoke", "state_smoke"):  # tests: one task, seconds of training, one episode
        out = {"data": dict(tasks=(8,), attempts_per_task=2, demos_per_task=2, max_steps=200,
                            resolution=32, workers=1),
               "model": dict(latent_dim=8, cnn_width=8, proprio_hidden=8, task_dim=4,
                             idm_hidden=32, segment=2),
               "train": dict(max_steps=6, batch_size=8, val_every=6, lr=1e-3,
                             precision="32-true", warmup_frac=0.1, num_workers=0),
               "eval": dict(episodes=1, max_steps=20, wait_steps=2, train_seeds=(0,),
                            tasks=(8,))}
        if preset == "state_smoke":
            out["data"].update(render=False)
            out["model"].update(encoder="mlp", mlp_hidden=16)
        return out
    if preset == "quick":  # 2 CPU cores, about an hour
        # fp32: bf16 autocast is emulated on a CPU without AVX512-BF16 (Table 1's quick preset)
        # 600 steps (LIBERO's limit) to collect and evaluate: the scripted T3 (open the top
        # drawer, then put the bowl inside) takes 394-590 (docs/libero.md); an episode ends 10
        # steps after its success anyway
        return {"data": dict(attempts_per_task=10, demos_per_task=8, max_steps=600,
                             resolution=64, workers=2),
                "model": dict(latent_dim=64, cnn_width=16),
                "train": dict(max_steps=1000, batch_size=48, val_every=500, lr=5e-4,
                              precision="32-true", num_workers=0),
                "eval": dict(episodes=5, max_steps=600, train_seeds=(0,))}
    if preset == "state":  # the state variant: qpos through an MLP, no frame drawn; 2 CPU cores
        # give up on a task only after 10 attempts without a success: after 3 (the default)
        # T3, which the script solves 72-80 % of the time with noise, was dropped once (0/3).
        # 12,000 steps: at 3,000 both policies were under-trained (validation still falling,
        # BC 28 % mean success; docs/libero.md, the steps axis)
        return {"data": dict(attempts_per_task=80, demos_per_task=50, max_steps=600,
                             give_up_after=10, render=False, workers=2),
                "model": dict(encoder="mlp", latent_dim=64, mlp_hidden=256, mlp_layers=2),
                "train": dict(max_steps=12000, batch_size=128, val_every=1000, lr=5e-4,
                              precision="32-true", num_workers=0),
                "eval": dict(episodes=10, max_steps=600, train_seeds=PAPER_TRAIN_SEEDS)}
    if preset == "paper":  # GPUs: ViT-Small, 50 episodes x 600 steps per task, 3 training seeds
        return {"data": dict(attempts_per_task=100, demos_per_task=50, max_steps=600,
                             resolution=224, workers=8),
                "model": dict(encoder="vit_small", latent_dim=384, idm_hidden=512,
                              proprio_hidden=128, task_dim=32),
                "train": dict(epochs=20, batch_size=128, lr=5e-4),
                "eval": dict(episodes=50, max_steps=600, train_seeds=PAPER_TRAIN_SEEDS)}
    raise ConfigError(f"unknown preset {preset!r} for {LIBERO_ENV} (table2); choose from "
                      f"{', '.join(LIBERO_PRESETS)}")


# --- presets --------------------------------------------------------------------------------------
def _preset_sections(preset: str, env: str) -> dict[str, dict[str, Any]]:
    """Per-preset, per-env values (everything else is the section's default)."""
    if preset == "smoke":
        return {
            "data": dict(episodes=4, episode_steps=60, resolution=32, workers=1,
                         episodes_per_shard=2),
            "model": dict(latent_dim=8, cnn_width=8),
            "rwm": dict(idm_hidden=32, segment=3),
            "lewm": dict(segment=3, pred_layers=1, pred_heads=2, pred_dim_head=8, pred_mlp=32,
                         proj_hidden=32, sigreg_dirs=64),
            "gcidm": dict(gcidm_hidden=32),
            "train": dict(max_steps=12, batch_size=16, val_every=6, num_workers=0,
                          lr=1e-3, warmup_frac=0.1),
            "plan": dict(cem_samples=16, cem_iters=2, cem_topk=4),
            "eval": dict(episodes=4, eval_seeds=(0,), train_seeds=(0,), num_envs=2, strips=1),
            "probe": dict(hidden=16, batch_size=64),
        }
    if preset == "quick":
        data = dict(episodes=200, episode_steps=200, resolution=64, workers=2)
        # Reacher: the paper's 5e-5 is for 10 epochs of a large dataset; our steps need more.
        # fp32: a CPU without AVX512-BF16 or AMX emulates bf16 autocast, 1.7x slower per
        # step (RWM 1.84 -> 1.06 s, LeWM 1.98 -> 1.17 s at batch 64 on this 2-core machine).
        train = dict(max_steps=800, batch_size=64, val_every=200, precision="32-true",
                     lr=5e-4 if env != "reacher" else 3e-4)
        if env == "reacher":
            # 800 steps as the other envs (until December 2026: 3200, half of the default
            # table's compute). i.i.d. random torques give the IDM a weak signal: the state
            # oracle reaches 40 % after 800 steps and 100 % after 1600, while RWM stays at the
            # random floor from 400 to 3200 (`harness run scaling`, docs/fidelity.md).
            # Antialiased frames keep the 1-2 px arm visible at 64 px (a linear state probe:
            # R^2 0.82 vs 0.78).
            data.update(supersample=4)
        if env == "cube":
            # OGBench's arm meshes render at ~17 frames/s here: rendering only the frames that
            # training reads (every frame_skip-th) buys 5x the episodes for the same time.
            data.update(episodes=250, render_every=5)
        return {
            "data": data,
            "train": train,
            # One training seed keeps the default table1 (3 methods x 4 envs) about an hour on
            # 2 cores (61 min measured); add seeds with --set eval.train_seeds=0,42,3072 for
            # mean +- std.
            "eval": dict(episodes=30, eval_seeds=(0, 1, 42), train_seeds=(0,), num_envs=10),
            # CEM 300 x 10 (LeWM's lighter setting) keeps a LeWM evaluation within minutes on
            # 2 cores; 300 x 30 costs ~3x more. The paper preset keeps 300 x 30.
            "plan": dict(cem_iters=10),
            # The paper's one epoch is on ~100x more data; on the quick datasets one epoch is
            # 30-150 optimiser steps and underfits (Cube state R^2 0.13 after 1 epoch).
            "probe": dict(epochs=10),
        }
    if preset in ("state", "state_smoke"):
        return _state_sections(preset, env)
    if preset == "paper":
        return {
            "data": dict(episodes=2000, resolution=224, workers=8),
            "model": dict(encoder="vit_tiny", latent_dim=192),
            "rwm": dict(idm_hidden=512),
            "lewm": dict(pred_layers=6, pred_heads=16, pred_dim_head=64, pred_mlp=2048,
                         proj_hidden=2048),
            "gcidm": dict(gcidm_hidden=512),
            "train": dict(epochs=10, batch_size=128, lr=5e-4 if env != "reacher" else 5e-5,
                          num_workers=6),
            "eval": dict(episodes=100, eval_seeds=(0, 1, 42), train_seeds=PAPER_TRAIN_SEEDS,
                         num_envs=20),
        }
    raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")


STATE_EPISODES: dict[str, int] = {"pusht": 2000, "tworoom": 10000, "cube": 2000,
                                  "reacher": 10000}
"""The state preset's episodes per env: the anchors' 10,000 where the env's physics collects
them in minutes on 2 cores (TwoRoom about 8,000 env steps/s per process render-free, Reacher
4,300); PushT (730: pymunk and the expert) and Cube (236: OGBench's MuJoCo step, 3 ms) take
2,000 (10x the pixel default), which alone costs Cube about 20 minutes on 2 cores."""


def _state_sections(preset: str, env: str) -> dict[str, dict[str, Any]]:
    """The state track: every method reads the probe state through an MLP encoder, on
    render-free data at (or near) the anchors' scale. ``state_smoke`` is its tiny version for
    tests."""
    smoke = preset == "state_smoke"
    data = dict(episodes=STATE_EPISODES.get(env, 2000), episode_steps=100 if env == "tworoom" else 200,
                render=False, workers=2, episodes_per_shard=100)
    train = dict(max_steps=5000, batch_size=128, val_every=1000, val_batches=20,
                 num_workers=0, precision="32-true", lr=5e-4 if env != "reacher" else 3e-4)
    ev = dict(episodes=100, eval_seeds=(0, 1, 42), train_seeds=PAPER_TRAIN_SEEDS, num_envs=20)
    model = dict(encoder="mlp", latent_dim=32, mlp_hidden=128, mlp_layers=2)
    out = {"data": data, "model": model, "train": train, "eval": ev, "probe": dict(epochs=3),
           # LeWM's step is the state track's dearest (0.40 s with SIGReg's 1024 directions,
           # 0.10 s with 64, on one core; RWM's 0.04): 64 directions; and CEM 300 x 10 as the
           # quick preset (300 x 30 costs 3.4 s of planning per episode here)
           "lewm": dict(sigreg_dirs=64), "plan": dict(cem_iters=10)}
    if smoke:
        data.update(episodes=6, episode_steps=60, workers=1, episodes_per_shard=3)
        model.update(latent_dim=8, mlp_hidden=32)
        train.update(max_steps=12, batch_size=16, val_every=6, val_batches=2, lr=1e-3,
                     warmup_frac=0.1)
        ev.update(episodes=4, eval_seeds=(0,), train_seeds=(0,), num_envs=2, strips=1)
        out.update(rwm=dict(idm_hidden=32, segment=3),
                   lewm=dict(segment=3, pred_layers=1, pred_heads=2, pred_dim_head=8,
                             pred_mlp=32, proj_hidden=32, sigreg_dirs=64),
                   gcidm=dict(gcidm_hidden=32),
                   plan=dict(cem_samples=16, cem_iters=2, cem_topk=4),
                   probe=dict(hidden=16, batch_size=64))
    return out


def make_config(preset: str = DEFAULT_PRESET, env: str = "pusht") -> AnyConfig:
    """The resolved config of ``preset`` for ``env`` (a short name or gymnasium id; LIBERO-Goal:
    a :class:`LiberoConfig`)."""
    if env in (LIBERO_ENV, TASK_ENVS[LIBERO_ENV]):
        return parse(LiberoConfig, {"preset": preset, **_libero_sections(preset)})
    try:
        env = env_name(env)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    sections = _preset_sections(preset, env)
    sections["data"] = {"policy": DEFAULT_POLICY[env], **sections.get("data", {})}
    return parse(Config, {"env": env, "preset": preset, **sections})


# --- overrides ------------------------------------------------------------------------------------
def _section_class(section: str, cls: type[BaseModel] = Config) -> type[BaseModel]:
    return cls.model_fields[section].annotation


def field_info(key: str, cls: type[BaseModel] = Config) -> FieldInfo:
    """The schema field of a ``section.field`` key of the config class ``cls``; a ConfigError
    names the valid ones."""
    sections = [k for k in cls.model_fields if k not in ("env", "preset")]
    if "." not in key:
        raise ConfigError(f"bad key {key!r}: expected section.field with section in "
                          f"{', '.join(sections)}")
    section, name = key.split(".", 1)
    if section not in sections:
        where = f" for {LIBERO_ENV} (table2)" if cls is LiberoConfig else ""
        raise ConfigError(f"unknown config section {section!r}{where}; choose from "
                          f"{', '.join(sections)}")
    fields = _section_class(section, cls).model_fields
    if name not in fields:
        raise ConfigError(f"unknown key {key!r}; valid {section} keys: {', '.join(fields)}")
    return fields[name]


def _raw(value: str, annotation: Any) -> Any:
    """A ``--set`` string as pydantic input: tuples from ``0,1`` or ``(0, 1)``, else the string
    itself (pydantic coerces it as it would a JSON value)."""
    if typing.get_origin(annotation) is tuple:
        v = value.strip()
        if v.startswith(("(", "[")):
            try:
                return ast.literal_eval(v)
            except (ValueError, SyntaxError):
                return v
        return [x.strip() for x in v.split(",") if x.strip()]
    return value.strip()


def apply_overrides(cfg: AnyConfig, overrides: list[str] | tuple[str, ...]) -> AnyConfig:
    """Apply ``section.field=value`` strings, then validate the whole config once (so their
    order does not matter); unknown keys and bad values raise ConfigError."""
    if not overrides:
        return cfg
    d = cfg.model_dump()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"bad override {item!r}: expected section.field=value")
        key, value = (s.strip() for s in item.split("=", 1))
        annotation = field_info(key, type(cfg)).annotation
        section, name = key.split(".", 1)
        d[section][name] = _raw(value, annotation)
    return parse(type(cfg), d)


# --- what one cell needs of its config --------------------------------------------------------------
def check_cell(cfg: AnyConfig, method: str, final: str) -> None:
    """The ranges that depend on what a cell runs (its method and last stage), checked before any
    work starts; a ConfigError names the fields. A field no stage of the cell reads is never
    checked (a GC-IDM horizon does not stop an RWM run)."""
    if isinstance(cfg, LiberoConfig):
        if final not in ("collect", "train", "eval"):
            raise ConfigError(f"{LIBERO_ENV} has no {final} stage (Table 2 collects, trains "
                              "and evaluates)")
        check_logger(cfg.train.logger)
        if (method in LIBERO_METHODS and final != "collect" and not cfg.data.render
                and cfg.model.encoder != "mlp"):
            raise ConfigError(f"{method} with model.encoder={cfg.model.encoder} reads frames, "
                              "but data.render=false collects none; set model.encoder=mlp "
                              "(the state variant) or data.render=true")
        return
    d = cfg.data
    fs = cfg.model.frame_skip
    if method in METHODS and final in ("train", "eval", "probe"):
        from models.methods import reads_frames

        spec = METHODS[method]
        if not d.render and reads_frames(method, cfg.model):
            raise ConfigError(f"{method} with model.encoder={cfg.model.encoder} reads frames, "
                              "but data.render=false collects none; set model.encoder=mlp "
                              "(the state encoder) or data.render=true")
        seg = getattr(cfg, spec.section).segment
        field = "gcidm.gcidm_max_horizon" if spec.section == "gcidm" else f"{spec.section}.segment"
        check_logger(cfg.train.logger)  # an optional logger's package is installed
        if seg * fs > d.episode_steps:
            raise ConfigError(f"{field}={seg} model steps x model.frame_skip={fs} = {seg * fs} "
                              f"env steps do not fit in an episode of data.episode_steps="
                              f"{d.episode_steps}; shorten the one or lengthen the other")
    if method == EXTERNAL:
        if final != "eval":
            raise ConfigError("the external row is evaluated, never trained or probed")
        check_policy_entry(cfg.eval.policy)
    if final == "eval":
        ev = cfg.eval
        if ev.goal_offset > d.episode_steps:
            raise ConfigError(f"eval.goal_offset={ev.goal_offset} does not fit in an episode of "
                              f"data.episode_steps={d.episode_steps} (a start row needs the goal "
                              "that many steps later in its episode)")
        if ev.start_split == "heldout" and d.episodes < 2:
            raise ConfigError("eval.start_split=heldout needs data.episodes >= 2 (episodes kept "
                              "out of training)")
        if method in METHODS and "cem_topk" in METHODS[method].plan_fields \
                and cfg.plan.cem_topk > cfg.plan.cem_samples:
            raise ConfigError(f"plan.cem_topk={cfg.plan.cem_topk} must be at most "
                              f"plan.cem_samples={cfg.plan.cem_samples} (the elites are among "
                              "the samples)")
    if final == "probe" and d.episodes < 2:
        raise ConfigError("probes need data.episodes >= 2 (an episode-split validation set)")


EXTERNAL = "external"
"""The row of an outside goal-conditioned policy (``eval.policy``), evaluated without training."""


def check_policy_entry(path: str) -> None:
    """An ``eval.policy`` that names a callable (importing its module); a ConfigError says
    what is wrong."""
    import importlib

    if not path or ":" not in path:
        raise ConfigError(f"eval.policy={path!r}: expected package.module:factory (harness eval "
                          "--policy package.module:factory)")
    mod, _, attr = path.partition(":")
    try:
        obj = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"eval.policy={path!r} cannot be loaded ({type(e).__name__}: {e}); "
                          "install its package or fix the path") from None
    if not callable(obj):
        raise ConfigError(f"eval.policy={path!r} is not callable: it must be a factory "
                          "factory(env, *, seed, frame_skip) -> planner")


# --- serialisation and hashing --------------------------------------------------------------------
def to_dict(obj: BaseModel) -> dict[str, Any]:
    """A config (or section) as plain JSON values."""
    return obj.model_dump(mode="json")


def from_dict(d: dict[str, Any]) -> AnyConfig:
    """A config from plain values (a file, a worker's arguments), validated (LIBERO-Goal's by
    its ``env``)."""
    return parse(LiberoConfig if d.get("env") == LIBERO_ENV else Config, d)


def stable_hash(obj: Any, n: int = 10) -> str:
    """A short content hash of a JSON-able object (configs are dumped first)."""
    if isinstance(obj, BaseModel):
        obj = to_dict(obj)
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:n]


def describe(section: str, cls: type[BaseModel] = Config) -> list[tuple[str, str]]:
    """(field, docstring) of each field of a section (of the config class ``cls``)."""
    return [(name, " ".join((f.description or "").split()))
            for name, f in _section_class(section, cls).model_fields.items()]

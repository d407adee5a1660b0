"""The config sections of ``models``: one shared by every learned method (``model``), one per
method (``rwm``, ``lewm``, ``gcidm``), optimisation (``train``) and planning (``plan``).

A checkpoint stores the sections its module was built from as plain dicts and validates them
with these classes when it is loaded (``models.checkpoints.load_module``), without the harness.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from envs.config import ConfigError, Section

PIXEL_ENCODERS = ("cnn", "vit_tiny")
"""``model.encoder`` values that read frames."""
STATE_ENCODERS = ("mlp",)
"""``model.encoder`` values that read the probe state."""


class ModelConfig(Section):
    """The encoder and the model-step grid, shared by every learned method."""

    encoder: Literal["cnn", "vit_tiny", "mlp"] = "cnn"
    """Encoder architecture: ``cnn`` (GroupNorm CNN for 64 px), ``vit_tiny`` (ViT-Tiny/14; the
    resolution must be a multiple of 14) or ``mlp`` (the state track: an MLP over the env's
    probe state, angles as cos/sin, standardised on the training rows, as OGBench's and
    TD-MPC2's state tasks; no frame is read, so ``data.render=false`` suffices)."""
    latent_dim: int = Field(32, ge=1)
    """Output dimension of the encoder (the latent z)."""
    cnn_width: int = Field(16, ge=4)
    """Channels of the first CNN layer (doubling per layer, 4 layers: 16-32-64-128); ``cnn``
    only."""
    mlp_hidden: int = Field(256, ge=1)
    """Hidden width of the state encoder; ``mlp`` only."""
    mlp_layers: int = Field(2, ge=1)
    """Hidden layers of the state encoder (SiLU), then a linear layer to the latent; ``mlp``
    only."""
    latent_norm: Literal["batchnorm", "layernorm", "none"] = "batchnorm"
    """Normalisation of z: ``batchnorm`` (per-dimension standardisation, affine off; keeps
    L_consist from being satisfied by shrinking z and commutes with interpolation),
    ``layernorm`` (per-sample, no affine) or ``none``. LeWM and GC-IDM ignore it (LeWM's
    projector and SIGReg take its place)."""
    frame_skip: int = Field(5, ge=1)
    """Env steps per model step; the action of a model step is the block of frame_skip actions."""
    history: int = Field(3, ge=1)
    """Observation history k: the IDM sees z_{i-k+1..i} and z_{i+1}; LeWM's predictor context."""


class RWMConfig(Section):
    """The RWM objective: IDM on constructed latent paths (paper section 3.3)."""

    idm_hidden: int = Field(256, ge=1)
    """Hidden width of the 3-layer IDM MLP."""
    segment: int = Field(5, ge=2)
    """Segment length u - t in model steps for the constructed path."""
    segment_min: int = Field(0, ge=0)
    """If in 1..segment-1, each training sample's path ends after a length drawn uniformly in
    segment_min..segment (the planner's shrinking horizon asks the IDM for paths of every length
    up to the goal); 0: every path is ``segment`` long (the paper is silent)."""
    loss_int: bool = True
    """Use L_int: IDM on neighbouring constructed points (the paper's main term)."""
    loss_enc: bool = True
    """Use L_enc: IDM on neighbouring encoded points."""
    loss_consist: bool = True
    """Use L_consist: |z~_i - z_i|^2 on the interior points."""
    lambda_enc: float = Field(1.0, ge=0)
    """Weight of L_enc (not given in the paper; a sweep dimension)."""
    lambda_consist: float = Field(1.0, ge=0)
    """Weight of L_consist (not given in the paper; a sweep dimension)."""
    consist_stopgrad: Literal["none", "encoded", "constructed"] = "none"
    """Gradient stopping in L_consist: ``none`` (both sides), ``encoded`` (stop-grad on z_i, so
    only the endpoints move) or ``constructed`` (stop-grad on z~_i). The paper is silent; ``none``
    is the literal reading of its loss."""

    @model_validator(mode="after")
    def _one_loss(self):
        if self.segment_min > self.segment:
            raise ValueError(f"rwm.segment_min={self.segment_min} must be at most "
                             f"rwm.segment={self.segment}")
        if not (self.loss_int or self.loss_enc or self.loss_consist):
            raise ValueError("at least one RWM loss term must be on (rwm.loss_int, rwm.loss_enc, "
                             "rwm.loss_consist)")
        return self


class LeWMConfig(Section):
    """The LeWM baseline (PROTOCOL.md: LeWM's yaml): predictor, projector and SIGReg."""

    segment: int = Field(5, ge=1)
    """Model steps of a training sample; the predictor is trained on every window of
    ``model.history`` embeddings inside it."""
    pred_layers: int = Field(2, ge=1)
    """Predictor: causal transformer blocks (LeWM: 6)."""
    pred_heads: int = Field(4, ge=1)
    """Predictor: attention heads (LeWM: 16)."""
    pred_dim_head: int = Field(16, ge=1)
    """Predictor: dimension per head (LeWM: 64)."""
    pred_mlp: int = Field(256, ge=1)
    """Predictor: MLP width (LeWM: 2048)."""
    pred_dropout: float = Field(0.1, ge=0, lt=1)
    """Predictor: dropout."""
    proj_hidden: int = Field(256, ge=1)
    """Projector hidden width (LeWM: 2048)."""
    sigreg_weight: float = Field(0.09, ge=0)
    """Weight of SIGReg in the LeWM loss."""
    sigreg_dirs: int = Field(1024, ge=1)
    """SIGReg random projection directions."""


class GCIDMConfig(Section):
    """The GC-IDM baseline: a goal-conditioned IDM on frozen LeWM embeddings."""

    gcidm_hidden: int = Field(256, ge=1)
    """MLP hidden width."""
    gcidm_max_horizon: int = Field(10, ge=1)
    """Largest remaining horizon (model steps) between state and goal; training samples are
    segments of this many model steps."""

    @property
    def segment(self) -> int:
        """Model steps of a training sample."""
        return self.gcidm_max_horizon


class TrainConfig(Section):
    """Optimisation (the paper's Table 4 for the paper preset)."""

    max_steps: int = Field(1500, ge=1)
    """Optimiser steps (ignored when epochs > 0)."""
    epochs: int = Field(0, ge=0)
    """If > 0, train for this many epochs and ignore max_steps."""
    batch_size: int = Field(128, ge=2)
    """Segments per batch."""
    lr: float = Field(5e-4, gt=0)
    """AdamW learning rate (paper: 5e-4, Reacher 5e-5)."""
    weight_decay: float = Field(1e-3, ge=0)
    """AdamW weight decay."""
    warmup_frac: float = Field(0.05, ge=0, le=1)
    """Fraction of the steps with linear warmup before the cosine decay."""
    grad_clip: float = Field(1.0, ge=0)
    """Gradient-norm clipping (0: off)."""
    precision: Literal["bf16-mixed", "16-mixed", "32-true"] = "bf16-mixed"
    """Lightning precision (bf16 autocast on CPU and GPU); the ``-true`` half and double
    precisions are not supported (the encoders take float32 frames)."""
    val_frac: float = Field(0.1, gt=0, lt=1)
    """Sample-level validation split."""
    heldout_frac: float = Field(0.0, ge=0, lt=1)
    """Fraction of episodes held out of training entirely (episode-level, seed 0), so that
    ``eval.start_split=heldout`` can start episodes from data the model never saw."""
    val_every: int = Field(250, ge=1)
    """Validate (and checkpoint) every this many optimiser steps."""
    val_batches: int = Field(20, ge=0)
    """Validation during training reads a fixed, seeded subset of this many batches of the
    validation split (0: all of it), so that its cost does not grow with the dataset; the final
    validation after the last step, whose metrics ``summary.json`` reports, reads the whole
    split (up to ``final_val_batches``). Validation only monitors: the model kept is the last
    step's, whatever it shows."""
    final_val_batches: int = Field(100, ge=0)
    """The final validation (its metrics are ``summary.json``'s) reads a fixed, seeded subset of
    this many batches of the validation split when the split is larger (0: all of it). At the
    quick preset's 200 episodes the split is smaller, so it reads all of it; at 2,000 episodes
    the whole split (550 batches) cost as much as 500 training steps."""
    num_workers: int = Field(1, ge=0)
    """DataLoader worker processes."""
    threads: int = Field(1, ge=0)
    """torch CPU threads of a training, whatever runs it (``harness train``, ``harness run``'s
    stage processes, a cluster job), so that a model folder's weights are a function of its key:
    another thread count changes them bit for bit, so a count other than 1 enters the model key
    (0 reads as 1; at most this machine's cores)."""
    accelerator: Literal["auto", "cpu", "gpu", "cuda", "mps"] = "auto"
    """Lightning accelerator: ``auto`` (a visible GPU, else the CPU), ``cpu``, ``gpu``/``cuda``
    or ``mps``. Evaluation and probes run on the device the model trained on."""
    devices: int = Field(1, ge=1)
    """Devices of one training (GPUs, or CPU processes with ``accelerator=cpu``). Above 1 the
    training is data-parallel (``strategy=ddp``, one process per device): each process takes
    ``batch_size`` segments, so one step sees ``devices x batch_size`` and an epoch has
    ``devices`` times fewer steps (part of the model key when not 1)."""
    strategy: Literal["auto", "ddp"] = "auto"
    """Lightning strategy: ``auto`` (one device; ``ddp`` when devices > 1) or ``ddp`` (one
    process per device, gradients all-reduced; Lightning's DDPStrategy)."""
    logger: Literal["csv", "tensorboard", "wandb"] = "csv"
    """Where training logs go besides ``metrics.csv`` (always written, the harness reads it):
    ``csv`` (only it), ``tensorboard`` (``<run>/tensorboard/``, extra ``.[tensorboard]``) or
    ``wandb`` (``<run>/wandb/``, offline unless ``WANDB_MODE=online``; extra ``.[wandb]``)."""


class PlanConfig(Section):
    """Planning at evaluation time (each method reads only its own fields)."""

    h: int = Field(5, ge=1)
    """RWM: closed-loop interval, env steps executed between two replans (paper default 5)."""
    horizon: int = Field(0, ge=0)
    """RWM: path length H in model steps. 0: the paper's shrinking horizon, H = max(1, model
    steps remaining to the goal's time index); > 0: a fixed H at every replan."""
    cem_samples: int = Field(300, ge=1)
    """LeWM: CEM samples per iteration."""
    cem_iters: int = Field(30, ge=1)
    """LeWM: CEM iterations."""
    cem_topk: int = Field(30, ge=1)
    """LeWM: CEM elites."""
    cem_horizon: int = Field(5, ge=1)
    """LeWM: CEM horizon in model steps."""
    cem_receding: int = Field(5, ge=1)
    """LeWM: model steps of each CEM plan executed before replanning (5 blocks = 25 env
    steps)."""


LOGGER_EXTRAS = {"tensorboard": ("tensorboard", "tensorboardX"), "wandb": ("wandb",)}
"""``train.logger`` -> the modules of which one must be importable (the extra that installs it
has the logger's name: ``pip install -e '.[tensorboard]'``)."""


def check_logger(name: str) -> None:
    """A ConfigError naming the extra to install when ``train.logger=name`` cannot import its
    package."""
    import importlib.util

    mods = LOGGER_EXTRAS.get(name, ())
    if mods and not any(importlib.util.find_spec(m) for m in mods):
        raise ConfigError(f"train.logger={name} needs the {mods[0]} package: pip install -e "
                          f"'.[{name}]' (or choose train.logger=csv)")


class LiberoModelConfig(Section):
    """The LIBERO-Goal models: fused encoder, task conditioning, IDM and delta predictor."""

    encoder: Literal["cnn", "vit_small", "mlp"] = "cnn"
    """Observation encoder: ``cnn`` (the 4-layer GroupNorm CNN) or ``vit_small`` (ViT-Small/14,
    384-d, 12 blocks, 6 heads: the paper's LIBERO encoder; resolution a multiple of 14) on the
    agent-view image, or ``mlp`` on the simulator's state (the state variant: qpos, i.e. the
    robot's joints and every object's pose, the drawers' and the knob's joints; no frame is
    read)."""
    mlp_hidden: int = Field(256, ge=1)
    """``encoder=mlp``: width of its hidden layers."""
    mlp_layers: int = Field(2, ge=1)
    """``encoder=mlp``: number of its hidden layers."""
    latent_dim: int = Field(64, ge=2)
    """Dimension of the fused latent z."""
    cnn_width: int = Field(16, ge=4)
    """Channels of the CNN's first layer."""
    proprio_hidden: int = Field(64, ge=1)
    """Width of the proprioception MLP before the fusion."""
    task_dim: int = Field(16, ge=1)
    """Task embedding size (a one-hot task id times a learned matrix)."""
    n_tasks: int = Field(10, ge=1)
    """Number of task ids."""
    frame_skip: int = Field(5, ge=1)
    """Env steps per model step (an action block is frame_skip actions)."""
    history: int = Field(2, ge=1)
    """Latents the IDM and the BC head see (z_{t-k+1..t})."""
    segment: int = Field(4, ge=2)
    """Segment length L in model steps (RWM's constructed path and the delta rollout)."""
    idm_hidden: int = Field(256, ge=1)
    """Hidden width of the IDM, the BC head and the delta predictor."""
    lambda_enc: float = Field(1.0, ge=0)
    """Weight of L_enc."""
    lambda_consist: float = Field(1.0, ge=0)
    """Weight of L_consist."""
    lambda_delta: float = Field(1.0, ge=0)
    """Weight of the delta predictor's loss."""
    delta_history: int = Field(1, ge=1)
    """Latents the delta predictor reads (z_{t-m+1..t}; at most ``model.history``): 1 is
    D(z_t, task); 2 also sees z_{t-1}, i.e. how the scene is moving (the qpos and the
    proprioception hold positions, no velocities). Its rollout slides the window over its own
    predictions."""

    delta_target: Literal["next", "interpolation"] = "next"
    """What the delta predictor's rollout is trained against: ``next``, the demonstration's
    encoded future latents z_{t+1..t+L}; ``interpolation``, the points of RWM's constructed path
    from z_t to z_{t+L} (the pairs L_int trains the IDM on), reading the paper's "the predicted
    latent delta replaces the unavailable goal-conditioned latent displacement" literally: then
    D(z_t) is the step (z_{t+L} - z_t) / L towards the latent L model steps ahead."""

    int_path: Literal["interpolation", "delta"] = "interpolation"
    """The path L_int's IDM decodes into the segment's actions: ``interpolation``, RWM's
    constructed straight path (the goal-image method's); ``delta``, the delta predictor's
    rollout from z_t, the path RWM acts on here (the test-time path, as the straight path is
    for the goal-image envs; not detached, so the action error also trains the predictor).
    L_consist stays on the straight path."""

    @model_validator(mode="after")
    def _delta_window(self):
        if self.delta_history > self.history:
            raise ValueError(f"model.delta_history={self.delta_history} must be at most "
                             f"model.history={self.history}")
        return self

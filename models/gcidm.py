"""GC-IDM baseline: a goal-conditioned inverse dynamics MLP on frozen LeWM embeddings.

    a^_i = MLP(e_i, e_{i+j}, j / gcidm_max_horizon)     the action block of model step i

``e`` are the embeddings of a trained LeWM model (``LeWMModule.encode_emb``: encoder + projector,
eval mode), frozen: GC-IDM learns only the MLP (the GC-IDM paper amortises planning on a fixed
world-model latent space). Training pairs come from the batch's segment e_t .. e_u (L model steps,
L = ``gcidm.gcidm_max_horizon``, the config's ``segment``): per sample,
``L`` pairs are drawn with the horizon j uniform in 1..L and the start i uniform in 0..L-j, and
the target is the standardised action block a_i. The encoder is frozen, so a training embeds
every frame its samples read once, before the first step (``GCIDMModule.embed_dataset``, in
memory only), and its batches carry row indices instead of frames (``embeds_once``): the same
embeddings as encoding each batch's frames (to float rounding), at a tenth of the encoder calls
on the quick preset (800 steps x 64 samples x 7 frames against 40,000 frames).

The frozen LeWM lives inside the GC-IDM module (``self.lewm``), rebuilt in ``__init__`` from the
LeWM hyperparameters stored in this module's own hyperparameters, so a GC-IDM checkpoint holds
the LeWM weights and ``load_module(gcidm_run)`` needs no other run folder.

Planning (``gcidm_planner``) acts every env step: each call embeds the current and goal images
(one encoder call on 2N images per env step, i.e. five times the encoder calls of RWM at h=5),
predicts the block for the remaining horizon ``ceil(steps_to_goal / frame_skip)`` clamped to
[1, gcidm_max_horizon], and returns its first action only, (N, 1, A).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from envs.config import parse
from models.checkpoints import load_module
from models.config import GCIDMConfig, PlanConfig
from models.lewm import LeWMModule
from models.lit import R2, WorldModelModule
from models.planners import observations


class GoalIDM(nn.Module):
    """3-layer MLP: (e_t (..., D), e_goal (..., D), horizon (..., 1)) -> (..., fs*A)."""

    def __init__(self, latent_dim: int, action_block: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(2 * latent_dim + 1, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, action_block),
        )

    def forward(self, z: torch.Tensor, z_goal: torch.Tensor, horizon: torch.Tensor):
        return self.net(torch.cat([z, z_goal, horizon], -1).float())


class GoalIDMBase(WorldModelModule):
    """A goal-conditioned IDM head trained on pairs of a segment (GC-IDM, and the state
    oracle's GC policy): a subclass sets ``idm``, ``max_horizon``, ``_r2`` and ``encode``."""

    frozen_encoder = True
    """Whether the embeddings are computed without gradients (GC-IDM's frozen LeWM, the
    oracle's fixed latent); False trains the encoder with the head (a goal-conditioned policy
    learned end to end, such as the example plug-in's)."""

    def horizon_feature(self, j: torch.Tensor) -> torch.Tensor:
        """Remaining model steps (...,) -> the normalised input feature (..., 1)."""
        return (j.float() / self.max_horizon)[..., None]

    def predict(self, z: torch.Tensor, z_goal: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """(..., D), (..., D), remaining model steps j (...,) -> standardised block (..., fs*A)."""
        return self.idm(z, z_goal, self.horizon_feature(j))

    def embed_batch(self, batch: dict) -> torch.Tensor:
        """The embeddings (B, F, D) of a training batch's observations."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen_encoder):
            return self.encode(self.observations(batch))

    def losses(self, batch, generator: torch.Generator | None = None) -> dict:
        k = self.mcfg.history
        emb = self.embed_batch(batch)  # (B, F, D)
        seg = emb[:, k - 1:].float()  # (B, L+1, D)
        acts = batch["actions"]  # (B, L, fs*A)
        b, L = acts.shape[:2]
        dev = acts.device
        gdev = generator.device if generator is not None else dev
        # per sample L pairs: j ~ U{1..L}, i ~ U{0..L-j}
        u = torch.rand((b, L, 2), generator=generator, device=gdev).to(dev)
        j = 1 + (u[..., 0] * L).long().clamp_max(L - 1)  # (B, P)
        i = (u[..., 1] * (L - j + 1)).long().clamp_max(L - j)  # (B, P)
        rows = torch.arange(b, device=dev)[:, None]
        z_t, z_g = seg[rows, i], seg[rows, i + j]  # (B, P, D)
        target = acts[rows, i]  # (B, P, fs*A)
        pred = self.predict(z_t, z_g, j)
        loss = F.mse_loss(pred, target)
        return {"total": loss, "pred": pred, "target": target}

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        self._check_finite(out["total"])
        self.log("train/loss", out["total"], on_step=True)
        return out["total"]

    def on_validation_epoch_start(self):
        self._r2.reset()

    def validation_step(self, batch, batch_idx):
        gen = torch.Generator(device="cpu").manual_seed(batch_idx)  # fixed pairs
        out = self.losses(batch, gen)
        self._r2.update(out["pred"], out["target"])
        self.log("val/l_act", out["total"], batch_size=len(batch["actions"]), on_epoch=True)

    def on_validation_epoch_end(self):
        self.log("val/r2_act", self._r2.compute())


class GCIDMModule(GoalIDMBase):
    """The GC-IDM MLP plus the frozen LeWM that embeds its inputs.

    ``lewm_hparams`` are the LeWM module's constructor arguments (its ``hparams``); they are saved
    with this module's hyperparameters so Lightning's ``load_from_checkpoint`` rebuilds the LeWM
    submodule before loading the (self-contained) state dict.
    """

    method = "gcidm"

    learned_encoder = False  # the frozen LeWM's
    embeds_once = True
    """Its training batches carry row indices, not frames: every frame a sample reads is
    embedded once by :meth:`embed_dataset` (``models.train.data_module`` reads this)."""

    def __init__(self, model: dict, gcidm: dict, train: dict, *, resolution: int,
                 action_dim: int, total_steps: int, lewm_hparams: dict, obs_dim: int = 0,
                 obs_angles: tuple[int, ...] = ()):
        super().__init__(model, train, resolution=resolution, action_dim=action_dim,
                         total_steps=total_steps, obs_dim=obs_dim, obs_angles=obs_angles)
        self.cfg = c = parse(GCIDMConfig, gcidm, "gcidm")
        self.segment = c.segment

        self.lewm = LeWMModule(**dict(lewm_hparams))
        self.lewm.requires_grad_(False)
        self.lewm.eval()
        self.encoder = self.lewm.encoder  # GC-IDM has no encoder but the frozen LeWM's
        self.max_horizon = c.gcidm_max_horizon
        self.idm = GoalIDM(self.lewm.mcfg.latent_dim, self.block, c.gcidm_hidden)
        self._r2 = R2()

    def train(self, mode: bool = True):
        """Lightning switches modes around validation; the LeWM stays in eval mode."""
        super().train(mode)
        self.lewm.eval()
        return self

    @property
    def reads_state(self) -> bool:
        return self.lewm.reads_state

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 (..., H, W, 3) frames or probe states (..., P) -> (..., D) frozen LeWM
        embeddings."""
        return self.lewm.encode_emb(obs)

    @torch.no_grad()
    def embed_dataset(self, dm, chunk: int = 512) -> int:
        """Embed, with the frozen LeWM, every dataset frame that a sample of ``dm``'s splits
        reads (its training and validation segments), ``chunk`` frames at a time; training and
        validation then look the embeddings up by row (:meth:`embed_batch`). Returns the number
        of rows embedded."""
        import time

        t0 = time.thread_time()
        view = dm.view
        rows = np.unique(np.concatenate([view.frame_rows(a).ravel()
                                         for a in (dm.train_anchors, dm.val_anchors)]))
        device = next(self.lewm.parameters()).device
        table = torch.full((len(dm.ds), self.lewm.mcfg.latent_dim), float("nan"))
        for i in range(0, len(rows), chunk):
            part = rows[i:i + chunk]
            frames = torch.from_numpy(dm.ds.pixels(part)).to(device)
            table[torch.from_numpy(part)] = self.encode(frames).cpu()
        self._table = table
        self.embedded = {"rows": len(rows), "cpu_s": time.thread_time() - t0}
        """What the embedding cost (the rehearsal scales it to the full dataset)."""
        return len(rows)

    def embed_batch(self, batch: dict) -> torch.Tensor:
        """A batch's embeddings: looked up by row once :meth:`embed_dataset` has run (a batch
        without frames), else encoded."""
        table = getattr(self, "_table", None)
        if table is None or "frames" in batch:
            return super().embed_batch(batch)
        rows = batch["rows"]
        return table[rows.cpu()].to(rows.device)

    @classmethod
    def for_training(cls, kwargs: dict, trains_on: str | None = None, dm=None) -> GCIDMModule:
        """The GC-IDM module to train: the finished LeWM run ``trains_on`` loaded, frozen and
        copied inside (the action statistics, set by ``train``, are those of the same dataset
        as LeWM's)."""
        if trains_on is None:
            raise ValueError("GC-IDM trains on a finished LeWM run; none given")
        lewm = load_module(trains_on)
        if getattr(lewm, "method", None) != "lewm":
            raise ValueError(f"{trains_on} is not a LeWM run")
        module = cls(**kwargs, lewm_hparams=dict(lewm.hparams))
        module.lewm.load_state_dict(lewm.state_dict())
        module.lewm.requires_grad_(False)
        module.lewm.eval()
        if dm is not None and not dm.frames and not module.reads_state:
            module.embed_dataset(dm)  # its batches carry rows (embeds_once)
        return module


class GCIDMPlanner:
    """Acts every env step: one encoder call (current + goal), one MLP call, first action."""

    name = "gcidm"

    def __init__(self, module: GCIDMModule, device: str | torch.device | None = None):
        if device is None:
            device = next(module.parameters()).device
        self.device = torch.device(device)
        self.module = module.to(self.device).eval()
        self.frame_skip, self.history = module.mcfg.frame_skip, 1
        self.source = "probe" if module.reads_state else "pixels"

    def remaining(self, steps_to_goal: np.ndarray) -> np.ndarray:
        """Model steps to the goal's time index, ceil(steps / frame_skip) in [1, max horizon]."""
        j = -(-np.asarray(steps_to_goal, np.int64) // self.frame_skip)
        return np.clip(j, 1, self.module.max_horizon)

    @torch.no_grad()
    def plan(self, ctx) -> np.ndarray:
        mod = self.module
        cur, goal = observations(ctx, self.source)
        n = len(cur)
        obs = np.concatenate([cur, goal])  # (2N, ...)
        z = mod.encode(torch.from_numpy(np.ascontiguousarray(obs)).to(self.device))
        j = torch.from_numpy(self.remaining(ctx.steps_to_goal)).to(self.device)  # (N,)
        block = mod.predict(z[:n], z[n:], j)  # (N, fs*A) standardised
        act = mod.unstandardise_blocks(block)[:, :1]  # (N, 1, A) first action of the block
        return np.clip(act.float().cpu().numpy(), ctx.action_low,
                       ctx.action_high).astype(np.float32)


def gcidm_planner(module: GCIDMModule, plan: PlanConfig | None = None, *, seed: int = 0,
                  device: str | torch.device | None = None) -> GCIDMPlanner:
    """The GC-IDM planner of a trained module (the uniform planner signature of
    ``models.methods``: GC-IDM reads no plan field and is deterministic, so ``plan`` and ``seed``
    are not used)."""
    return GCIDMPlanner(module, device=device)

"""RWM for LIBERO-Goal (the paper's Appendix "Implementation Details on Libero-Goal Test") and its
behaviour-cloning reference.

The goal is not observed, so the goal latent z_g that RWM interpolates towards is replaced by a
**delta predictor** D(z, task) that predicts the next latent displacement; the path is built from
those displacements, z^_{t+1} = z_t + D(z_t, task), z^_{t+2} = z^_{t+1} + D(z^_{t+1}, task), ...,
and the IDM decodes each consecutive pair into an action block. The visual latent is **fused with
the robot's proprioception** (z = norm(W [f(o); g(p)])) and the **task id conditions** both the
delta predictor and the IDM (a learned task embedding, i.e. a one-hot task id times a matrix).

Training on the demonstrations' segments o_t .. o_u (L = u - t model steps, history k):

    L_int, L_enc, L_consist   RWM's three losses (``models.rwm.rwm_losses``) with the task IDM
    L_delta = 1/L sum_{j=1}^{L} |z^_{t+j} - sg(y_j)|^2       the delta predictor's rollout
                                                              against y: the future latents
                                                              z_{t+j} (model.delta_target=next)
                                                              or the constructed path's points
                                                              (=interpolation)
    L = L_int + lambda_enc L_enc + lambda_consist L_consist + lambda_delta L_delta

The behaviour-cloning reference (:class:`BCModule`) has the same fused encoder and task embedding
and an action head on (z_{t-k+1..t}, task) trained on the same action blocks with MSE.

Both policies act the same way at evaluation (:class:`LiberoPolicy`): encode the current frame
and proprioception, produce the next action block(s) and execute ``h`` env steps before the next
replan.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
from torch import nn

from envs.config import parse
from envs.libero_demos import episode_tasks
from models.config import LiberoModelConfig, TrainConfig
from models.data import SegmentDataModule, SegmentSet
from models.encoders import CNNEncoder, LatentNorm, StateMLP, ViTEncoder
from models.lit import adamw_warmup_cosine
from models.methods import LIBERO_METHODS
from models.rwm import construct, idm_windows, rwm_losses

METHODS = tuple(LIBERO_METHODS)
"""The learned rows of Table 2 (registered in ``models.methods``)."""


# --- modules ------------------------------------------------------------------------------------
def backbone(cfg: LiberoModelConfig, resolution: int, probe_dim: int = 0) -> nn.Module:
    if cfg.encoder == "cnn":
        return CNNEncoder(resolution, cfg.latent_dim, cfg.cnn_width)
    if cfg.encoder == "mlp":  # the state variant: qpos, standardised on the training rows
        if probe_dim < 1:
            raise ValueError("model.encoder=mlp needs the dataset's probe-state size")
        return StateMLP(probe_dim, (), cfg.latent_dim, cfg.mlp_hidden, cfg.mlp_layers)
    return ViTEncoder(resolution, cfg.latent_dim, patch=14, dim=384, depth=12, heads=6, mlp=1536)


class FusedEncoder(nn.Module):
    """Observations (uint8 images (..., H, W, 3), or states (..., S) for ``encoder=mlp``) and
    standardised proprio (..., P) -> z (..., D)."""

    def __init__(self, cfg: LiberoModelConfig, resolution: int, proprio_dim: int,
                 probe_dim: int = 0):
        super().__init__()
        self.obs_dims = 1 if cfg.encoder == "mlp" else 3  # trailing dims of one observation
        self.visual = backbone(cfg, resolution, probe_dim)
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, cfg.proprio_hidden), nn.SiLU(),
                                     nn.Linear(cfg.proprio_hidden, cfg.proprio_hidden))
        self.fuse = nn.Linear(cfg.latent_dim + cfg.proprio_hidden, cfg.latent_dim)
        self.norm = LatentNorm("batchnorm", cfg.latent_dim)

    def forward(self, obs: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        d = self.obs_dims
        lead = obs.shape[:-d]
        v = self.visual(obs.reshape(-1, *obs.shape[-d:]))  # (N, D)
        p = self.proprio(proprio.reshape(-1, proprio.shape[-1]).float())  # (N, Hp)
        z = self.fuse(torch.cat([v.float(), p.float()], -1))
        return self.norm(z).reshape(*lead, -1)


class TaskMLP(nn.Module):
    """A 3-layer MLP on (flattened inputs, task embedding)."""

    def __init__(self, d_in: int, d_out: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, hidden),
                                 nn.SiLU(), nn.Linear(hidden, d_out))

    def forward(self, *parts: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([p.float() for p in parts], -1))


class LiberoBase(L.LightningModule):
    """Fused encoder, task embedding, proprio/action statistics, AdamW + warmup + cosine."""

    method = ""

    def __init__(self, model: dict, train: dict, *, resolution: int, action_dim: int,
                 proprio_dim: int, total_steps: int, probe_dim: int = 0):
        # the arguments are those ``models.train`` passes every method (its config sections as
        # plain dicts), so a checkpoint rebuilds the module alone
        super().__init__()
        self.save_hyperparameters()
        self.cfg = parse(LiberoModelConfig, model, "model")
        self.tcfg = parse(TrainConfig, train, "train")
        self.resolution, self.action_dim, self.total_steps = resolution, action_dim, total_steps
        self.block = self.cfg.frame_skip * action_dim
        self.encoder = FusedEncoder(self.cfg, resolution, proprio_dim, probe_dim)
        self.reads_frames = self.cfg.encoder != "mlp"
        self.task_emb = nn.Embedding(self.cfg.n_tasks, self.cfg.task_dim)
        for name, dim in (("action_mean", action_dim), ("proprio_mean", proprio_dim)):
            self.register_buffer(name, torch.zeros(dim))
        for name, dim in (("action_std", action_dim), ("proprio_std", proprio_dim)):
            self.register_buffer(name, torch.ones(dim))

    def set_stats(self, stats: dict) -> None:
        for k, v in stats.items():
            getattr(self, k).copy_(torch.as_tensor(v))

    def set_action_stats(self, mean, std) -> None:
        self.set_stats({"action_mean": mean, "action_std": std})

    @classmethod
    def for_training(cls, kwargs: dict, trains_on=None, dm=None):
        """The module ``models.train`` trains: its proprioception size and statistics from the
        demonstrations of ``dm`` (a :class:`LiberoDataModule`)."""
        module = cls(**kwargs, proprio_dim=dm.ds.proprio.shape[1],
                     probe_dim=dm.ds.probe_state.shape[1])
        module.set_stats(dm.proprio_stats())
        if not module.reads_frames:  # the state encoder's standardisation: training rows
            module.encoder.visual.features.fit(dm.ds.probe_state[dm.train_rows()])
        return module

    def encode(self, obs: torch.Tensor, proprio_raw: torch.Tensor) -> torch.Tensor:
        """Raw proprio (standardised here) and uint8 frames (or raw states) -> z."""
        p = (proprio_raw.float() - self.proprio_mean) / self.proprio_std
        return self.encoder(obs, p)

    def observations(self, batch) -> torch.Tensor:
        """What the encoder reads of a batch: its frames, or its states (``encoder=mlp``)."""
        return batch["frames"] if self.reads_frames else batch["probe"]

    def unstandardise_blocks(self, blocks: torch.Tensor) -> torch.Tensor:
        """(..., fs*A) standardised -> (..., fs, A) raw actions."""
        a = blocks.float().reshape(*blocks.shape[:-1], self.cfg.frame_skip, self.action_dim)
        return a * self.action_std + self.action_mean

    def configure_optimizers(self):
        return adamw_warmup_cosine(self.parameters(), self.tcfg, self.total_steps)

    def losses(self, batch) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        if not torch.isfinite(out["loss"]):
            raise FloatingPointError(f"non-finite training loss at step {self.global_step}")
        self.log_dict({f"train/{k}": v for k, v in out.items()}, on_step=True)
        return out["loss"]

    def validation_step(self, batch, batch_idx):
        out = self.losses(batch)
        self.log_dict({f"val/{k}": v for k, v in out.items()}, on_epoch=True,
                      batch_size=len(batch["task"]))

    # --- acting -----------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, z_hist: torch.Tensor, task: torch.Tensor, blocks: int) -> torch.Tensor:
        """z_hist (N, k, D) latents (oldest first), task (N,) -> (N, blocks, fs, A) raw actions."""
        raise NotImplementedError

    @torch.no_grad()
    def action_errors(self, batch) -> dict[str, torch.Tensor]:
        """Per-segment errors on demonstration segments, offline: ``policy``, the squared error
        (standardised action units, mean over the block) of the first action block the policy
        would execute from the segment's first model step (what ``eval.h`` = frame_skip acts
        on); RWM adds what its two stages contribute (:meth:`RWMLiberoModule.action_errors`)."""
        raise NotImplementedError


class RWMLiberoModule(LiberoBase):
    """RWM with a delta predictor, proprio fusion and task conditioning."""

    method = "rwm_libero"

    def __init__(self, **kw):
        super().__init__(**kw)
        c, D = self.cfg, self.cfg.latent_dim
        self.idm = TaskMLP((c.history + 1) * D + c.task_dim, self.block, c.idm_hidden)
        self.delta = TaskMLP(c.delta_history * D + c.task_dim, D, c.idm_hidden)

    def _idm(self, temb: torch.Tensor):
        def call(hist: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
            e = temb[:, None].expand(hist.shape[0], hist.shape[1], -1)  # (B, L, E)
            return self.idm(hist.flatten(-2), nxt, e)
        return call

    def rollout(self, window: torch.Tensor, temb: torch.Tensor, steps: int) -> torch.Tensor:
        """The delta predictor's path from the last ``delta_history`` latents (B, m, D), oldest
        first -> (B, steps, D): z^_{j} = z^_{j-1} + D(z^_{j-m..j-1}), the window sliding over
        its own predictions."""
        out = []
        for _ in range(steps):
            z = window[:, -1] + self.delta(window.flatten(-2), temb)
            out.append(z)
            window = torch.cat([window[:, 1:], z[:, None]], 1)
        return torch.stack(out, 1)

    def losses(self, batch):
        c, k = self.cfg, self.cfg.history
        z = self.encode(self.observations(batch), batch["proprio"])  # (B, k-1+L+1, D)
        temb = self.task_emb(batch["task"])  # (B, E)
        on_line = c.int_path == "interpolation"
        r = rwm_losses(z, batch["actions"], self._idm(temb), history=k, use_int=on_line,
                       lambda_enc=c.lambda_enc, lambda_consist=c.lambda_consist)
        seg = z[:, k - 1:]  # (B, L+1, D)
        m, steps = c.delta_history, seg.shape[1] - 1
        pred = self.rollout(z[:, k - m:k], temb, steps)  # (B, L, D)
        target = seg[:, 1:] if c.delta_target == "next" else \
            construct(seg[:, 0], seg[:, -1], steps)[:, 1:]
        l_delta = ((pred.float() - target.detach().float()) ** 2).mean()
        l_int, total = r.int, r.total
        if not on_line:  # L_int on the path RWM acts on: z_{t-k+1..t} then the rollout
            hist, nxt = idm_windows(torch.cat([z[:, :k], pred], 1), k)
            l_int = ((self._idm(temb)(hist, nxt).float() - batch["actions"].float()) ** 2).mean()
            total = total + l_int
        total = total + c.lambda_delta * l_delta
        return {"loss": total, "l_int": l_int, "l_enc": r.enc, "l_consist": r.consist,
                "l_delta": l_delta}

    @torch.no_grad()
    def act(self, z_hist, task, blocks):
        temb = self.task_emb(task)
        path = self.rollout(z_hist[:, -self.cfg.delta_history:], temb, blocks)  # (N, blocks, D)
        seq = torch.cat([z_hist, path], 1)  # (N, k + blocks, D)
        hist, nxt = idm_windows(seq, self.cfg.history)  # (N, blocks, k, D), (N, blocks, D)
        return self.unstandardise_blocks(self._idm(temb)(hist, nxt))


    @torch.no_grad()
    def action_errors(self, batch):
        """``policy``: the IDM on the delta predictor's next latent (what RWM acts on);
        ``idm_true``: the IDM on the demonstration's encoded next latent; ``delta_err2`` and
        ``disp2``: |z^_{t+1} - z_{t+1}|^2 and |z_{t+1} - z_t|^2 (their sums' ratio: the share of
        the displacement the delta predictor leaves unexplained)."""
        k, m = self.cfg.history, self.cfg.delta_history
        z = self.encode(self.observations(batch), batch["proprio"])
        temb = self.task_emb(batch["task"])
        hist, nxt = idm_windows(z, k)  # (B, L, k, D), (B, L, D)
        zhat = self.rollout(z[:, k - m:k], temb, 1)  # (B, 1, D)
        call, a = self._idm(temb), batch["actions"].float()[:, :1]
        return {"policy": ((call(hist[:, :1], zhat) - a) ** 2).mean((1, 2)),
                "idm_true": ((call(hist[:, :1], nxt[:, :1]) - a) ** 2).mean((1, 2)),
                "delta_err2": ((zhat[:, 0] - nxt[:, 0]) ** 2).sum(-1),
                "disp2": ((nxt[:, 0] - z[:, k - 1]) ** 2).sum(-1)}


class BCModule(LiberoBase):
    """Behaviour cloning: an action head on (z_{t-k+1..t}, task)."""

    method = "bc_libero"

    def __init__(self, **kw):
        super().__init__(**kw)
        c = self.cfg
        self.head = TaskMLP(c.history * c.latent_dim + c.task_dim, self.block, c.idm_hidden)

    def losses(self, batch):
        k = self.cfg.history
        z = self.encode(self.observations(batch), batch["proprio"])
        temb = self.task_emb(batch["task"])
        hist, _ = idm_windows(z, k)  # (B, L, k, D)
        e = temb[:, None].expand(hist.shape[0], hist.shape[1], -1)
        pred = self.head(hist.flatten(-2), e)
        loss = ((pred.float() - batch["actions"].float()) ** 2).mean()
        return {"loss": loss}

    @torch.no_grad()
    def act(self, z_hist, task, blocks):
        pred = self.head(z_hist.flatten(-2), self.task_emb(task))  # (N, fs*A): one block
        return self.unstandardise_blocks(pred)[:, None]


    @torch.no_grad()
    def action_errors(self, batch):
        """``policy``: the head's first block against the demonstration's."""
        k = self.cfg.history
        z = self.encode(self.observations(batch), batch["proprio"])
        hist, _ = idm_windows(z, k)
        pred = self.head(hist[:, 0].flatten(-2), self.task_emb(batch["task"]))
        return {"policy": ((pred.float() - batch["actions"].float()[:, 0]) ** 2).mean(-1)}


MODULES = {"rwm_libero": RWMLiberoModule, "bc_libero": BCModule}


# --- data ---------------------------------------------------------------------------------------
class LiberoSegments(SegmentSet):
    """A :class:`models.data.SegmentSet` whose batches also hold each frame's proprioception and
    the episode's task id."""

    def __init__(self, view, anchors, mean, std, frames: bool = True):
        super().__init__(view, anchors, mean, std, frames)
        self.tasks = episode_tasks(view.ds)  # the task of every row

    def batch(self, idx) -> dict[str, torch.Tensor]:
        out = super().batch(idx)
        a = self.anchors[np.asarray(idx)]
        out["proprio"] = torch.from_numpy(self.view.ds.proprio[out["rows"].numpy()])
        out["task"] = torch.from_numpy(self.tasks[a])
        return out


class LiberoDataModule(SegmentDataModule):
    """The demonstrations' segments, split, loaded and resumed as every method's
    (``models.data.SegmentDataModule``), with proprioception and task ids in each batch."""

    set_class = LiberoSegments

    def train_rows(self) -> np.ndarray:
        """The training split's anchor rows (an episode's last row excluded)."""
        return self.train_anchors[~self.ds.last[self.train_anchors]]

    def proprio_stats(self) -> dict[str, np.ndarray]:
        """Mean and std of the proprioception on the training split's rows."""
        p = self.ds.proprio[self.train_rows()]
        return {"proprio_mean": p.mean(0), "proprio_std": p.std(0) + 1e-6}


class LiberoPolicy:
    """Closed-loop acting: every ``h`` env steps encode the frame (or state) and proprio and
    return the actions of the next ``h`` env steps. The IDM and the BC head read latents one
    model step (``frame_skip`` env steps) apart, so ``h`` must divide the frame skip: the policy
    keeps the latents it encoded and takes every (frame_skip / h)-th. ``h`` = frame_skip executes
    one action block per replan; a smaller ``h`` replans inside a block (receding horizon: the
    first ``h`` actions of each predicted block)."""

    def __init__(self, module: LiberoBase, h: int, device="cpu"):
        self.m, self.h, self.device = module, int(h), torch.device(device)
        self.fs = module.cfg.frame_skip
        if self.h < 1 or self.fs % self.h:
            raise ValueError(f"eval.h={h} must divide the model's frame skip {self.fs} (its "
                             f"latent history is {self.fs} env steps apart)")
        self.stride = self.fs // self.h
        self.hist: list[torch.Tensor] = []

    def reset(self) -> None:
        self.hist = []

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, proprio: np.ndarray, task: int) -> np.ndarray:
        """obs (pixels (H, W, 3), or the state (S,) for ``encoder=mlp``), proprio (P,) -> (h, A)
        raw actions."""
        z = self.m.encode(torch.from_numpy(np.ascontiguousarray(obs))[None].to(self.device),
                          torch.from_numpy(np.asarray(proprio, np.float32))[None]
                          .to(self.device))[0]
        k, st = self.m.cfg.history, self.stride
        self.hist = (self.hist + [z])[-((k - 1) * st + 1):]
        last = len(self.hist) - 1  # z_{t-j*fs}, clamped to the episode's first latent
        hist = [self.hist[max(0, last - j * st)] for j in range(k - 1, -1, -1)]
        acts = self.m.act(torch.stack(hist)[None], torch.tensor([task], device=self.device),
                          1)  # (1, 1, fs, A)
        return acts[0].reshape(-1, self.m.action_dim)[: self.h].cpu().numpy()

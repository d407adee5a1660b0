"""LightningModules: a shared base (optimiser, schedule, action statistics, R^2 bookkeeping) and
the RWM module. Baselines subclass ``WorldModelModule`` too."""

from __future__ import annotations

import math

import lightning as L
import torch

from envs import env_spec
from envs.config import parse
from models.config import STATE_ENCODERS, ModelConfig, RWMConfig, TrainConfig
from models.encoders import Encoder
from models.rwm import IDM, rwm_losses


def adamw_warmup_cosine(params, tcfg, total_steps: int) -> dict:
    """Lightning's optimizer config of every training here: AdamW (``train.lr``,
    ``train.weight_decay``), a linear warmup over ``train.warmup_frac`` of the steps, then a
    cosine decay to 0, stepped every optimiser step."""
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    total = max(1, total_steps)
    warm = max(1, int(total * tcfg.warmup_frac))

    def lr_at(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = min(1.0, (step - warm) / max(1, total - warm))
        return 0.5 * (1 + math.cos(math.pi * progress))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

class R2:
    """Streaming R^2 = 1 - SSE/SST over all elements, per-dimension SST (targets standardised)."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.n, self.s, self.ss, self.sse = 0, 0.0, 0.0, 0.0

    def update(self, pred: torch.Tensor, target: torch.Tensor):
        p = pred.detach().float().reshape(-1, pred.shape[-1])
        t = target.detach().float().reshape(-1, target.shape[-1])
        self.n += len(t)
        self.s = self.s + t.sum(0)
        self.ss = self.ss + (t * t).sum(0)
        self.sse = self.sse + ((p - t) ** 2).sum(0)

    def compute(self) -> float:
        if self.n < 2:
            return float("nan")
        sst = self.ss - self.s * self.s / self.n
        return float(1 - self.sse.sum() / sst.sum().clamp_min(1e-8))


class LinearStateProbe:
    """A linear (ridge) probe of the state from z, refitted at every validation: half of the
    validation samples fit it, the other half measure it. Reports R^2 over the probe state
    (angles as cos/sin) and, where the env has angles, their RMSE in rad: a cheap running view
    of how much of the state the encoder keeps (issue: Reacher's joint-angle RMSE)."""

    MAX = 4096

    def __init__(self, angles: tuple[int, ...] = ()):
        self.angles = tuple(angles)
        self.reset()

    def reset(self):
        self.z, self.s = [], []

    def update(self, z: torch.Tensor, s: torch.Tensor):
        if sum(len(x) for x in self.z) < self.MAX:
            self.z.append(z.detach().float().cpu())
            self.s.append(s.detach().double().cpu())

    def _targets(self, s: torch.Tensor) -> torch.Tensor:
        lin = [i for i in range(s.shape[1]) if i not in self.angles]
        parts = [s[:, lin]] + ([torch.cos(s[:, list(self.angles)]),
                                torch.sin(s[:, list(self.angles)])] if self.angles else [])
        return torch.cat(parts, 1)

    def compute(self) -> dict[str, float]:
        if not self.z:
            return {}
        z, s = torch.cat(self.z).double(), torch.cat(self.s)
        n = len(z) // 2
        if n < 8:
            return {}
        y = self._targets(s)
        x = torch.cat([z, torch.ones(len(z), 1, dtype=z.dtype)], 1)
        xa, ya, xb, yb = x[:n], y[:n], x[n:], y[n:]
        mu, sd = ya.mean(0), ya.std(0).clamp_min(1e-8)
        a = xa.T @ xa + 1e-3 * len(xa) * torch.eye(x.shape[1], dtype=x.dtype)
        w = torch.linalg.solve(a, xa.T @ ((ya - mu) / sd))
        pred = (xb @ w) * sd + mu
        r2 = 1 - ((pred - yb) ** 2).sum(0) / ((yb - yb.mean(0)) ** 2).sum(0).clamp_min(1e-8)
        out = {"val/state_r2": float(r2.mean())}
        if self.angles:
            k = len(self.angles)
            ang = torch.atan2(pred[:, -k:], pred[:, -2 * k:-k])
            err = torch.remainder(ang - s[n:, list(self.angles)] + torch.pi, 2 * torch.pi) - torch.pi
            out["val/angle_rmse"] = float(err.pow(2).mean().sqrt())
        return out


class WorldModelModule(L.LightningModule):
    """Common parts: the encoder, action statistics, AdamW + linear warmup + cosine.

    A subclass takes its own config section as a keyword argument named after it (``rwm``,
    ``lewm``, ...). The sections are saved as plain dicts in the checkpoint's hyperparameters and
    validated with ``models.config`` when it is loaded, so a checkpoint is self-contained.
    """

    method = ""
    segment: int
    """Model steps of a training sample (the probes use it for the constructed points)."""
    learned_encoder = True
    """False for the state oracles: their latent is a fixed function of the probe state."""
    embeds_once = False
    """True for a module whose pixel encoder is frozen and that embeds every frame its
    training reads once (GC-IDM): its training batches then carry row indices, no frames."""

    def __init__(self, model: dict, train: dict, *, resolution: int, action_dim: int,
                 total_steps: int, obs_dim: int = 0, obs_angles: tuple[int, ...] = ()):
        super().__init__()
        self.save_hyperparameters()  # the arguments of the subclass's __init__ too
        self.mcfg = parse(ModelConfig, model, "model")
        self.tcfg = parse(TrainConfig, train, "train")
        self.resolution, self.action_dim, self.total_steps = resolution, action_dim, total_steps
        self.block = self.mcfg.frame_skip * action_dim
        self.obs = {"obs_dim": int(obs_dim), "obs_angles": tuple(obs_angles)}
        """The probe state's size and angles (a state encoder's input; 0 for pixels)."""
        if self.learned_encoder:
            self.encoder = self.make_encoder(self.mcfg.latent_norm)
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))

    def make_encoder(self, latent_norm: str) -> Encoder:
        """The ``model`` section's encoder with the given latent normalisation."""
        m = self.mcfg
        return Encoder(m.encoder, self.resolution, m.latent_dim, m.cnn_width, latent_norm,
                       mlp_hidden=m.mlp_hidden, mlp_layers=m.mlp_layers, **self.obs)

    @property
    def reads_state(self) -> bool:
        """Whether the model observes the probe state (a state encoder or an oracle), not
        frames."""
        return not self.learned_encoder or self.mcfg.encoder in STATE_ENCODERS

    def observations(self, batch: dict) -> torch.Tensor:
        """What the encoder reads of a batch: probe states (B, F, P) or frames (B, F, H, W, 3)."""
        return batch["probe"] if self.reads_state else batch["frames"]

    def set_action_stats(self, mean, std):
        self.action_mean.copy_(torch.as_tensor(mean))
        self.action_std.copy_(torch.as_tensor(std))

    def standardise(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw env actions (..., A) -> standardised."""
        return (actions - self.action_mean) / self.action_std

    def unstandardise_blocks(self, blocks: torch.Tensor) -> torch.Tensor:
        """Standardised blocks (..., frame_skip * A) -> raw actions (..., frame_skip, A)."""
        a = blocks.reshape(*blocks.shape[:-1], self.mcfg.frame_skip, self.action_dim)
        return a * self.action_std + self.action_mean

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encoder(frames)

    def configure_optimizers(self):
        return adamw_warmup_cosine(self.parameters(), self.tcfg, self.total_steps)

    def _check_finite(self, loss: torch.Tensor):
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss at step {self.global_step}")

    @classmethod
    def for_training(cls, kwargs: dict, trains_on: str | None = None, dm=None):
        """The module to train from its constructor arguments (``trains_on``: the run folder
        of the model this method trains on, see ``models.methods.Method.trains_on``; ``dm``:
        the DataModule it will train on, for modules whose shape or fixed statistics depend on
        the data)."""
        module = cls(**kwargs)
        module.track_state(dm)
        if dm is not None and module.learned_encoder and module.reads_state:
            module.encoder.fit(dm.train_probe_states())  # the state encoder's standardisation
        return module

    def track_state(self, dm) -> None:
        """Track a linear state probe at every validation (the env's angles from its spec)."""
        if dm is None:
            return

        self.state_probe = LinearStateProbe(tuple(env_spec(dm.ds.env).probe_angles))


def segment_lengths(cfg: RWMConfig, n: int, device) -> torch.Tensor | None:
    """Per-sample path lengths for one training batch: uniform in
    ``rwm.segment_min .. rwm.segment`` (None when they are equal: the fixed length)."""
    lo = cfg.segment_min if cfg.segment_min > 0 else cfg.segment
    if lo >= cfg.segment:
        return None
    return torch.randint(lo, cfg.segment + 1, (n,), device=device)


class RWMModule(WorldModelModule):
    """Encoder + IDM trained with L_int, L_enc and L_consist (switchable)."""

    method = "rwm"

    def __init__(self, model: dict, rwm: dict, train: dict, *, resolution: int, action_dim: int,
                 total_steps: int, obs_dim: int = 0, obs_angles: tuple[int, ...] = ()):
        super().__init__(model, train, resolution=resolution, action_dim=action_dim,
                         total_steps=total_steps, obs_dim=obs_dim, obs_angles=obs_angles)
        self.cfg = parse(RWMConfig, rwm, "rwm")
        self.segment = self.cfg.segment
        m = self.mcfg
        self.idm = IDM(m.latent_dim, m.history, self.block, self.cfg.idm_hidden)
        self._r2_enc, self._r2_int = R2(), R2()

    def losses(self, batch):
        c = self.cfg
        z = self.encode(self.observations(batch))  # (B, k-1+L+1, D)
        return rwm_losses(z, batch["actions"], self.idm, history=self.mcfg.history,
                          use_int=c.loss_int, use_enc=c.loss_enc, use_consist=c.loss_consist,
                          lambda_enc=c.lambda_enc, lambda_consist=c.lambda_consist,
                          consist_stopgrad=c.consist_stopgrad,
                          lengths=segment_lengths(c, len(z), z.device))

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        self._check_finite(out.total)
        self.log_dict({"train/loss": out.total, "train/l_int": out.int, "train/l_enc": out.enc,
                       "train/l_consist": out.consist}, prog_bar=False, on_step=True)
        return out.total

    def on_validation_epoch_start(self):
        self._r2_enc.reset()
        self._r2_int.reset()
        if getattr(self, "state_probe", None) is not None:
            self.state_probe.reset()

    def validation_step(self, batch, batch_idx):
        m = self.mcfg
        z = self.encode(self.observations(batch))
        if getattr(self, "state_probe", None) is not None and "probe" in batch:
            self.state_probe.update(z[:, m.history - 1], batch["probe"][:, m.history - 1])
        # all three terms are always measured on validation, whichever are trained
        out = rwm_losses(z, batch["actions"], self.idm, history=m.history)
        self._r2_enc.update(out.pred_enc, batch["actions"])
        self._r2_int.update(out.pred_int, batch["actions"])
        bs = len(z)
        self.log_dict({"val/l_int": out.int, "val/l_enc": out.enc, "val/l_consist": out.consist},
                      batch_size=bs, on_epoch=True)

    def on_validation_epoch_end(self):
        self.log("val/r2_enc", self._r2_enc.compute())
        self.log("val/r2_int", self._r2_int.compute())
        if getattr(self, "state_probe", None) is not None:
            for k, v in self.state_probe.compute().items():
                self.log(k, v)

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
    L_delta = 1/L sum_{j=1}^{L} |z^_{t+j} - sg(z_{t+j})|^2    the delta predictor's rollout
                                                              against the future latents
    L = L_int + lambda_enc L_enc + lambda_consist L_consist + lambda_delta L_delta

The behaviour-cloning reference (:class:`BCModule`) has the same fused encoder and task embedding
and an action head on (z_{t-k+1..t}, task) trained on the same action blocks with MSE.

Both policies act the same way at evaluation (:class:`LiberoPolicy`): encode the current frame
and proprioception, produce the next action block(s) and execute ``h`` env steps before the next
replan.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Literal

import lightning as L
import numpy as np
import torch
from pydantic import Field
from torch import nn

from envs.config import Section, parse
from envs.files import read_json, write_json
from envs.libero_demos import episode_tasks
from models.config import TrainConfig
from models.encoders import CNNEncoder, LatentNorm, ViTEncoder
from models.lit import adamw_warmup_cosine
from models.methods import LIBERO_METHODS  # noqa: E402
from models.rwm import idm_windows, rwm_losses

METHODS = tuple(LIBERO_METHODS)
"""The learned rows of Table 2 (registered in ``models.methods``)."""


class LiberoModelConfig(Section):
    """The LIBERO-Goal models: fused encoder, task conditioning, IDM and delta predictor."""

    encoder: Literal["cnn", "vit_small"] = "cnn"
    """Visual encoder: ``cnn`` (the 4-layer GroupNorm CNN) or ``vit_small`` (ViT-Small/14, 384-d,
    12 blocks, 6 heads: the paper's LIBERO encoder; resolution a multiple of 14)."""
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


# --- modules ------------------------------------------------------------------------------------
def backbone(cfg: LiberoModelConfig, resolution: int) -> nn.Module:
    if cfg.encoder == "cnn":
        return CNNEncoder(resolution, cfg.latent_dim, cfg.cnn_width)
    return ViTEncoder(resolution, cfg.latent_dim, patch=14, dim=384, depth=12, heads=6, mlp=1536)


class FusedEncoder(nn.Module):
    """uint8 images (..., H, W, 3) and standardised proprio (..., P) -> z (..., D)."""

    def __init__(self, cfg: LiberoModelConfig, resolution: int, proprio_dim: int):
        super().__init__()
        self.visual = backbone(cfg, resolution)
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, cfg.proprio_hidden), nn.SiLU(),
                                     nn.Linear(cfg.proprio_hidden, cfg.proprio_hidden))
        self.fuse = nn.Linear(cfg.latent_dim + cfg.proprio_hidden, cfg.latent_dim)
        self.norm = LatentNorm("batchnorm", cfg.latent_dim)

    def forward(self, images: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        lead = images.shape[:-3]
        v = self.visual(images.reshape(-1, *images.shape[-3:]))  # (N, D)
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
                 proprio_dim: int, total_steps: int):
        super().__init__()
        self.save_hyperparameters()
        self.cfg = parse(LiberoModelConfig, model, "model")
        self.tcfg = parse(TrainConfig, train, "train")
        self.resolution, self.action_dim, self.total_steps = resolution, action_dim, total_steps
        self.block = self.cfg.frame_skip * action_dim
        self.encoder = FusedEncoder(self.cfg, resolution, proprio_dim)
        self.task_emb = nn.Embedding(self.cfg.n_tasks, self.cfg.task_dim)
        for name, dim in (("action_mean", action_dim), ("proprio_mean", proprio_dim)):
            self.register_buffer(name, torch.zeros(dim))
        for name, dim in (("action_std", action_dim), ("proprio_std", proprio_dim)):
            self.register_buffer(name, torch.ones(dim))

    def set_stats(self, stats: dict) -> None:
        for k, v in stats.items():
            getattr(self, k).copy_(torch.as_tensor(v))

    def encode(self, frames: torch.Tensor, proprio_raw: torch.Tensor) -> torch.Tensor:
        """Raw proprio (standardised here) and uint8 frames -> z."""
        p = (proprio_raw.float() - self.proprio_mean) / self.proprio_std
        return self.encoder(frames, p)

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


class RWMLiberoModule(LiberoBase):
    """RWM with a delta predictor, proprio fusion and task conditioning."""

    method = "rwm_libero"

    def __init__(self, **kw):
        super().__init__(**kw)
        c, D = self.cfg, self.cfg.latent_dim
        self.idm = TaskMLP((c.history + 1) * D + c.task_dim, self.block, c.idm_hidden)
        self.delta = TaskMLP(D + c.task_dim, D, c.idm_hidden)

    def _idm(self, temb: torch.Tensor):
        def call(hist: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
            e = temb[:, None].expand(hist.shape[0], hist.shape[1], -1)  # (B, L, E)
            return self.idm(hist.flatten(-2), nxt, e)
        return call

    def rollout(self, z0: torch.Tensor, temb: torch.Tensor, steps: int) -> torch.Tensor:
        """The delta predictor's path: (B, D) -> (B, steps, D), z^_{j} = z^_{j-1} + D(z^_{j-1})."""
        out, z = [], z0
        for _ in range(steps):
            z = z + self.delta(z, temb)
            out.append(z)
        return torch.stack(out, 1)

    def losses(self, batch):
        c, k = self.cfg, self.cfg.history
        z = self.encode(batch["frames"], batch["proprio"])  # (B, k-1+L+1, D)
        temb = self.task_emb(batch["task"])  # (B, E)
        r = rwm_losses(z, batch["actions"], self._idm(temb), history=k,
                       lambda_enc=c.lambda_enc, lambda_consist=c.lambda_consist)
        seg = z[:, k - 1:]  # (B, L+1, D)
        pred = self.rollout(seg[:, 0], temb, seg.shape[1] - 1)  # (B, L, D)
        l_delta = ((pred.float() - seg[:, 1:].detach().float()) ** 2).mean()
        total = r.total + c.lambda_delta * l_delta
        return {"loss": total, "l_int": r.int, "l_enc": r.enc, "l_consist": r.consist,
                "l_delta": l_delta}

    @torch.no_grad()
    def act(self, z_hist, task, blocks):
        temb = self.task_emb(task)
        path = self.rollout(z_hist[:, -1], temb, blocks)  # (N, blocks, D)
        seq = torch.cat([z_hist, path], 1)  # (N, k + blocks, D)
        hist, nxt = idm_windows(seq, self.cfg.history)  # (N, blocks, k, D), (N, blocks, D)
        return self.unstandardise_blocks(self._idm(temb)(hist, nxt))


class BCModule(LiberoBase):
    """Behaviour cloning: an action head on (z_{t-k+1..t}, task)."""

    method = "bc_libero"

    def __init__(self, **kw):
        super().__init__(**kw)
        c = self.cfg
        self.head = TaskMLP(c.history * c.latent_dim + c.task_dim, self.block, c.idm_hidden)

    def losses(self, batch):
        k = self.cfg.history
        z = self.encode(batch["frames"], batch["proprio"])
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


MODULES = {"rwm_libero": RWMLiberoModule, "bc_libero": BCModule}


# --- data ---------------------------------------------------------------------------------------
class LiberoSegments(torch.utils.data.Dataset):
    """Segments of the frame-skip view with their proprio, standardised action blocks and task."""

    def __init__(self, view, anchors: np.ndarray, tasks: np.ndarray, mean: np.ndarray,
                 std: np.ndarray):
        self.view, self.anchors, self.tasks = view, anchors, tasks
        self.mean, self.std = np.tile(mean, view.fs), np.tile(std, view.fs)

    def __len__(self):
        return len(self.anchors)

    def __getitems__(self, idx):
        a = self.anchors[np.asarray(idx)]
        rows = self.view.frame_rows(a)  # (B, F)
        ds = self.view.ds
        acts = (self.view.action_blocks(a) - self.mean) / self.std
        return {"frames": torch.from_numpy(ds.pixels(rows)),
                "proprio": torch.from_numpy(ds.proprio[rows]),
                "actions": torch.from_numpy(acts.astype(np.float32)),
                "task": torch.from_numpy(self.tasks[a])}

    def __getitem__(self, i):
        return {k: v[0] for k, v in self.__getitems__([i]).items()}


def _identity(b):
    return b


class LiberoDataModule(L.LightningDataModule):
    """A sample-level split (``val_frac``) of the demonstrations' segments, seeded."""

    def __init__(self, ds, cfg: LiberoModelConfig, batch_size: int, val_frac: float, seed: int):
        super().__init__()
        from envs.dataset import SegmentView

        self.ds, self.bs, self.seed = ds, batch_size, seed
        self.view = SegmentView(ds, cfg.frame_skip, cfg.segment, cfg.history)
        if len(self.view) < 4:
            raise ValueError(f"{ds.root}: only {len(self.view)} segments of {cfg.segment} model "
                             "steps; collect more or longer demonstrations")
        rng = np.random.default_rng(seed)
        anchors = rng.permutation(self.view.anchors)
        n_val = max(1, int(round(len(anchors) * val_frac)))
        self.val_anchors, self.train_anchors = np.sort(anchors[:n_val]), np.sort(anchors[n_val:])
        rows = self.train_anchors
        rows = rows[~ds.last[rows]]
        self.stats = {"action_mean": ds.action[rows].mean(0), "action_std":
                      ds.action[rows].std(0) + 1e-6, "proprio_mean": ds.proprio[rows].mean(0),
                      "proprio_std": ds.proprio[rows].std(0) + 1e-6}
        tasks = episode_tasks(ds)
        m, s = self.stats["action_mean"], self.stats["action_std"]
        self.train_set = LiberoSegments(self.view, self.train_anchors, tasks, m, s)
        self.val_set = LiberoSegments(self.view, self.val_anchors, tasks, m, s)

    def _loader(self, ds, shuffle: bool):
        n, bs = len(ds), min(self.bs, len(ds))
        g = torch.Generator().manual_seed(self.seed)
        sampler = torch.utils.data.BatchSampler(
            torch.utils.data.RandomSampler(range(n), generator=g) if shuffle else range(n), bs,
            drop_last=shuffle)
        return torch.utils.data.DataLoader(ds, batch_sampler=sampler, collate_fn=_identity)

    def train_dataloader(self):
        return self._loader(self.train_set, True)

    def val_dataloader(self):
        return self._loader(self.val_set, False)


# --- training and loading -----------------------------------------------------------------------
def _progress_lines(label: str, total: int, every: int = 10):
    """A Lightning callback printing one line per ``every`` % of the steps (logs, pipes: where
    Lightning's bar would be one long line)."""
    class Lines(L.Callback):
        def __init__(self):
            self.t0, self.next = time.perf_counter(), 1

        def on_train_batch_end(self, trainer, *args):
            step = trainer.global_step
            if step * 100 >= self.next * every * total or step == total:
                dt = time.perf_counter() - self.t0
                eta = dt / max(step, 1) * (total - step)
                print(f"{label}: {step}/{total} steps ({dt:.0f}s, ETA {eta:.0f}s)",
                      file=sys.stderr, flush=True)
                self.next = step * 100 // (every * total) + 1

    return Lines()


def train(method: str, ds, out: Path, *, model: LiberoModelConfig, train: TrainConfig,
          seed: int) -> Path:
    """Train ``method`` on the demonstrations ``ds`` into ``out`` (config.json, model.pt,
    summary.json, status.json); a finished run is returned as it is."""
    out = Path(out)
    if (read_json(out / "status.json", {}) or {}).get("state") == "done" and \
            (out / "model.pt").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    if train.threads > 0:
        torch.set_num_threads(train.threads)
    L.seed_everything(seed, workers=True, verbose=False)
    dm = LiberoDataModule(ds, model, train.batch_size, train.val_frac, seed)
    total = train.epochs * (len(dm.train_set) // min(train.batch_size, len(dm.train_set))) \
        if train.epochs > 0 else train.max_steps
    kwargs = dict(model=model.model_dump(mode="json"), train=train.model_dump(mode="json"),
                  resolution=ds.resolution, action_dim=ds.action_dim,
                  proprio_dim=ds.proprio.shape[1], total_steps=total)
    write_json(out / "config.json", {"method": method, "seed": seed, **kwargs,
                                     "dataset": str(ds.root), "dataset_hash": ds.content_hash})
    write_json(out / "status.json", {"state": "running"})
    module = MODULES[method](**kwargs)
    module.set_stats(dm.stats)
    tty = sys.stderr.isatty()
    trainer = L.Trainer(max_steps=total, max_epochs=-1, precision=train.precision,
                        gradient_clip_val=train.grad_clip, accelerator="auto", devices=1,
                        callbacks=[] if tty else [_progress_lines(f"train {method}", total)],
                        logger=False, enable_checkpointing=False, enable_progress_bar=tty,
                        enable_model_summary=False, num_sanity_val_steps=0,
                        val_check_interval=max(1, min(train.val_every, total)),
                        check_val_every_n_epoch=None, default_root_dir=out)
    t0 = time.perf_counter()
    try:
        trainer.fit(module, datamodule=dm)
    except FloatingPointError as e:
        write_json(out / "status.json", {"state": "failed", "error": str(e)})
        raise
    if trainer.interrupted or trainer.global_step < total:  # Ctrl-C: nothing is marked done
        raise KeyboardInterrupt
    wall = time.perf_counter() - t0
    trainer.validate(module, datamodule=dm, verbose=False)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    tmp = out / f"model.pt.tmp{os.getpid()}"
    torch.save(module.state_dict(), tmp)
    os.replace(tmp, out / "model.pt")  # atomic: a reader sees the whole file or none
    device = trainer.strategy.root_device
    write_json(out / "summary.json", {"method": method, "seed": seed, "steps": total,
                                      "wall_s": round(wall, 1), "device": str(device),
                                      "train_samples": len(dm.train_set),
                                      "val_samples": len(dm.val_set), **metrics})
    write_json(out / "status.json", {"state": "done", "wall_s": wall})
    return out


def load(run_dir: str | Path, device: str | torch.device = "cpu") -> LiberoBase:
    """The trained module of a finished run folder, in eval mode."""
    run_dir = Path(run_dir)
    info = json.loads((run_dir / "config.json").read_text())
    kwargs = {k: info[k] for k in ("model", "train", "resolution", "action_dim", "proprio_dim",
                                   "total_steps")}
    module = MODULES[info["method"]](**kwargs)
    module.load_state_dict(torch.load(run_dir / "model.pt", map_location="cpu",
                                      weights_only=True))
    return module.to(device).eval()


class LiberoPolicy:
    """Closed-loop acting: at each replan encode the frame and proprio, keep the last k latents
    per episode, return the actions of the next ``h`` env steps."""

    def __init__(self, module: LiberoBase, h: int, device="cpu"):
        self.m, self.h, self.device = module, int(h), torch.device(device)
        self.fs = module.cfg.frame_skip
        self.hist: list[torch.Tensor] = []

    def reset(self) -> None:
        self.hist = []

    @torch.no_grad()
    def __call__(self, pixels: np.ndarray, proprio: np.ndarray, task: int) -> np.ndarray:
        """pixels (H, W, 3), proprio (P,) -> (h, A) raw actions."""
        z = self.m.encode(torch.from_numpy(np.ascontiguousarray(pixels))[None].to(self.device),
                          torch.from_numpy(np.asarray(proprio, np.float32))[None]
                          .to(self.device))[0]
        k = self.m.cfg.history
        self.hist = (self.hist + [z])[-k:]
        hist = [self.hist[0]] * (k - len(self.hist)) + self.hist  # clamped to the first frame
        blocks = max(1, -(-self.h // self.fs))
        acts = self.m.act(torch.stack(hist)[None], torch.tensor([task], device=self.device),
                          blocks)  # (1, blocks, fs, A)
        return acts[0].reshape(-1, self.m.action_dim)[: self.h].cpu().numpy()

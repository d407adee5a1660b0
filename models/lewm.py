"""LeWM baseline: a JEPA world model trained with next-embedding prediction and SIGReg, planned
with CEM in latent space (PROTOCOL.md, "LeWM's own yaml" and "LeWM's planner").

Model (facts from LeWM's configs, our own code):

    e_i      = proj(f(o_i))                       embedding: encoder, then a BatchNorm MLP projector
    c_i      = act_enc(a_i)                       embedding of the action block of model step i
    e^_{i+1} = pred_proj(P(e_{i-k+1..i}, c_{i-k+1..i}))[-1]
    loss     = MSE(e^_{i+1}, e_{i+1}) + sigreg_weight * SIGReg(e)

* The encoder is the shared backbone of ``models.encoders`` (CNN at 64 px, ViT-Tiny/14 at the
  paper preset) **without** a latent normalisation of its own: LeWM's anti-collapse mechanism is
  the projector (Linear - BatchNorm1d - GELU - Linear, ``latent_dim -> proj_hidden -> latent_dim``)
  and SIGReg on its output. ``model.latent_norm`` (an RWM choice) is therefore ignored here.
  ``encode`` returns the projected embedding ``e``: the space the predictor, SIGReg, the planner
  cost and GC-IDM all use (the raw backbone output is ``module.encoder(frames)``).
* The predictor ``P`` is a causal transformer over a context of ``k = model.history`` embeddings
  (learned absolute positions 0..k-1) whose blocks are AdaLN-zero modulated by the embedding of
  each position's action block (shift/scale/gate from ``SiLU -> Linear``, zero-initialised, so
  every block starts as the identity). Its output goes through a second BatchNorm MLP
  (``pred_proj``), as in LeWM. Note that BatchNorm mixes samples in training mode; in eval mode
  every output depends only on its own and earlier positions (tested).
* Training (teacher forcing): all F frames of a batch are embedded; the segment part
  ``e_t .. e_u`` (the frames that have action blocks) is cut into every window of k consecutive
  embeddings with their k action blocks, and each window's k outputs are regressed on the next
  embeddings, so contexts of length 1..k are all trained (rollouts start from one frame). The k-1
  history frames before the segment have no actions in a batch; they enter SIGReg only.
  No stop-gradient on the targets (LeWM trains end to end; SIGReg prevents the collapse).
* SIGReg is computed per frame index over the batch (the statistic of N = batch samples, LeWM's
  scale for ``sigreg_weight``) and averaged over frame indices and directions.

Planning (``cem_planner``): the current and goal images are embedded, CEM searches standardised
action blocks (mean 0 / std 1) over ``cem_horizon`` model steps, the cost of a candidate is the MSE
between the last predicted embedding and the goal embedding, and all candidates of all episodes
are rolled out in one batched call per CEM iteration. The rollout starts from the current frame
only (planner ``history`` = 1, as LeWM's evaluation): the predictor needs the action of every
context frame, and a PlanContext carries past frames but not the actions executed between them.
The first ``cem_receding`` blocks are executed (5 x 5 = 25 env steps), then the planner replans.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from envs.config import parse
from models.cem import cem
from models.config import LeWMConfig, PlanConfig
from models.lit import R2, WorldModelModule
from models.planners import observations

SIGREG_KNOTS = 17
SIGREG_TMAX = 3.0


# --- SIGReg ----------------------------------------------------------------------------------------
def sigreg(x: torch.Tensor, n_dirs: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Epps-Pulley normality statistic of ``x`` (..., N, D) on ``n_dirs`` random unit directions.

    For each direction u, with s = x @ u (N,) and the standard normal's characteristic function
    phi(t) = exp(-t^2/2), at 17 knots t in [0, 3]::

        err(t) = (mean_n cos(t s_n) - phi(t))^2 + (mean_n sin(t s_n))^2
        stat_u = N * sum_t w(t) err(t),   w(t) = trapezoid weight * phi(t)

    The trapezoid weights integrate over [-3, 3] (the integrand is even in t, so the [0, 3] rule is
    doubled): the scale of LeWM's regulariser, for which ``sigreg_weight = 0.09`` was chosen.
    Returns the mean over directions and over any leading dimensions (a scalar). Each err(t) is
    O(1/N) for standard-normal samples, so the statistic stays O(1), while collapsed or constant
    samples give an O(1) error and an O(N) statistic. Computed in
    float32 outside autocast. The directions are drawn fresh on every call (from ``generator``
    when given).
    """
    with torch.autocast(x.device.type, enabled=False):
        x = x.float()
        n, d = x.shape[-2], x.shape[-1]
        gdev = generator.device if generator is not None else x.device
        dirs = torch.randn(d, n_dirs, generator=generator, device=gdev).to(x.device)
        dirs = dirs / dirs.norm(dim=0, keepdim=True)  # (D, M) unit columns
        proj = x @ dirs  # (..., N, M)
        t = torch.linspace(0.0, SIGREG_TMAX, SIGREG_KNOTS, device=x.device)  # (K,)
        dt = SIGREG_TMAX / (SIGREG_KNOTS - 1)
        trap = torch.full_like(t, 2 * dt)  # doubled trapezoid rule: the integral over [-3, 3]
        trap[[0, -1]] = dt
        phi = torch.exp(-0.5 * t * t)
        weight = trap * phi  # (K,)
        stat = proj.new_zeros(proj.shape[:-2] + proj.shape[-1:])  # (..., M)
        for kk in range(1, SIGREG_KNOTS):  # t = 0 contributes exactly 0
            ts = proj * t[kk]  # (..., N, M)
            err = (ts.cos().mean(-2) - phi[kk]) ** 2 + ts.sin().mean(-2) ** 2  # (..., M)
            stat = stat + weight[kk] * err
        return (stat * n).mean()


# --- networks -----------------------------------------------------------------------------------
def bn_mlp(dim_in: int, hidden: int, dim_out: int) -> nn.Sequential:
    """LeWM's projector shape: Linear - BatchNorm1d - GELU - Linear, on (M, dim_in) inputs."""
    return nn.Sequential(nn.Linear(dim_in, hidden), nn.BatchNorm1d(hidden), nn.GELU(),
                         nn.Linear(hidden, dim_out))


def _apply_flat(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a per-vector net (BatchNorm wants (M, D)) to (..., D)."""
    return net(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], -1)


class AdaLNBlock(nn.Module):
    """Pre-norm causal transformer block with AdaLN-zero conditioning (DiT style).

    ``x`` (B, T, D) tokens, ``c`` (B, T, D) per-position conditioning (the action embedding of
    that step). shift/scale/gate of both sub-layers come from ``Linear(SiLU(c))``, initialised to
    zero, so the block starts as the identity.
    """

    def __init__(self, dim: int, heads: int, dim_head: int, mlp: int, dropout: float):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head, self.dropout = heads, dim_head, dropout
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp, dim), nn.Dropout(dropout))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def attend(self, h: torch.Tensor) -> torch.Tensor:
        b, t, _ = h.shape
        q, k, v = self.qkv(h).view(b, t, 3, self.heads, self.dim_head).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(q, k, v, is_causal=True,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(o.transpose(1, 2).reshape(b, t, -1))  # (B, T, D)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = self.modulation(c).chunk(6, dim=-1)  # each (B, T, D)
        x = x + g1 * self.attend(self.norm1(x) * (1 + sc1) + sh1)
        return x + g2 * self.mlp(self.norm2(x) * (1 + sc2) + sh2)


class Predictor(nn.Module):
    """Causal transformer over at most ``context`` embeddings with AdaLN-zero action blocks:
    (B, T, D) embeddings and (B, T, D) action embeddings -> (B, T, D), output i predicts the
    embedding after step i (before ``pred_proj``)."""

    def __init__(self, dim: int, context: int, layers: int, heads: int, dim_head: int, mlp: int,
                 dropout: float):
        super().__init__()
        self.context = context
        self.pos = nn.Parameter(torch.randn(1, context, dim) * 0.02)
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads, dim_head, mlp, dropout)
                                    for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        t = x.shape[1]
        if t > self.context:
            raise ValueError(f"predictor context is {self.context}, got {t} positions")
        x = x + self.pos[:, :t]
        for blk in self.blocks:
            x = blk(x, c)
        return self.norm(x)


# --- the LightningModule --------------------------------------------------------------------------
class LeWMModule(WorldModelModule):
    """Encoder + projector + action-conditioned causal predictor, trained with MSE + SIGReg."""

    method = "lewm"

    def __init__(self, model: dict, lewm: dict, train: dict, *, resolution: int,
                 action_dim: int, total_steps: int, obs_dim: int = 0,
                 obs_angles: tuple[int, ...] = ()):
        super().__init__(model, train, resolution=resolution, action_dim=action_dim,
                         total_steps=total_steps, obs_dim=obs_dim, obs_angles=obs_angles)
        self.cfg = c = parse(LeWMConfig, lewm, "lewm")
        self.segment = c.segment
        m = self.mcfg
        d = m.latent_dim
        # no latent normalisation in the backbone: the BatchNorm projector + SIGReg replace it
        self.encoder = self.make_encoder("none")
        self.projector = bn_mlp(d, c.proj_hidden, d)
        self.action_encoder = nn.Sequential(nn.Linear(self.block, 4 * d), nn.SiLU(),
                                            nn.Linear(4 * d, d))
        self.predictor = Predictor(d, m.history, c.pred_layers, c.pred_heads, c.pred_dim_head,
                                   c.pred_mlp, c.pred_dropout)
        self.pred_proj = bn_mlp(d, c.proj_hidden, d)
        self._r2 = R2()

    # --- embeddings and prediction ----------------------------------------------------------
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (..., H, W, 3) -> (..., D) embeddings (encoder, then projector)."""
        return _apply_flat(self.projector, self.encoder(frames).float())

    @torch.no_grad()
    def encode_emb(self, frames: torch.Tensor) -> torch.Tensor:
        """Embeddings for planning: as ``encode``, in eval mode (BatchNorm running statistics),
        without gradients; (..., H, W, 3) uint8 -> (..., D) float."""
        was = self.training
        self.eval()
        try:
            return self.encode(frames).float()
        finally:
            self.train(was)

    def predict(self, emb: torch.Tensor, act_emb: torch.Tensor) -> torch.Tensor:
        """emb (B, T, D), act_emb (B, T, D) -> (B, T, D): output i predicts embedding i + 1."""
        return _apply_flat(self.pred_proj, self.predictor(emb, act_emb))

    def rollout(self, z_hist: torch.Tensor, action_blocks: torch.Tensor,
                past_actions: torch.Tensor | None = None) -> torch.Tensor:
        """Autoregressive prediction in embedding space, batched over N sequences.

        Args:
            z_hist: (N, h, D) embeddings of the last h observed frames (h >= 1, usually 1).
            action_blocks: (N, T, fs*A) standardised blocks; block 0 is applied at the last
                frame of ``z_hist``.
            past_actions: (N, h-1, fs*A) the blocks applied at the earlier history frames
                (needed only when h > 1: every context position is conditioned on its action).

        Returns:
            (N, T, D) predicted embeddings after each block. The context is the last
            ``model.history`` embeddings (observed, then predicted).
        """
        n, h, _ = z_hist.shape
        T, k = action_blocks.shape[1], self.mcfg.history
        if h > 1:
            if past_actions is None or past_actions.shape[1] != h - 1:
                raise ValueError("rollout from h > 1 frames needs past_actions (N, h-1, fs*A)")
            action_blocks = torch.cat([past_actions.to(action_blocks), action_blocks], 1)
        c = self.action_encoder(action_blocks.float())  # (N, h-1+T, D), action j at frame j
        seq = z_hist.float()
        for _ in range(T):
            cur = seq.shape[1]  # frames so far; the newest one is frame cur-1
            lo = max(0, cur - k)
            # only the newest output is needed: pred_proj (per token in eval) on it alone
            out = self.predictor(seq[:, lo:], c[:, lo:cur])[:, -1:]  # (N, 1, D)
            nxt = _apply_flat(self.pred_proj, out)  # == self.predict(...)[:, -1:]
            seq = torch.cat([seq, nxt], 1)
        return seq[:, h:]

    # --- training -----------------------------------------------------------------------------
    def _windows(self, emb: torch.Tensor, actions: torch.Tensor):
        """Teacher-forcing windows of the segment: inputs (B*W, w, D), action blocks
        (B*W, w, fs*A) and targets (B*W, w, D), w = min(k, L), W = L - w + 1 per sample."""
        k = self.mcfg.history
        seg = emb[:, k - 1:]  # (B, L+1, D): e_t .. e_u
        L = actions.shape[1]
        w = min(k, L)

        def win(x):  # (B, L, X) -> (B*W, w, X)
            u = x.unfold(1, w, 1).permute(0, 1, 3, 2)  # (B, W, w, X)
            return u.reshape(-1, w, x.shape[-1])

        return win(seg[:, :-1]), win(actions), win(seg[:, 1:])

    def losses(self, batch, generator: torch.Generator | None = None) -> dict:
        c = self.cfg
        emb = self.encode(self.observations(batch))  # (B, F, D), F = k-1 + L + 1
        inp, act, tgt = self._windows(emb, batch["actions"])
        pred = self.predict(inp, self.action_encoder(act.float()))  # (B*W, w, D)
        pred_mse = F.mse_loss(pred.float(), tgt.float())
        reg = sigreg(emb.transpose(0, 1), c.sigreg_dirs, generator)  # per frame index
        total = pred_mse + c.sigreg_weight * reg
        return {"total": total, "pred_mse": pred_mse, "sigreg": reg, "emb": emb, "pred": pred,
                "target": tgt}

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        self._check_finite(out["total"])
        self.log_dict({"train/loss": out["total"], "train/pred_mse": out["pred_mse"],
                       "train/sigreg": out["sigreg"]}, on_step=True)
        return out["total"]

    def on_validation_epoch_start(self):
        self._r2.reset()

    def validation_step(self, batch, batch_idx):
        """val/pred_mse (teacher-forced one-step), val/sigreg (fixed directions), val/r2_pred,
        val/rollout_mse (open loop over the segment from its first frame, the planner's use) and
        two action-free references: val/copy_mse (predicting "no change") and val/emb_std
        (mean per-dimension std of the embeddings; ~1 when SIGReg holds, -> 0 on collapse)."""
        k = self.mcfg.history
        gen = torch.Generator(device="cpu").manual_seed(batch_idx)  # fixed directions
        out = self.losses(batch, gen)
        emb, acts = out["emb"].float(), batch["actions"]
        seg = emb[:, k - 1:]  # (B, L+1, D)
        roll = self.rollout(seg[:, :1], acts)  # (B, L, D)
        self._r2.update(out["pred"], out["target"])
        bs = len(emb)
        self.log_dict({
            "val/pred_mse": out["pred_mse"], "val/sigreg": out["sigreg"],
            "val/loss": out["total"],
            "val/rollout_mse": F.mse_loss(roll, seg[:, 1:]),
            "val/copy_mse": F.mse_loss(seg[:, :-1], seg[:, 1:]),
            "val/emb_std": emb.reshape(-1, emb.shape[-1]).std(0).mean(),
        }, batch_size=bs, on_epoch=True)

    def on_validation_epoch_end(self):
        self.log("val/r2_pred", self._r2.compute())


# --- planning -------------------------------------------------------------------------------------
class CEMPlanner:
    """LeWM's planner: CEM over standardised action blocks in latent space (see module doc).

    Each ``plan`` call returns (N, R * frame_skip, A) raw env actions, R = min(cem_receding,
    cem_horizon), clipped to the action box.
    """

    name = "lewm"

    def __init__(self, module: LeWMModule, plan_cfg: PlanConfig, seed: int = 0,
                 device: str | torch.device | None = None):
        if device is None:
            device = next(module.parameters()).device
        self.device = torch.device(device)
        self.module = module.to(self.device).eval()
        self.cfg = plan_cfg
        self.frame_skip, self.history = module.mcfg.frame_skip, 1
        self.source = "probe" if module.reads_state else "pixels"
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed))

    @torch.no_grad()
    def plan(self, ctx) -> np.ndarray:
        mod, p = self.module, self.cfg
        cur, goal = observations(ctx, self.source)
        n = len(cur)
        obs = np.concatenate([cur, goal])  # (2N, ...): one encoder call
        z = mod.encode_emb(torch.from_numpy(np.ascontiguousarray(obs)).to(self.device))
        z0, zg = z[:n], z[n:]  # (N, D) current, goal
        S, T, d = p.cem_samples, p.cem_horizon, z.shape[-1]

        def cost(cand: torch.Tensor) -> torch.Tensor:  # (N, S, T, blk) -> (N, S)
            start = z0[:, None, None].expand(n, S, 1, d).reshape(n * S, 1, d)
            roll = mod.rollout(start, cand.reshape(n * S, T, -1))  # (N*S, T, D)
            last = roll[:, -1].reshape(n, S, d)
            return ((last - zg[:, None]) ** 2).mean(-1)

        mean = cem(cost, n, T, mod.block, S, p.cem_iters, p.cem_topk, self.generator)
        R = max(1, min(p.cem_receding, T))
        acts = mod.unstandardise_blocks(mean[:, :R])  # (N, R, fs, A)
        acts = acts.reshape(n, R * mod.mcfg.frame_skip, -1).float().cpu().numpy()
        return np.clip(acts, ctx.action_low, ctx.action_high).astype(np.float32)


def cem_planner(module: LeWMModule, plan_cfg: PlanConfig, *, seed: int = 0,
                device: str | torch.device | None = None) -> CEMPlanner:
    """The CEM planner of a trained LeWM module (``seed`` seeds the candidate noise)."""
    return CEMPlanner(module, plan_cfg, seed=seed, device=device)


__all__ = ["sigreg", "LeWMModule", "CEMPlanner", "cem_planner", "Predictor", "AdaLNBlock"]

"""RWM: an encoder and an inverse dynamics model trained on constructed latent paths.

Paper section 3.3. For a segment o_t .. o_u (u - t = L model steps) with history frames before it:

    z_i  = f(o_i)                                   encoded points
    z~_i = (1 - a_i) z_t + a_i z_u,  a_i = (i-t)/L  constructed points, z~_t = z_t, z~_u = z_u
    L_int     = 1/L sum_{i=t}^{u-1} |IDM(hist~_i, z~_{i+1}) - a_i|^2
    L_enc     = 1/L sum_{i=t}^{u-1} |IDM(hist_i,  z_{i+1})  - a_i|^2
    L_consist = 1/(L-1) sum_{i=t+1}^{u-1} |z~_i - z_i|^2
    L_all     = L_int + lambda_enc L_enc + lambda_consist L_consist

The IDM history (k = 3): the IDM that decodes step i sees (z_{i-k+1}, ..., z_i, z_{i+1}). Along a
constructed path the history of point t + j is the preceding path points z~_{t+j-1}, ...; where
the history reaches before the segment start it uses the real encoded frames before o_t (clamped
to the episode's first frame). Planning builds its history the same way: real encodings of the
frames already seen, then the path.

Squared errors are means over elements (MSE) rather than the paper's sums: a constant rescale by
1/dim of each term, folded into the lambdas. No forward dynamics model, no SIGReg.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


class IDM(nn.Module):
    """3-layer MLP: (k history latents, next latent) -> one action block (frame_skip * A)."""

    def __init__(self, latent_dim: int, history: int, action_block: int, hidden: int = 256):
        super().__init__()
        self.history = history
        self.net = nn.Sequential(
            nn.Linear((history + 1) * latent_dim, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, action_block),
        )

    def forward(self, hist: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
        """hist (..., k, D), nxt (..., D) -> (..., action_block)."""
        return self.net(torch.cat([hist.flatten(-2), nxt], -1).float())


def construct(z_t: torch.Tensor, z_u: torch.Tensor, steps: int) -> torch.Tensor:
    """The straight path: (B, D), (B, D) -> (B, steps + 1, D) with alpha_i = i / steps."""
    a = torch.arange(steps + 1, device=z_t.device, dtype=z_t.dtype) / steps  # (steps+1,)
    return (1 - a)[None, :, None] * z_t[:, None] + a[None, :, None] * z_u[:, None]


def idm_windows(seq: torch.Tensor, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    """From a sequence (B, k-1 + L + 1, D) of history then path points, the IDM inputs of the L
    steps: hist (B, L, k, D) and next (B, L, D)."""
    L = seq.shape[1] - history
    hist = seq[:, :-1].unfold(1, history, 1).permute(0, 1, 3, 2)  # (B, L, k, D)
    nxt = seq[:, history:]  # (B, L, D)
    assert hist.shape[1] == L
    return hist, nxt


@dataclass
class RWMLosses:
    int: torch.Tensor
    enc: torch.Tensor
    consist: torch.Tensor
    total: torch.Tensor
    pred_int: torch.Tensor  # (B, L, A) actions decoded along the constructed path
    pred_enc: torch.Tensor  # (B, L, A) actions decoded on encoded pairs


def construct_to(seg: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Paths of per-sample length: seg (B, L+1, D) encodings, lengths (B,) in 1..L ->
    (B, L+1, D) with point i = (1 - i/l) z_t + (i/l) z_{t+l} for i <= l and z_{t+l} beyond."""
    L = seg.shape[1] - 1
    z_u = seg[torch.arange(len(seg), device=seg.device), lengths]  # (B, D)
    i = torch.arange(L + 1, device=seg.device, dtype=seg.dtype)
    a = (i[None, :] / lengths[:, None].to(seg.dtype)).clamp(max=1.0)  # (B, L+1)
    return (1 - a)[..., None] * seg[:, :1] + a[..., None] * z_u[:, None]


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the elements of the steps where ``mask`` (B, L) is set."""
    err = ((pred.float() - target.float()) ** 2).mean(-1)  # (B, L)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)


def rwm_losses(z: torch.Tensor, actions: torch.Tensor, idm: IDM, *, history: int,
               use_int: bool = True, use_enc: bool = True, use_consist: bool = True,
               lambda_enc: float = 1.0, lambda_consist: float = 1.0,
               consist_stopgrad: str = "none",
               lengths: torch.Tensor | None = None) -> RWMLosses:
    """z (B, k-1 + L + 1, D): history frames then the segment's encodings; actions (B, L, A).

    ``lengths`` (B,), optional: each sample's path ends at its encoding ``t + lengths[b]``
    (1..L) instead of ``t + L``; L_int and L_consist then count that path's steps only (the
    planner's shrinking horizon asks for paths of every length up to L)."""
    k = history
    L = z.shape[1] - k
    seg = z[:, k - 1:]  # (B, L+1, D) encoded points z_t .. z_u
    if lengths is None:
        path = construct(seg[:, 0], seg[:, -1], L)  # (B, L+1, D) constructed points
        mask = None
    else:
        path = construct_to(seg, lengths)
        mask = (torch.arange(L, device=z.device)[None, :] < lengths[:, None]).float()  # (B, L)
    zero = z.new_zeros(())
    h_e, n_e = idm_windows(z, k)
    pred_enc = idm(h_e, n_e)  # (B, L, A)
    l_enc = F.mse_loss(pred_enc, actions) if use_enc else zero
    h_c, n_c = idm_windows(torch.cat([z[:, : k - 1], path], 1), k)
    pred_int = idm(h_c, n_c)
    if not use_int:
        l_int = zero
    else:
        l_int = F.mse_loss(pred_int, actions) if mask is None else \
            _masked_mse(pred_int, actions, mask)
    if use_consist and L >= 2:
        zc, ze = path[:, 1:-1], seg[:, 1:-1]
        if consist_stopgrad == "encoded":
            ze = ze.detach()
        elif consist_stopgrad == "constructed":
            zc = zc.detach()
        if mask is None:
            l_con = F.mse_loss(zc.float(), ze.float())
        else:  # interior points 1..l-1 of each path
            l_con = _masked_mse(zc, ze, mask[:, 1:])
    else:
        l_con = zero
    total = (l_int if use_int else zero) + lambda_enc * l_enc * use_enc \
        + lambda_consist * l_con * use_consist
    return RWMLosses(l_int, l_enc, l_con, total, pred_int, pred_enc)

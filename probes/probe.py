"""The MLP probes and their R^2.

A probe is one hidden layer of ``ProbeConfig.hidden`` units (SiLU), trained with AdamW at
``ProbeConfig.lr`` for ``ProbeConfig.epochs`` epochs (the paper: one) of shuffled minibatches of
``ProbeConfig.batch_size`` (the last, partial batch included) on MSE of standardised targets.
Inputs and targets are standardised with statistics fitted on the training samples only (a
dimension constant on the training set is centred, not scaled).

R^2 per target dimension is ``1 - SSE / SST`` with the evaluated samples' own mean; a dimension
that is constant on them (SST ~ 0) has no R^2 (NaN, ``null`` in JSON). ``r2`` is the uniform
average over the dimensions that have one (scikit-learn's default), ``r2_pooled`` is
``1 - sum SSE / sum SST`` in training-standardised units, which weights each dimension by its
variance and so is not dominated by a nearly constant one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from probes.config import ProbeConfig


def _stats(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a64 = a.astype(np.float64)
    mean = a64.mean(0)
    std = a64.std(0)
    std = np.where(std > 1e-8 * np.maximum(1.0, np.abs(mean)), std, 1.0)
    return mean.astype(np.float32), std.astype(np.float32)


@dataclass
class Probe:
    """A trained probe with its input and target standardisation."""

    net: nn.Module
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    steps: int
    """Optimiser steps taken."""

    @torch.no_grad()
    def predict(self, x: np.ndarray, batch: int = 8192) -> np.ndarray:
        """(n, in) -> (n, out) in the targets' own units."""
        self.net.eval()
        xs = (np.asarray(x, np.float32) - self.x_mean) / self.x_std
        out = [self.net(torch.from_numpy(xs[i: i + batch])).numpy() for i in
               range(0, len(xs), batch)]
        y = np.concatenate(out) if out else np.zeros((0, len(self.y_mean)), np.float32)
        return y * self.y_std + self.y_mean


def mlp(d_in: int, d_out: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, d_out))


def fit_probe(x: np.ndarray, y: np.ndarray, cfg: ProbeConfig, seed: int = 0) -> Probe:
    """Train a probe ``x (n, in) -> y (n, out)``; deterministic given ``seed``."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    if len(x) != len(y) or len(x) == 0:
        raise ValueError(f"probe needs matching non-empty inputs, got {x.shape} and {y.shape}")
    xm, xs = _stats(x)
    ym, ys = _stats(y)
    xt = torch.from_numpy((x - xm) / xs)
    yt = torch.from_numpy((y - ym) / ys)
    gen = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))  # the initial weights
    net = mlp(x.shape[1], y.shape[1], cfg.hidden)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr)
    n, bs = len(x), max(1, min(cfg.batch_size, len(x)))
    steps = 0
    net.train()
    for _ in range(max(1, cfg.epochs)):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, bs):
            b = perm[i: i + bs]
            loss = nn.functional.mse_loss(net(xt[b]), yt[b])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            steps += 1
    return Probe(net.eval(), xm, xs, ym, ys, steps)


@dataclass(frozen=True)
class R2:
    r2: float
    """Uniform average of the per-dimension R^2 (over the dimensions that have one)."""
    pooled: float
    """1 - sum SSE / sum SST in training-standardised units."""
    per_dim: list[float]
    """R^2 of each target dimension (NaN where the evaluated targets are constant)."""
    n: int


def r2_score(y_true: np.ndarray, y_pred: np.ndarray, y_std: np.ndarray | None = None) -> R2:
    """R^2 of predictions; ``y_std`` (the training standardisation) scales ``pooled``."""
    t = np.asarray(y_true, np.float64)
    p = np.asarray(y_pred, np.float64)
    n = len(t)
    if n < 2:
        return R2(float("nan"), float("nan"), [float("nan")] * t.shape[1], n)
    sse = ((t - p) ** 2).sum(0)
    sst = ((t - t.mean(0)) ** 2).sum(0)
    scale = np.maximum(np.abs(t).max(0), 1.0)
    ok = sst > 1e-10 * n * scale**2
    per = np.where(ok, 1 - sse / np.where(ok, sst, 1.0), np.nan)
    w = 1.0 / np.asarray(y_std, np.float64) ** 2 if y_std is not None else np.ones(t.shape[1])
    pooled = 1 - (w * sse).sum() / max((w * sst).sum(), 1e-12) if ok.any() else float("nan")
    r2 = float(np.nanmean(per)) if ok.any() else float("nan")
    return R2(r2, float(pooled), [float(v) for v in per], n)


def evaluate_probe(probe: Probe, x: np.ndarray, y: np.ndarray) -> R2:
    return r2_score(y, probe.predict(x), probe.y_std)

"""The cross-entropy method over action sequences, decoupled from any model.

The cost is a plain function of a batch of candidate sequences, so the solver is tested against a
dummy cost (tests/test_baselines.py) and the LeWM planner plugs its latent rollout in
(``models.lewm.cem_planner``).

The update follows stable-worldmodel's ``CEMSolver`` (the solver LeWM evaluates with), as facts,
not code: per problem of the batch a Gaussian N(mean, std^2) over (horizon, dim), initialised to
mean 0 / std 1 (the space is the standardised action space); each iteration draws ``samples``
candidates, the first of which is replaced by the current mean (so the best-known sequence is
always re-evaluated), keeps the ``topk`` lowest-cost candidates, and refits mean and std to them.
The result is the final mean.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

CostFn = Callable[[torch.Tensor], torch.Tensor]
"""(n_batch, samples, horizon, dim) candidates -> (n_batch, samples) costs (lower is better)."""


@torch.no_grad()
def cem(cost_fn: CostFn, n_batch: int, horizon: int, dim: int, samples: int, iters: int,
        topk: int, generator: torch.Generator | None = None, *,
        init_mean: torch.Tensor | None = None, init_std: float | torch.Tensor = 1.0,
        device: str | torch.device | None = None,
        dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Minimise ``cost_fn`` over sequences (horizon, dim) for ``n_batch`` independent problems.

    All candidates of all problems go to ``cost_fn`` at once: one call per iteration.

    Args:
        cost_fn: (n_batch, samples, horizon, dim) -> (n_batch, samples).
        n_batch: independent problems solved together (e.g. the episodes of an evaluation batch).
        horizon, dim: shape of one candidate sequence.
        samples: candidates per problem and iteration.
        iters: CEM iterations.
        topk: elites kept per iteration (clamped to ``samples``).
        generator: torch generator for the candidate noise (reproducible plans); its device
            decides the device when ``device`` is None.
        init_mean: (n_batch, horizon, dim) initial mean (default 0).
        init_std: initial standard deviation, scalar or broadcastable to the mean (default 1).

    Returns:
        (n_batch, horizon, dim): the final mean of each problem's distribution.
    """
    if samples < 1 or iters < 1 or topk < 1:
        raise ValueError("cem needs samples, iters and topk >= 1")
    topk = min(topk, samples)
    if device is None:
        device = generator.device if generator is not None else "cpu"
    shape = (n_batch, horizon, dim)
    mean = (torch.zeros(shape, device=device, dtype=dtype) if init_mean is None
            else init_mean.to(device=device, dtype=dtype).clone())
    std = torch.as_tensor(init_std, device=device, dtype=dtype).expand(shape).clone()
    rows = torch.arange(n_batch, device=device)[:, None]  # (n_batch, 1) for gathering elites
    for _ in range(iters):
        noise = torch.randn((n_batch, samples, horizon, dim), generator=generator,
                            device=device, dtype=dtype)
        cand = mean[:, None] + std[:, None] * noise  # (n_batch, samples, horizon, dim)
        cand[:, 0] = mean  # the current mean is always a candidate
        cost = cost_fn(cand)  # (n_batch, samples)
        if cost.shape != (n_batch, samples):
            raise ValueError(f"cost_fn returned shape {tuple(cost.shape)}, expected "
                             f"{(n_batch, samples)}")
        idx = torch.topk(cost, topk, dim=1, largest=False).indices  # (n_batch, topk)
        elite = cand[rows, idx]  # (n_batch, topk, horizon, dim)
        mean = elite.mean(1)
        std = elite.std(1) if topk > 1 else torch.zeros_like(mean)
    return mean

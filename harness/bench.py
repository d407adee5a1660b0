"""Benchmarks: they print their figures (ratios against a baseline measured in the same run)."""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np
from rich.console import Console
from rich.table import Table

console = Console()


def _rollout_rate(args: tuple[str, int, int]) -> float:
    """Env steps/s of the data policy with rendering, in this process."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from envs import make_env, make_policy

    name, steps, resolution = args
    env = make_env(name, resolution=resolution)
    policy = make_policy(name)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    policy.reset(env, rng)
    env.step(policy(env, rng))  # warm-up (first render allocates)
    t0 = time.perf_counter()
    for i in range(steps):
        env.step(policy(env, rng))
        if (i + 1) % 200 == 0:
            env.reset(seed=i)
            policy.reset(env, rng)
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def bench_collect(envs=None, steps: int = 400, resolution: int = 64, workers: int = 2) -> list:
    from envs import ENVS

    names = envs or list(ENVS)
    rows = []
    ctx = get_context("spawn")
    for name in names:
        n = steps if name != "cube" else max(40, steps // 10)
        with ProcessPoolExecutor(1, mp_context=ctx) as pool:
            one = pool.submit(_rollout_rate, (name, n, resolution)).result()
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            t0 = time.perf_counter()
            rates = list(pool.map(_rollout_rate, [(name, n, resolution)] * workers))
            wall = time.perf_counter() - t0
        several = sum(rates)
        rows.append((name, one, several, several / one, wall))
    t = Table(title=f"collection throughput, env steps/s with rendering at {resolution} px")
    for c in ("env", "1 process", f"{workers} processes", "speed-up", "wall s"):
        t.add_column(c)
    for name, one, several, ratio, wall in rows:
        t.add_row(name, f"{one:.1f}", f"{several:.1f}", f"{ratio:.2f}x", f"{wall:.1f}")
    console.print(t)
    return rows

"""Benchmarks: they print their figures (ratios against a baseline measured in the same run)."""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from envs import ENVS, make_env, make_policy
from harness.config import from_dict, to_dict
from harness.logs import quiet_libraries
from harness.runs import runs_root
from harness.stages import collect, open_dataset
from models.methods import encoder_inputs, reads_frames

console = Console()


def _rollout_rate(args: tuple) -> float:
    """Env steps/s of the data policy, with or without rendering, in this process (episodes of
    200 steps, as the presets collect)."""

    name, steps, resolution, render = args
    env = make_env(name, resolution=resolution)
    env.draw = render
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


def bench_collect(envs=None, steps: int = 400, resolution: int = 64, workers: int = 2,
                  render: str = "both") -> list:
    """Collection throughput per env: the data policy's env steps/s in one process and in
    ``workers`` processes at once, rendered at ``resolution`` and render-free (physics and
    policy only, ``data.render=false``), as ``render`` says (both, on, off)."""
    names = envs or list(ENVS)
    modes = {"both": (False, True), "on": (True,), "off": (False,)}[render]
    rows = []
    ctx = get_context("spawn")
    for name in names:
        for draw in modes:
            n = steps if name != "cube" or not draw else max(40, steps // 10)
            if not draw:
                n = steps * (2 if name == "cube" else 10)  # physics alone is fast: longer runs
            with ProcessPoolExecutor(1, mp_context=ctx) as pool:
                one = pool.submit(_rollout_rate, (name, n, resolution, draw)).result()
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                t0 = time.perf_counter()
                rates = list(pool.map(_rollout_rate, [(name, n, resolution, draw)] * workers))
                wall = time.perf_counter() - t0
            several = sum(rates)
            rows.append((name, "rendered" if draw else "render-free", one, several,
                         several / one, wall))
    t = Table(title=f"collection throughput: the data policy's env steps/s (rendered at "
                    f"{resolution} px, or render-free)")
    for c in ("env", "frames", "1 process", f"{workers} processes", "speed-up", "wall s"):
        t.add_column(c)
    for name, kind, one, several, ratio, wall in rows:
        t.add_row(name, kind, f"{one:.1f}", f"{several:.1f}", f"{ratio:.2f}x", f"{wall:.1f}")
    console.print(t)
    return rows


def _anon_kb(pid: int) -> int:
    """Anonymous resident memory of a process (``RssAnon`` in /proc/PID/status), in kB; 0 when
    it is gone or unreadable. Memory-mapped dataset pages are file-backed, not counted here."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _children(pid: int) -> list[int]:
    out = []
    try:
        import os

        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return out


class AnonPeak:
    """Samples the peak anonymous RSS of this process and of each of its children (the
    DataLoader workers) every ``every`` seconds, in a thread, while in the ``with`` block."""

    def __init__(self, every: float = 0.1):
        import os
        import threading

        self.every, self.me = every, os.getpid()
        self.peak: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            for pid in [self.me, *_children(self.me)]:
                self.peak[pid] = max(self.peak.get(pid, 0), _anon_kb(pid))
            self._stop.wait(self.every)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    @property
    def main_mb(self) -> float:
        return self.peak.get(self.me, 0) / 1024

    @property
    def workers_mb(self) -> list[float]:
        return [v / 1024 for k, v in sorted(self.peak.items()) if k != self.me]


def _train_rate(args: tuple) -> dict:
    """Samples/s of ``steps`` training steps of ``method``, through Lightning or a plain torch
    loop, in a fresh process (so peak RSS is this loop's own)."""
    import resource

    import torch

    mode, method, cfg_dict, runs, steps, threads = args
    torch.set_num_threads(threads)
    quiet_libraries()
    cfg = from_dict(cfg_dict)
    ds = open_dataset(cfg, Path(runs), verify=False)
    from models.methods import load, module_class
    from models.methods import method as method_spec

    spec = method_spec(method)
    m, t, section = cfg.model, cfg.train, getattr(cfg, spec.section)
    torch.manual_seed(0)

    dm = load(spec.data)(ds, frame_skip=m.frame_skip, segment=section.segment,
                         history=m.history, batch_size=t.batch_size, val_frac=t.val_frac,
                         seed=0, num_workers=t.num_workers, frames=reads_frames(method, m))
    module = module_class(method).for_training(
        dict(model=to_dict(m), **{spec.section: to_dict(section)}, train=to_dict(t),
             resolution=ds.resolution, action_dim=ds.action_dim, total_steps=steps + 2,
             **encoder_inputs(method, m, cfg.env)), dm=dm)
    warm = 2
    sampler = AnonPeak().__enter__()
    if mode == "lightning":
        import lightning as L
        from lightning.pytorch.callbacks import Callback

        class Timer(Callback):
            def on_train_batch_start(self, trainer, *a):
                if trainer.global_step == warm:
                    self.t0 = time.perf_counter()

        timer = Timer()
        trainer = L.Trainer(max_steps=steps + warm, precision=t.precision,
                            gradient_clip_val=t.grad_clip, logger=False,
                            enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, limit_val_batches=0,
                            callbacks=[timer], accelerator="cpu")
        trainer.fit(module, train_dataloaders=dm.train_dataloader())
        dt = time.perf_counter() - timer.t0
    else:
        opt = module.configure_optimizers()["optimizer"]
        it = iter(dm.train_dataloader())
        dt = 0.0
        for i in range(steps + warm):
            t0 = time.perf_counter()  # data loading counted, as in Lightning's loop
            batch = next(it, None)
            if batch is None:  # a new epoch
                it = iter(dm.train_dataloader())
                batch = next(it)
            with torch.autocast("cpu", dtype=torch.bfloat16,
                                enabled=t.precision.startswith("bf16")):
                loss = _total(module.losses(batch))
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(module.parameters(), t.grad_clip)
            opt.step()
            if i >= warm:
                dt += time.perf_counter() - t0
    sampler.__exit__(None, None, None)
    gflop = gemm = 0.0
    if mode == "plain":  # is the step compute or overhead? its FLOPs against this core's GEMM
        gflop, gemm = _step_gflop(module, batch, t.precision), _gemm_gflops()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    workers = sampler.workers_mb
    return {"mode": mode, "samples_s": steps * t.batch_size / dt, "step_s": dt / steps,
            "peak_rss_mb": rss, "anon_main_mb": sampler.main_mb,
            "anon_worker_mb": max(workers) if workers else 0.0, "loader_workers": len(workers),
            "dataset_mb": sum(e["bytes"] for e in ds.manifest["shards"]) / 2**20,
            "gflop_step": gflop, "gemm_gflops": gemm}


def _step_gflop(module, batch, precision: str) -> float:
    """GFLOP of one training step's forward and backward pass (torch's FLOP counter: matrix
    products and convolutions, the bulk of a step; elementwise work is not counted)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision.startswith("bf16")):
            loss = _total(module.losses(batch))
        loss.backward()
    module.zero_grad()
    return fc.get_total_flops() / 1e9


def _gemm_gflops(n: int = 512, seconds: float = 0.3) -> float:
    """fp32 GFLOP/s of an n x n x n matrix product on this process's threads: what the
    step's FLOPs could run at."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        calls += 1
    return 2 * n**3 * calls / (time.perf_counter() - t0) / 1e9


def _total(losses):
    """The loss to minimise from a module's ``losses`` (a dataclass or a dict)."""
    return losses["total"] if isinstance(losses, dict) else losses.total


def bench_train(cfg, steps: int = 20, threads: int = 1, runs: Path | None = None,
                method: str = "rwm") -> list[dict]:
    """Training samples/s of ``method`` on the dataset of ``cfg`` (collected first if missing)
    through Lightning and through a plain torch loop of the same model, measured in the same
    run, and peak memory."""
    root = runs_root(runs)
    collect(cfg, root)
    env, preset = cfg.env, cfg.preset
    ctx = get_context("spawn")
    rows = []
    for mode in ("plain", "lightning"):
        with ProcessPoolExecutor(1, mp_context=ctx) as pool:
            rows.append(pool.submit(_train_rate, (mode, method, to_dict(cfg), str(root),
                                                  steps, threads)).result())
    base = rows[0]["samples_s"]

    obs = (f"{cfg.data.resolution} px" if reads_frames(method, cfg.model)
           else f"{cfg.model.encoder} encoder on the probe state")
    t = Table(title=f"{method} training throughput ({env}, {preset}: batch {cfg.train.batch_size}, "
                    f"{obs}, {cfg.train.precision}, {threads} thread(s), "
                    f"{cfg.train.num_workers} loader worker(s), dataset "
                    f"{rows[0]['dataset_mb']:.0f} MB)")
    for c in ("loop", "samples/s", "s/step", "vs plain", "peak RSS MB", "anon MB: main",
              "anon MB: per loader worker (max)"):
        t.add_column(c)
    for r in rows:
        t.add_row(r["mode"], f"{r['samples_s']:.1f}", f"{r['step_s']:.3f}",
                  f"{r['samples_s'] / base:.2f}x", f"{r['peak_rss_mb']:.0f}",
                  f"{r['anon_main_mb']:.0f}",
                  f"{r['anon_worker_mb']:.0f} ({r['loader_workers']})"
                  if r["loader_workers"] else "-")
    console.print(t)
    console.print("anon: anonymous resident memory (RssAnon), the peak sampled every 0.1 s; "
                  "the memory-mapped frames are file-backed pages, shared through the page "
                  "cache, and not in it")
    p = rows[0]
    if p["gflop_step"] > 0 and p["gemm_gflops"] > 0:
        floor = p["gflop_step"] / p["gemm_gflops"]
        console.print(f"compute: {p['gflop_step']:.2f} GFLOP per step (matrix products and "
                      f"convolutions, forward and backward), {p['gflop_step'] / p['step_s']:.1f} "
                      f"GFLOP/s achieved; this process's fp32 GEMM runs {p['gemm_gflops']:.1f} "
                      f"GFLOP/s, so the step's FLOPs alone take at least {floor:.3f} s "
                      f"({floor / p['step_s']:.0%} of the plain step)")
    return rows

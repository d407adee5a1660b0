"""Table 2's LIBERO-Goal evaluation: one (method, training seed) cell over every task, a row per
episode.

Table 2 runs through the same runner as every experiment (``harness.experiments``: its cells,
the scheduler's jobs, ``models.train``, one ``meta.json`` writer); this module holds only what is
truly LIBERO's: the protocol's init states and the closed loop over LIBERO's checker, for the
learned rows (``models.libero.LiberoPolicy``), the floors (uniform random actions, the zero
action) and the ceiling (the scripted expert that collected the demonstrations, without its
noise).

Protocol: for each task T0..T9, ``eval.episodes`` episodes per eval seed, each from one of
LIBERO's fixed init states that the demonstrations did not start from (``data.init_split`` ..
49), LIBERO's 10 settling no-op steps, then at most ``eval.max_steps`` env steps; success when
LIBERO's checker of the task's BDDL goal holds after any step. A learned policy replans every
``eval.h`` env steps. Each task's rows are written as it finishes (``task<T>.parquet``), so an
interrupted evaluation resumes at the next task.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from envs.libero import TASKS, LiberoGoal
from envs.libero_scripted import LiberoScripted
from harness.config import LiberoConfig, stable_hash
from harness.progress import Bar
from harness.rows import finish_rows, read_part, write_part
from harness.runs import eval_key, provenance
from models.checkpoints import load_module
from models.devices import device_label, run_device
from models.libero import LiberoPolicy
from models.methods import LIBERO_METHODS


def init_states(cfg: LiberoConfig, task: int, eval_seed: int) -> np.ndarray:
    """The init-state numbers of one (task, eval seed): drawn from those the demonstrations did
    not use (``data.init_split`` .. 49)."""
    pool = np.arange(cfg.data.init_split, 50)
    rng = np.random.default_rng(np.random.SeedSequence([eval_seed, task]))
    return rng.choice(pool, size=cfg.eval.episodes, replace=len(pool) < cfg.eval.episodes)


class _Actor:
    """The actions of one row: a learned policy's next ``h`` env steps, or one action of a
    reference row (random, noop, scripted)."""

    def __init__(self, method: str, policy: LiberoPolicy | None):
        self.method, self.policy = method, policy
        self.script = LiberoScripted(noise=0.0) if method == "scripted" else None

    def reset(self, env: LiberoGoal, rng: np.random.Generator) -> None:
        if self.policy is not None:
            self.policy.reset()
        if self.script is not None:
            self.script.reset(env, rng)

    def __call__(self, env: LiberoGoal, task: int, rng: np.random.Generator) -> np.ndarray:
        if self.policy is not None:  # the state variant reads the state, not a frame
            obs = env.render() if self.policy.m.reads_frames else env.probe_state()
            return self.policy(obs, env.proprio(), task)
        if self.method == "random":
            return rng.uniform(-1.0, 1.0, (1, 7)).astype(np.float32)
        if self.method == "noop":
            return env.noop_action()[None]
        return np.asarray(self.script(env, rng), np.float32)[None]


def run_task(cfg: LiberoConfig, actor: _Actor, task: int, progress=None) -> list[dict]:
    """Every episode of one task over every eval seed."""
    env = LiberoGoal(resolution=cfg.data.resolution, task=task)
    rows = []
    try:
        for es in cfg.eval.eval_seeds:
            for i, init in enumerate(init_states(cfg, task, es)):
                t0 = time.perf_counter()
                rng = np.random.default_rng(np.random.SeedSequence([es, task, i]))
                env.reset(options={"init": int(init), "wait": cfg.eval.wait_steps})
                actor.reset(env, rng)
                t, first = 0, -1
                while t < cfg.eval.max_steps and first < 0:
                    for a in actor(env, task, rng)[: cfg.eval.max_steps - t]:
                        t += 1
                        if env.advance(a):
                            first = t
                            break
                rows.append({"task": task, "task_name": TASKS[task], "eval_seed": es,
                             "episode": i, "init": int(init), "success": first > 0,
                             "steps_to_success": first,
                             "wall_s": round(time.perf_counter() - t0, 2)})
                if progress:
                    progress()
    finally:
        env.close()
    return rows


def evaluate(cfg: LiberoConfig, method: str, seed: int, out: Path, run: Path | None) -> None:
    """Evaluate one cell into ``out`` (its eval folder, locked by the caller): ``run`` is the
    finished model of a learned row (None for a reference row). Writes ``episodes.parquet`` and
    ``status.json``; tasks an interrupted run finished are kept."""
    if method in LIBERO_METHODS:
        device = run_device(run)
        policy = LiberoPolicy(load_module(run, device), cfg.eval.h, device)
    else:
        device, policy = "cpu", None
    actor = _Actor(method, policy)
    prov = provenance(stable_hash(eval_key(cfg, method, seed)), device_label(device))
    ev = cfg.eval
    parts = []
    per_task = ev.episodes * len(ev.eval_seeds)
    with Bar(f"eval libero_goal {method} s{seed}", per_task * len(ev.tasks)) as bar:
        for k, task in enumerate(ev.tasks):
            part = out / f"task{task}.parquet"
            done = read_part(part)
            if done is not None:
                parts.append(done)
                continue
            ticks = iter(range(k * per_task + 1, (k + 1) * per_task + 1))
            df = pd.DataFrame(run_task(cfg, actor, task, lambda it=ticks, t=task: bar.update(
                next(it), info=f"T{t}")))
            df.insert(0, "env", cfg.env)
            df.insert(1, "method", method)
            df.insert(2, "train_seed", seed)
            df["hard"] = True
            df["preset"] = cfg.preset
            df["max_steps"] = ev.max_steps
            df["h"] = ev.h
            for key, v in prov.items():
                df[key] = v
            write_part(df, part)
            parts.append(df)
    full = pd.concat(parts, ignore_index=True).sort_values(["task", "eval_seed", "episode"])
    finish_rows(out, "eval", full, [out / f"task{t}.parquet" for t in ev.tasks],
                episodes=len(full), sr=float(full.success.mean()))


# --- offline: what limits a trained policy ---------------------------------------------------------
def action_errors(run: Path, rows: int = 4096, batch: int = 256) -> dict:
    """The offline action errors of one trained Table 2 model (``models/<cell>/``) on its own
    validation segments (the seeded split its training held out; at most ``rows``), in
    standardised action units: ``policy`` for every method, and for RWM the IDM given the true
    next latent (``idm_true``) and the share of the latent displacement its delta predictor
    leaves unexplained (``unexplained``). Lower ``policy`` is a better action; RWM's ``policy``
    above ``idm_true`` is what its delta predictor costs it."""
    import torch

    from envs.dataset import TrajectoryDataset
    from envs.files import read_json
    from models.train import data_module

    run = Path(run)
    info = read_json(run / "config.json")
    module = load_module(run, "cpu")
    mc, tc = module.cfg, module.tcfg
    ds = TrajectoryDataset(info["dataset"], verify=False)
    dm = data_module(info["method"], ds, model=mc, section=mc, train=tc, seed=info["seed"],
                     batch_size=batch, num_workers=0)
    vs = dm.val_set
    idx = np.arange(min(len(vs), rows))
    parts: dict[str, list] = {}
    for i in range(0, len(idx), batch):
        for k, v in module.action_errors(vs.batch(idx[i:i + batch])).items():
            parts.setdefault(k, []).append(v)
    sums = {k: float(torch.cat(v).double().sum()) for k, v in parts.items()}
    out = {"method": info["method"], "seed": info["seed"], "steps": tc.max_steps,
           "delta_history": mc.delta_history, "segments": len(idx),
           "policy": sums["policy"] / len(idx)}
    if "idm_true" in sums:
        out["idm_true"] = sums["idm_true"] / len(idx)
        out["unexplained"] = sums["delta_err2"] / max(sums["disp2"], 1e-12)
    return out

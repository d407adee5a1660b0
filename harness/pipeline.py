"""The stages as plain functions of a frozen config: each returns its artifact's folder, skipping
work that is already complete. The CLI, the experiments and the sweeps all call these."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.config import METHODS, REFERENCE_METHODS, Config, ConfigError, stable_hash, to_dict
from harness.progress import Bar
from harness.runs import dataset_dir


def ensure_dataset(cfg: Config, runs: Path, *, quiet: bool = False) -> Path:
    """Collect the dataset of ``cfg`` unless a complete one exists; return its folder."""
    from envs.collect import collect
    from envs.dataset import MANIFEST

    out = dataset_dir(cfg, runs)
    if (out / MANIFEST).exists():
        return out
    d = cfg.data
    n_shards = -(-d.episodes // d.episodes_per_shard)
    with Bar(f"collect {cfg.env}", n_shards) as bar:
        collect(
            cfg.env, out, episodes=d.episodes, episode_steps=d.episode_steps,
            resolution=d.resolution, seed=d.seed, workers=d.workers,
            episodes_per_shard=d.episodes_per_shard, policy=d.policy or None,
            policy_scale=d.policy_scale, render_every=d.render_every,
            env_kwargs={"supersample": d.supersample} if d.supersample > 1 else {},
            config={"env": cfg.env, "data": to_dict(d)},
            progress=lambda done, total: bar.update(done, total, info="shards"),
        )
    return out


def load_dataset(cfg: Config, runs: Path, verify: bool = True):
    """Collect if needed, then open the memory-mapped dataset."""
    from envs import ENVS
    from envs.dataset import TrajectoryDataset

    return TrajectoryDataset(ensure_dataset(cfg, runs), env_id=ENVS[cfg.env], verify=verify)


def ensure_model(cfg: Config, method: str, seed: int, runs: Path) -> Path:
    """Train ``method`` (seed ``seed``) unless a finished run exists; return the run folder.
    GC-IDM first needs the LeWM model of the same seed (it trains on its frozen embeddings)."""
    from harness.runs import model_dir
    from models.train import train

    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    out = model_dir(cfg, method, seed, runs)
    if (out / "model.ckpt").exists():
        return out
    ds = load_dataset(cfg, runs)
    extra, build = {}, None
    if method == "gcidm":
        from models.gcidm import build_gcidm

        lewm = ensure_model(cfg, "lewm", seed, runs)
        extra = {"lewm_run": str(lewm)}

        def build(kwargs, dm):
            return build_gcidm(kwargs, dm, lewm)
    elif method == "oracle":
        from envs import env_spec
        from models.oracle import build_oracle

        def build(kwargs, dm):
            return build_oracle(kwargs, dm, env_spec(cfg.env))
    return train(cfg, method, seed, ds, out, extra=extra, build=build)


def make_planner(cfg: Config, method: str, seed: int, runs: Path, eval_seed: int = 0):
    """The planner of a method: trained models are loaded (and trained if missing)."""
    from models.planners import NoopPlanner, RandomPlanner

    fs = cfg.model.frame_skip
    if method == "random":
        return RandomPlanner(seed=eval_seed, frame_skip=fs)
    if method == "noop":
        return NoopPlanner(frame_skip=fs)
    from models.train import load_module

    module = load_module(ensure_model(cfg, method, seed, runs))
    if method == "rwm":
        from models.planners import rwm_planner

        return rwm_planner(module, h=cfg.plan.h, horizon=cfg.plan.horizon)
    if method == "lewm":
        from models.lewm import cem_planner

        return cem_planner(module, cfg.plan, seed=eval_seed)
    if method == "gcidm":
        from models.gcidm import gcidm_planner

        return gcidm_planner(module, cfg.plan)
    if method == "oracle":
        from models.oracle import oracle_planner

        return oracle_planner(module, h=cfg.plan.h, horizon=cfg.plan.horizon)
    raise ConfigError(f"unknown method {method!r}")


def evaluate(cfg: Config, method: str, seed: int, runs: Path, *, quiet: bool = False) -> Path:
    """Evaluate one (env, method, training seed) cell over all eval seeds; return the folder
    holding ``episodes.parquet``. Each eval seed is written as it finishes (resumable)."""
    import pandas as pd

    from harness.evaluate import run_episodes, sample_starts, write_strip
    from harness.runs import eval_dir, eval_key, provenance, read_json, write_json

    if method not in METHODS + REFERENCE_METHODS:
        choices = ", ".join(METHODS + REFERENCE_METHODS)
        raise ConfigError(f"unknown method {method!r}; choose from {choices}")
    out = eval_dir(cfg, method, seed, runs)
    if read_json(out / "status.json", {}).get("state") == "done":
        return out
    out.mkdir(parents=True, exist_ok=True)
    ev = cfg.eval
    ds = load_dataset(cfg, runs, verify=False)
    episodes = None
    if ev.start_split == "heldout":
        _, episodes = ds.episode_split(cfg.train.heldout_frac, seed=0)  # as the DataModule
    h = stable_hash(eval_key(cfg, method, seed))
    write_json(out / "config.json", {"method": method, "seed": seed, "config": to_dict(cfg),
                                     "eval_hash": h})
    prov = provenance(h)
    parts = []
    for es in ev.eval_seeds:
        part = out / f"seed{es}.parquet"
        if part.exists():
            parts.append(pd.read_parquet(part))
            continue
        planner = make_planner(cfg, method, seed, runs, eval_seed=es)
        starts = sample_starts(ds, ev, es, episodes)
        goals = starts + ev.goal_offset
        label = f"eval {cfg.env} {method} s{seed} e{es}"
        with Bar(label, len(starts)) as bar:
            res = run_episodes(cfg.env, planner, ds.state[starts], ds.state[goals],
                               resolution=ds.resolution, env_kwargs=ds.env_kwargs, budget=ev.budget,
                               goal_offset=ev.goal_offset, num_envs=ev.num_envs,
                               keep_frames=ev.strips if es == ev.eval_seeds[0] else 0,
                               progress=lambda d: bar.update(d))
        if es == ev.eval_seeds[0]:
            kept = [r for r in res if r.frames is not None]
            write_strip(out / "strip.png", [r.frames for r in kept], [r.success for r in kept])
        df = pd.DataFrame({
            "env": cfg.env, "method": method, "train_seed": seed, "eval_seed": es,
            "episode": np.arange(len(res)), "start_row": starts,
            "success": [r.success for r in res], "steps_to_success": [r.steps_to_success for r in res],
            "final_distance": [r.final_distance for r in res], "hard": [r.hard for r in res],
            "wall_s": [r.wall_s for r in res], "preset": cfg.preset, "h": cfg.plan.h,
            "goal_offset": ev.goal_offset, "budget": ev.budget, "start_split": ev.start_split,
            **prov,
        })
        tmp = part.with_name(part.name + ".tmp")
        df.to_parquet(tmp, index=False)
        tmp.replace(part)
        parts.append(df)
    full = pd.concat(parts, ignore_index=True)
    tmp = out / "episodes.parquet.tmp"
    full.to_parquet(tmp, index=False)
    tmp.replace(out / "episodes.parquet")
    write_json(out / "status.json", {"state": "done", "episodes": len(full),
                                     "sr": float(full.success.mean())})
    return out

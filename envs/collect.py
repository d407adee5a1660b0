"""Parallel, resumable, deterministic data collection.

Episode ``e`` is seeded from ``(seed, e)`` alone, so the data are identical whatever the number of
workers. Shards are written into ``<dataset>.partial/`` one by one (each atomically); the folder is
renamed to its final name only after the manifest is written, so an interrupted collection never
leaves a dataset that looks complete, and rerunning it reuses the shards already written.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from envs import ENVS, check_policy, env_kwargs, env_spec, make_env, make_policy, policy_kwargs
from envs import env_name as normalise
from envs.config import DataConfig
from envs.dataset import (
    MANIFEST,
    SCHEMA_VERSION,
    SHARD_KEYS,
    TrajectoryDataset,
    content_hash,
    episode_table,
    sha256_file,
    write_shard,
)
from envs.files import atomic_write_text, read_json, remove_temporaries
from envs.procs import stop_pool, task, worker_init
from envs.provenance import dataset_provenance


def _episode_rng(seed: int, episode: int) -> tuple[int, np.random.Generator]:
    ss = np.random.SeedSequence([seed, episode])
    env_seed = int(ss.generate_state(1)[0])
    return env_seed, np.random.default_rng(ss.spawn(1)[0])


def collect_episode(env, policy, seed: int, episode: int, steps: int,
                    render_every: int = 1, render: bool = True) -> dict[str, np.ndarray]:
    """Roll out one episode of ``steps`` env steps; returns its ``steps + 1`` rows.

    Only rows whose step is a multiple of ``render_every`` get an image (the others hold a zero
    frame that nothing reads); the simulation is the same whatever ``render_every``. Without
    ``render`` no image is drawn at all (not even the goal's) and the rows have no ``pixels``."""
    env.draw = render
    env_seed, rng = _episode_rng(seed, episode)
    obs, info = env.reset(seed=env_seed)
    policy.reset(env, rng)
    blank = np.zeros_like(obs["pixels"])
    cols: dict[str, list] = {k: [] for k in ("pixels", "action", "proprio", "state",
                                             "probe_state")}
    for t in range(steps + 1):
        action = policy(env, rng) if t < steps else env.noop_action()
        action = np.clip(np.asarray(action, np.float32), env.action_space.low,
                         env.action_space.high)
        if render:
            cols["pixels"].append(obs["pixels"] if t == 0 else
                                  env.render() if t % render_every == 0 else blank)
        cols["proprio"].append(env.proprio().astype(np.float32))
        cols["state"].append(env.get_state().copy())
        cols["probe_state"].append(env.probe_state().copy())
        cols["action"].append(action)
        if t < steps:
            env.advance(action)
    out = {k: np.stack(v) for k, v in cols.items() if v}
    out["episode"] = np.full(steps + 1, episode, np.int32)
    out["step"] = np.arange(steps + 1, dtype=np.int32)
    return out


def _collect_shard(args: tuple) -> dict:
    """Worker: collect the episodes of one shard and write it. Runs in a fresh process."""
    (env_name, resolution, seed, steps, episodes, path, policy_name, pkw, render_every, ekw,
     render) = args

    with task():
        env = make_env(env_name, resolution=resolution, **ekw)
        policy = make_policy(env_name, policy_name, **pkw)
        parts = [collect_episode(env, policy, seed, e, steps, render_every, render)
                 for e in episodes]
        env.close()
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        entry = write_shard(episode_table(rows), Path(path))
        atomic_write_text(Path(path).with_suffix(".json"), json.dumps(entry))
    return entry


def _written(path: Path) -> dict | None:
    """The manifest entry of a shard an earlier, interrupted run wrote completely, else None."""
    entry = read_json(path.with_suffix(".json"))
    if not (isinstance(entry, dict) and all(k in entry for k in SHARD_KEYS)
            and path.exists() and path.stat().st_size == entry["bytes"]):
        return None
    return entry if sha256_file(path) == entry["sha256"] else None


def collect(env_name: str, data: DataConfig, out: str | Path, *,
            progress: Callable[[int, int], None] | None = None) -> Path:
    """Collect the dataset of ``data`` into ``out`` (a folder that must not exist yet, or be
    complete); ``progress(shards_done, shards)`` is called as shards finish."""
    env_name = normalise(env_name)
    check_policy(env_name, data.policy)
    out = Path(out)
    if (out / MANIFEST).exists():
        return out
    partial = out.with_name(out.name + ".partial")
    partial.mkdir(parents=True, exist_ok=True)
    remove_temporaries(partial)  # left by a killed run (the caller holds the dataset's lock)
    episodes, episode_steps, seed = data.episodes, data.episode_steps, data.seed
    resolution, episodes_per_shard, workers = data.resolution, data.episodes_per_shard, data.workers
    pkw = policy_kwargs(env_name, data)
    ekw = env_kwargs(env_name, data)
    groups = [list(range(i, min(i + episodes_per_shard, episodes)))
              for i in range(0, episodes, episodes_per_shard)]
    jobs, entries = [], {}
    for k, eps in enumerate(groups):
        path = partial / f"shard-{k:05d}.arrow"
        entry = _written(path)  # by an earlier, interrupted run
        if entry is not None:
            entries[k] = entry
            continue
        jobs.append((k, (env_name, resolution, seed, episode_steps, eps, str(path), data.policy,
                         pkw, data.render_every, ekw, data.render)))
    done = len(entries)
    if progress:
        progress(done, len(groups))
    t0 = time.perf_counter()
    if workers <= 1 or len(jobs) <= 1:
        for k, args in jobs:
            entries[k] = _collect_shard(args)
            done += 1
            if progress:
                progress(done, len(groups))
    else:
        ctx = get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx,
                                 initializer=worker_init) as pool:
            try:
                futs = {pool.submit(_collect_shard, args): k for k, args in jobs}
                for fut in as_completed(futs):
                    entries[futs[fut]] = fut.result()
                    done += 1
                    if progress:
                        progress(done, len(groups))
            except BaseException:  # interrupted, or a shard failed: stop the others now
                stop_pool(pool)
                raise
    wall = time.perf_counter() - t0
    shards = [entries[k] for k in range(len(groups))]
    spec = env_spec(env_name)
    rows = sum(s["rows"] for s in shards)
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "env": env_name,
        "env_id": ENVS[env_name],
        "resolution": resolution,
        "render_every": int(data.render_every),
        "frames": bool(data.render),
        "env_kwargs": ekw,
        "policy": make_policy(env_name, data.policy, **pkw).name,
        "policy_kwargs": pkw,
        "seed": seed,
        "episodes": episodes,
        "episode_steps": episode_steps,
        "rows": rows,
        "env_steps": episodes * episode_steps,
        "action_dim": spec.action_dim,
        "probe_state_names": list(spec.probe_state_names),
        "bytes": sum(s["bytes"] for s in shards),
        "collect_wall_s": round(wall, 2),
        "content_hash": content_hash(shards),
        "config": {"env": env_name, "data": data.model_dump(mode="json")},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "shards": shards,
    }
    atomic_write_text(partial / MANIFEST, json.dumps(manifest, indent=2))
    # what the data are made of (policy, action statistics, object motion, solved starts)

    ds = TrajectoryDataset(partial, verify=False)
    manifest["provenance"] = {"policy": manifest["policy"], **dataset_provenance(
        env_name, ds.state, ds.probe_state, ds.action, ds.episode)}
    del ds
    atomic_write_text(partial / MANIFEST, json.dumps(manifest, indent=2))
    for side in partial.glob("shard-*.json"):
        side.unlink()
    if out.exists():  # an empty or stale folder without manifest
        shutil.rmtree(out)
    os.replace(partial, out)
    return out

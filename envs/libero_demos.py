"""The LIBERO-Goal demonstration dataset: the scripted policy run on every task from LIBERO's
init states, the successful episodes kept in the harness's Arrow format, with each episode's task
(``episode_task``) and the per-task success counts (``demo_success``) in the manifest."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
from pydantic import Field

from envs.config import Section
from envs.files import atomic_write_text, read_json
from envs.libero import N_TASKS, TASKS, LiberoGoal
from envs.libero_scripted import LiberoScripted


class LiberoDataConfig(Section):
    """How the LIBERO-Goal demonstrations are collected (the scripted policy, with noise)."""

    tasks: tuple[int, ...] = Field(tuple(range(N_TASKS)), min_length=1)
    """Tasks to collect (0..9)."""
    attempts_per_task: int = Field(12, ge=1)
    """Scripted episodes per task; the successful ones are kept."""
    demos_per_task: int = Field(10, ge=1)
    """Stop a task after this many successful demonstrations."""
    give_up_after: int = Field(3, ge=1)
    """Stop a task after this many attempts without any success (a task the script does not
    solve)."""
    max_steps: int = Field(300, ge=10)
    """Env steps per attempt at most (after LIBERO's settling wait)."""
    after_success: int = Field(10, ge=0)
    """Steps recorded after the task's checker first succeeds (the policy holds still)."""
    resolution: int = Field(64, ge=16)
    """Agent-view image side in pixels."""
    render_every: int = Field(5, ge=1)
    """Render an image every this many env steps (the model's frame skip must be a multiple)."""
    render: bool = True
    """False: no image is drawn or stored (the state variant, ``model.encoder=mlp``); the
    manifest says ``"frames": false``."""
    noise: float = Field(0.1, ge=0)
    """AR(1) noise std on the scripted translation actions (action units)."""
    init_split: int = Field(25, ge=1, le=50)
    """Demonstrations start from LIBERO's init states 0..init_split-1; evaluation uses the
    others."""
    seed: int = Field(0, ge=0)
    """Collection seed (noise and init states)."""
    workers: int = Field(2, ge=1)
    """Parallel collection processes (one LIBERO worker each; not part of the dataset key)."""


def _collect_task(args) -> dict:
    """Worker: the attempts of one task, written as one shard; returns the shard entry and the
    per-task facts."""
    from envs.dataset import episode_table, write_shard

    task, cfg_d, path = args
    cfg = LiberoDataConfig(**cfg_d)
    env = LiberoGoal(resolution=cfg.resolution, task=task)
    pol = LiberoScripted(noise=cfg.noise)
    parts, lengths, t0 = [], [], time.perf_counter()
    attempts = 0
    while attempts < cfg.attempts_per_task and len(parts) < cfg.demos_per_task:
        if not parts and attempts >= cfg.give_up_after:
            break  # the script does not solve this task
        a = attempts
        attempts += 1
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, task, a]))
        ep = demo_episode(env, pol, rng, init=int(rng.integers(cfg.init_split)),
                          max_steps=cfg.max_steps, after=cfg.after_success,
                          render_every=cfg.render_every if cfg.render else 0)
        if ep is not None:
            ep["episode"][:] = task * 1000 + a
            parts.append(ep)
            lengths.append(len(ep["step"]) - 1)
        atomic_write_text(_progress_path(path), json.dumps(
            {"attempts": attempts, "succeeded": len(parts)}))
    env.close()
    facts = {"task": task, "name": TASKS[task], "attempts": attempts,
             "succeeded": len(parts), "lengths": lengths,
             "wall_s": round(time.perf_counter() - t0, 1)}
    entry = None
    if parts:
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        entry = write_shard(episode_table(rows), Path(path))
    done = {"facts": facts, "entry": entry}

    atomic_write_text(Path(path).with_suffix(".json"), json.dumps(done))  # resumable per task
    return done


def _progress_path(path) -> Path:
    """The running count of one task's attempts and demonstrations (read for the progress)."""
    return Path(path).with_suffix(".progress.json")


def _progress(partial: Path, cfg: LiberoDataConfig, results: dict[int, dict]) -> tuple[int, str]:
    """(demonstrations so far, counting a finished task as complete; a line of counts)."""
    done, attempts = 0, 0
    for t in cfg.tasks:
        if t in results:
            done += cfg.demos_per_task
            attempts += results[t]["facts"]["attempts"]
            continue
        c = read_json(_progress_path(partial / f"shard-{t:05d}.arrow"))
        if isinstance(c, dict):
            done += min(int(c.get("succeeded", 0)), cfg.demos_per_task)
            attempts += int(c.get("attempts", 0))
    return done, f"{len(results)}/{len(cfg.tasks)} tasks, {attempts} attempts"


def _task_done(path: Path) -> dict | None:
    """The result of a task an earlier, interrupted collection finished (its shard intact)."""
    from envs.dataset import sha256_file

    done = read_json(path.with_suffix(".json"))
    if not isinstance(done, dict) or "facts" not in done:
        return None
    e = done.get("entry")
    if e is None:
        return done
    ok = path.exists() and path.stat().st_size == e["bytes"] and sha256_file(path) == e["sha256"]
    return done if ok else None


def demo_episode(env: LiberoGoal, policy: LiberoScripted, rng, *, init: int, max_steps: int,
                 after: int, render_every: int) -> dict | None:
    """One scripted episode from init state ``init``; its rows if the checker succeeded
    (``render_every=0``: without images)."""
    obs, _ = env.reset(options={"init": init})
    policy.reset(env, rng)
    cols: dict[str, list] = {k: [] for k in ("pixels", "action", "proprio", "state",
                                             "probe_state")}
    if not render_every:
        del cols["pixels"]
    blank = np.zeros_like(obs["pixels"])
    first = None
    t = 0
    while True:
        stop = t >= max_steps or (first is not None and t >= first + after)
        action = env.noop_action() if stop else np.asarray(policy(env, rng), np.float32)
        if render_every:
            cols["pixels"].append(obs["pixels"] if t == 0 else
                                  env.render() if t % render_every == 0 else blank)
        cols["proprio"].append(env.proprio())
        cols["state"].append(env.get_state().copy())
        cols["probe_state"].append(env.probe_state())
        cols["action"].append(action)
        if stop:
            break
        if env.advance(action) and first is None:
            first = t + 1
        t += 1
    if first is None:
        return None
    out = {k: np.stack(v) for k, v in cols.items()}
    out["step"] = np.arange(len(out["action"]), dtype=np.int32)
    out["episode"] = np.zeros(len(out["action"]), np.int32)
    return out


def collect_demos(cfg: LiberoDataConfig, out: str | Path, *, progress=None) -> Path:
    """Collect the scripted demonstrations of ``cfg`` into the dataset folder ``out`` (the
    harness's Arrow format; a task with no successful demonstration has no shard)."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from multiprocessing import get_context

    from envs.dataset import MANIFEST, SCHEMA_VERSION, TrajectoryDataset, content_hash

    out = Path(out)
    if (out / MANIFEST).exists():
        return out
    partial = out.with_name(out.name + ".partial")
    partial.mkdir(parents=True, exist_ok=True)
    results: dict[int, dict] = {}
    jobs = []
    for t in cfg.tasks:  # tasks an interrupted run finished are kept
        path = partial / f"shard-{t:05d}.arrow"
        done = _task_done(path)
        if done is not None:
            results[t] = done
        else:
            jobs.append((t, cfg.model_dump(), str(path)))
    want = cfg.demos_per_task * len(cfg.tasks)

    def report() -> None:
        if progress:
            done, line = _progress(partial, cfg, results)
            progress(done, want, line)

    report()
    t0 = time.perf_counter()
    if cfg.workers <= 1 or not jobs:  # in this process (the bar moves per task only)
        for j in jobs:
            results[j[0]] = _collect_task(j)
            report()
    else:
        with ProcessPoolExecutor(min(cfg.workers, len(jobs)),
                                 mp_context=get_context("spawn")) as pool:
            try:
                futs = {pool.submit(_collect_task, j): j[0] for j in jobs}
                pending = set(futs)
                while pending:  # the counts every few seconds, as the workers write them
                    finished, pending = wait(pending, timeout=5, return_when=FIRST_COMPLETED)
                    for f in finished:
                        results[futs[f]] = f.result()
                    report()
            except BaseException:
                stop_workers(pool)
                raise
    wall = time.perf_counter() - t0
    shards = [results[t]["entry"] for t in cfg.tasks if results[t]["entry"] is not None]
    facts = [results[t]["facts"] for t in cfg.tasks]
    if not shards:
        raise RuntimeError("no scripted demonstration succeeded on any task")
    episode_task = [[t * 1000 + i, t] for t in cfg.tasks for i in range(cfg.attempts_per_task)]
    manifest = {
        "schema_version": SCHEMA_VERSION, "env": "libero_goal", "env_id": "rwm/LiberoGoal-v0",
        "resolution": cfg.resolution, "render_every": cfg.render_every, "env_kwargs": {},
        "frames": cfg.render,
        "policy": LiberoScripted.name, "policy_kwargs": {"noise": cfg.noise},
        "seed": cfg.seed, "episodes": sum(f["succeeded"] for f in facts),
        "episode_steps": max((max(f["lengths"]) for f in facts if f["lengths"]), default=0),
        "rows": sum(s["rows"] for s in shards),
        "env_steps": sum(sum(f["lengths"]) for f in facts), "action_dim": 7,
        "probe_state_names": list(LiberoGoal.spec_info.probe_state_names),
        "bytes": sum(s["bytes"] for s in shards), "collect_wall_s": round(wall, 2),
        "content_hash": content_hash(shards),
        "config": {"env": "libero_goal", "data": cfg.model_dump(mode="json")},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"), "shards": shards,
        "episode_task": episode_task, "demo_success": facts,
        "provenance": {"policy": LiberoScripted.name, "demo_success": {
            TASKS[f["task"]]: f"{f['succeeded']}/{f['attempts']}" for f in facts}},
    }
    atomic_write_text(partial / MANIFEST, json.dumps(manifest, indent=2))
    TrajectoryDataset(partial)  # readable, checksums right
    for side in partial.glob("shard-*.json"):
        side.unlink()
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return out


def stop_workers(pool) -> None:
    """Stop a ProcessPoolExecutor now: cancel what has not started, end its workers (by pid;
    their LIBERO workers see their pipe close and exit)."""
    import signal

    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            try:
                os.kill(p.pid, signal.SIGTERM)
            except OSError:
                pass
    for p in procs:
        p.join(10)


def episode_tasks(ds) -> np.ndarray:
    """The task id of every row of a LIBERO-Goal dataset (from its manifest)."""
    table = dict((int(e), int(t)) for e, t in ds.manifest.get("episode_task", []))
    return np.array([table[int(e)] for e in ds.episode], np.int64)


def expert_episode(env: LiberoGoal, task: int, init: int, *, noise: float, seed: int = 0,
                   max_steps: int = 600) -> tuple[bool, int]:
    """The scripted expert once on ``task`` from init state ``init`` (the demonstrations' loop,
    :func:`demo_episode`, without images): (success, env steps until LIBERO's checker first
    succeeded, or ``max_steps``)."""
    env.task = env._check_task(task)
    rng = np.random.default_rng(np.random.SeedSequence([seed, task, init, int(noise > 0)]))
    ep = demo_episode(env, LiberoScripted(noise=noise), rng, init=init, max_steps=max_steps,
                      after=0, render_every=max_steps + 1)
    return ep is not None, (len(ep["step"]) - 1 if ep is not None else max_steps)

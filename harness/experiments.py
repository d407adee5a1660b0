"""Experiments as a set of stage jobs (collect, train, eval) with dependencies, run by a small
process-pool scheduler: completed artifacts are skipped, interrupted ones resume, and two
1-thread processes share a 2-core machine (faster than one 2-thread process).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import pandas as pd

from harness.config import (
    METHODS,
    REFERENCE_METHODS,
    Config,
    apply_overrides,
    from_dict,
    make_config,
    to_dict,
)
from harness.progress import Bar, console
from harness.runs import dataset_dir, eval_dir, model_dir, read_json, write_json


@dataclass(frozen=True)
class Job:
    kind: str  # collect | train | eval
    env: str
    method: str = ""
    seed: int = 0
    tag: str = ""  # distinguishes configs of one env (e.g. a loss set or an h value)
    deps: tuple = field(default=(), compare=False)

    @property
    def key(self) -> tuple:
        return (self.kind, self.env, self.method, self.seed, self.tag)

    def label(self) -> str:
        parts = [self.kind, self.env, self.method, f"s{self.seed}" if self.kind != "collect"
                 else "", self.tag]
        return " ".join(p for p in parts if p)


def _job_done(job: Job, cfg: Config, runs: Path) -> bool:
    if job.kind == "collect":
        return (dataset_dir(cfg, runs) / "manifest.json").exists()
    if job.kind == "train":
        return (model_dir(cfg, job.method, job.seed, runs) / "model.ckpt").exists()
    return read_json(eval_dir(cfg, job.method, job.seed, runs) / "status.json", {}).get(
        "state") == "done"


def _run_job(kind: str, cfg_dict: dict, method: str, seed: int, runs: str) -> float:
    """Worker entry point (a fresh spawned process, one torch thread)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from harness.logs import quiet_libraries
    from harness.pipeline import ensure_dataset, ensure_model, evaluate

    quiet_libraries()
    cfg, root = from_dict(cfg_dict), Path(runs)
    t0 = time.perf_counter()
    if kind == "collect":
        ensure_dataset(cfg, root)
    elif kind == "train":
        ensure_model(cfg, method, seed, root)
    else:
        evaluate(cfg, method, seed, root)
    return time.perf_counter() - t0


def run_jobs(jobs: list[Job], cfgs: dict[tuple, Config], runs: Path, workers: int,
             title: str) -> dict[tuple, str]:
    """Run jobs respecting deps with at most ``workers`` processes; return failures by key."""
    todo = [j for j in jobs if not _job_done(j, cfgs[(j.env, j.tag)], runs)]
    done_keys = {j.key for j in jobs} - {j.key for j in todo}
    failures: dict[tuple, str] = {}
    if not todo:
        return failures
    ctx = get_context("spawn")
    running: dict = {}
    with Bar(title, len(todo)) as bar, ProcessPoolExecutor(max(1, workers), mp_context=ctx) as pool:
        finished = 0
        while todo or running:
            ready = [j for j in todo if all(d in done_keys for d in j.deps)]
            blocked = [j for j in todo if any(d in failures for d in j.deps)]
            for j in blocked:
                failures[j.key] = "dependency failed"
                todo.remove(j)
                finished += 1
            for j in ready:
                if len(running) >= max(1, workers):
                    break
                cfg = cfgs[(j.env, j.tag)]
                fut = pool.submit(_run_job, j.kind, to_dict(cfg), j.method, j.seed, str(runs))
                running[fut] = j
                todo.remove(j)
            if not running:
                if todo:  # nothing runnable: a dependency that is not part of the job list
                    for j in todo:
                        failures[j.key] = "unmet dependency"
                    todo.clear()
                break
            bar.update(finished, info=", ".join(j.label() for j in running.values()))
            complete, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in complete:
                j = running.pop(fut)
                finished += 1
                try:
                    fut.result()
                    done_keys.add(j.key)
                except KeyboardInterrupt:
                    raise
                except Exception as e:  # recorded per cell; the table marks it
                    failures[j.key] = f"{type(e).__name__}: {e}"
                    console.print(f"[red]failed[/red] {j.label()}: {e}")
            bar.update(finished, info=", ".join(j.label() for j in running.values()))
    return failures


def cell_jobs(env: str, methods: list[str], seeds: list[int], tag: str = "",
              ref_seed: int | None = None) -> list[Job]:
    """collect + train + eval jobs for one env config; reference rows evaluated once."""
    col = Job("collect", env, tag=tag)
    jobs = [col]
    for m in methods:
        for s in (seeds if m in METHODS else [seeds[0] if ref_seed is None else ref_seed]):
            if m in METHODS:
                deps = [col.key]
                if m == "gcidm":
                    lewm = Job("train", env, "lewm", s, tag, deps=(col.key,))
                    if lewm not in jobs:
                        jobs.append(lewm)
                    deps.append(lewm.key)
                tr = Job("train", env, m, s, tag, deps=tuple(deps))
                if tr not in jobs:
                    jobs.append(tr)
                jobs.append(Job("eval", env, m, s, tag, deps=(tr.key,)))
            else:
                jobs.append(Job("eval", env, m, s, tag, deps=(col.key,)))
    return jobs


def collect_episodes(jobs: list[Job], cfgs: dict, runs: Path) -> pd.DataFrame:
    frames = []
    for j in jobs:
        if j.kind != "eval":
            continue
        p = eval_dir(cfgs[(j.env, j.tag)], j.method, j.seed, runs) / "episodes.parquet"
        if p.exists():
            df = pd.read_parquet(p)
            df["tag"] = j.tag
            frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def write_results(name: str, df: pd.DataFrame, runs: Path, meta: dict) -> Path:
    out = runs / "results" / name
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "episodes.parquet.tmp"
    df.to_parquet(tmp, index=False)
    tmp.replace(out / "episodes.parquet")
    write_json(out / "meta.json", meta)
    return out


def protocol_line(cfg: Config, seeds) -> str:
    ev = cfg.eval
    return (f"protocol: preset={cfg.preset} goal_offset={ev.goal_offset} budget={ev.budget} "
            f"episodes/eval-seed={ev.episodes} eval_seeds={list(ev.eval_seeds)} "
            f"train_seeds={list(seeds)} start_split={ev.start_split} h={cfg.plan.h} "
            f"horizon={'shrinking' if cfg.plan.horizon == 0 else cfg.plan.horizon} "
            f"success=any step")


def run_table1(preset: str, envs: list[str], methods: list[str], runs: Path,
               overrides: list[str] | None = None, workers: int = 2) -> tuple[pd.DataFrame, Path]:
    """Table 1: every needed stage for every (env, method, training seed) cell."""
    cfgs = {(e, ""): apply_overrides(make_config(preset, e), overrides or []) for e in envs}
    seeds = list(cfgs[(envs[0], "")].eval.train_seeds)
    jobs: list[Job] = []
    for e in envs:
        jobs += cell_jobs(e, methods + list(REFERENCE_METHODS), seeds)
    t0 = time.perf_counter()
    failures = run_jobs(jobs, cfgs, runs, workers, f"table1 ({preset})")
    df = collect_episodes(jobs, cfgs, runs)
    meta = {"experiment": "table1", "preset": preset, "envs": envs, "methods": methods,
            "protocol": protocol_line(cfgs[(envs[0], "")], seeds),
            "eval": to_dict(cfgs[(envs[0], "")].eval), "plan": to_dict(cfgs[(envs[0], "")].plan),
            "failures": {" ".join(map(str, k)): v for k, v in failures.items()},
            "wall_s": round(time.perf_counter() - t0, 1)}
    out = write_results(f"table1-{preset}", df, runs, meta)
    return df, out


def print_sr_tables(df: pd.DataFrame, keys=("env", "method"), row="method", col="env") -> None:
    from rich.table import Table

    from reports.aggregate import sr_table, wide

    for label, hard in (("all goals", False), ("hard goals", True)):
        w = wide(sr_table(df, keys=keys, hard_only=hard), row=row, col=col)
        t = Table(title=f"SR % ({label}), mean ± std across training seeds")
        t.add_column(row)
        for c in w.columns:
            t.add_column(str(c), justify="right")
        for r, vals in w.iterrows():
            t.add_row(str(r), *vals.tolist())
        console.print(t)


def run_experiment(name: str, *, preset: str, envs: list[str] | None, methods: list[str],
                   runs: Path, overrides: list[str], workers: int) -> Path:
    """Dispatch ``harness run NAME``; prints its table and the results path. ``envs=None`` means
    each experiment's own default (Table 3: PushT; the others: all four envs)."""
    if name == "table1":
        from envs import ENVS

        envs = envs or list(ENVS)
        df, out = run_table1(preset, envs, methods, runs, overrides, workers)
        meta = read_json(out / "meta.json", {})
        console.print(meta.get("protocol", ""), highlight=False)
        if len(df):
            print_sr_tables(df)
        for k, v in meta.get("failures", {}).items():
            console.print(f"[red]failed cell[/red] {k}: {v}")
        console.print(f"results: {out / 'episodes.parquet'} ({meta.get('wall_s')} s)",
                      highlight=False)
        return out
    if name in ("table3", "closeloop"):
        from sweeps.experiments import run_closeloop, run_table3

        fn = run_table3 if name == "table3" else run_closeloop
        return fn(preset=preset, envs=envs, runs=runs, overrides=overrides, workers=workers)
    if name == "probes":
        from envs import ENVS
        from probes.run import run_probes

        return run_probes(preset=preset, envs=envs or list(ENVS), runs=runs, overrides=overrides)
    raise ValueError(name)

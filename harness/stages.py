"""The stages as plain functions of a frozen config, each producing one artifact and doing one
thing: ``collect`` a dataset, ``train`` a model on a dataset, ``evaluate`` a trained model (or a
reference row) on a dataset, ``probe`` a trained encoder on a dataset.

A stage never builds its inputs: it raises :class:`MissingInput` when one is missing (the
scheduler, ``harness.scheduler``, runs the stages of a cell in order). A complete artifact is
returned at once; otherwise the stage takes the artifact's lock, checks again (another process
may have finished it meanwhile), removes the temporary files a killed run left in it and builds
it. Every stage reads its dataset verified against its checksums (hashed once per dataset, see
``envs.dataset``). Evaluation and probes run on the device the model trained on, when this
machine has it; provenance records the device that ran the stage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs import ENVS, TASK_ENVS
from envs.files import (
    read_json,
    remove_temporaries,
    write_json,
)
from harness.config import EXTERNAL, AnyConfig, Config, LiberoConfig, stable_hash
from harness.progress import Bar
from harness.rows import ROWS, finish_rows, read_part, write_part
from harness.runs import (
    artifact_lock,
    dataset_dir,
    eval_dir,
    eval_key,
    features_path,
    model_dir,
    module_package,
    plugin_of,
    probe_dir,
    probe_key,
    provenance,
)
from models.methods import LIBERO_METHODS, METHODS, load
from models.methods import method as spec_of

STAGES = ("collect", "train", "eval", "probe")


class MissingInput(RuntimeError):
    """A stage's input artifact does not exist yet."""


def is_done(kind: str, folder: Path) -> bool:
    """Is the artifact of a ``kind`` stage at ``folder`` complete? (A folder whose status says
    done but whose model or rows file is gone is not: the stage builds it again.)"""
    folder = Path(folder)
    if kind == "collect":
        return (folder / "manifest.json").exists()
    status = read_json(folder / "status.json", {})
    done = isinstance(status, dict) and status.get("state") == "done"
    if kind == "train":
        return done and (folder / "model.ckpt").exists()
    return done and (folder / ROWS.get(kind, "status.json")).exists()


def env_id(env: str) -> str:
    """The gymnasium id of a goal-image env or of LIBERO-Goal."""
    return ENVS.get(env) or TASK_ENVS[env]


def open_dataset(cfg: AnyConfig, runs: Path, verify: bool = True):
    """The collected dataset of ``cfg`` (memory-mapped); MissingInput if it is not collected."""
    from envs.dataset import TrajectoryDataset

    path = dataset_dir(cfg, runs)
    if not is_done("collect", path):
        raise MissingInput(f"no dataset for {cfg.env} at {path}; collect it first "
                           f"(harness collect --env {cfg.env})")
    return TrajectoryDataset(path, env_id=env_id(cfg.env), verify=verify)


def finished_model(cfg: AnyConfig, method: str, seed: int, runs: Path) -> Path:
    """The run folder of a trained model; MissingInput if it has not finished training."""
    path = model_dir(cfg, method, seed, runs)
    if not is_done("train", path):
        raise MissingInput(f"no trained {method} model (seed {seed}) for {cfg.env} at {path}; "
                           f"train it first (harness train --env {cfg.env} --method {method})")
    return path


# --- the stages --------------------------------------------------------------------------------
def collect(cfg: AnyConfig, runs: Path) -> Path:
    """Collect the dataset of ``cfg`` unless a complete one exists; return its folder
    (LIBERO-Goal: the scripted demonstrations, a shard per task)."""
    from envs.collect import collect as collect_dataset
    from envs.libero_demos import collect_demos

    out = dataset_dir(cfg, runs)
    if is_done("collect", out):
        return out
    with artifact_lock(out):
        if not is_done("collect", out):
            d = cfg.data
            if isinstance(cfg, LiberoConfig):
                with Bar("collect libero_goal (scripted demonstrations)",
                         d.demos_per_task * len(d.tasks)) as bar:
                    collect_demos(d, out, progress=lambda done, total, info: bar.update(
                        done, total, info=info))
                return out
            with Bar(f"collect {cfg.env}", -(-d.episodes // d.episodes_per_shard)) as bar:
                collect_dataset(cfg.env, d, out, progress=lambda done, total: bar.update(
                    done, total, info="shards"))
    return out


def train(cfg: AnyConfig, method: str, seed: int, runs: Path) -> Path:
    """Train ``method`` (seed ``seed``) on the dataset of ``cfg`` unless a finished run exists;
    return the run folder. A method that trains on another model (GC-IDM on LeWM) needs that
    model finished."""
    from models.train import train as train_model

    spec = spec_of(method)
    out = model_dir(cfg, method, seed, runs)
    if is_done("train", out):
        return out
    trains_on = finished_model(cfg, spec.trains_on, seed, runs) if spec.trains_on else None
    with artifact_lock(out):
        if is_done("train", out):
            return out
        ds = open_dataset(cfg, runs)
        train_model(method, ds, out, model=cfg.model, section=getattr(cfg, spec.section),
                    train=cfg.train, seed=seed, trains_on=trains_on)
    return out


def evaluate(cfg: AnyConfig, method: str, seed: int, runs: Path) -> Path:
    """Evaluate one (env, method, training seed) cell over all eval seeds; return the folder
    holding ``episodes.parquet``. Each eval seed is written as it finishes (resumable)."""
    import pandas as pd

    from harness.evaluate import close_envs
    from models.checkpoints import load_module
    from models.devices import device_label, run_device
    from models.planners import reference_planner

    out = eval_dir(cfg, method, seed, runs)
    if is_done("eval", out):
        return out
    if isinstance(cfg, LiberoConfig):
        return _evaluate_libero(cfg, method, seed, runs, out)
    ds = open_dataset(cfg, runs)
    if method in METHODS:
        run = finished_model(cfg, method, seed, runs)
        device = run_device(run)
        module = load_module(run, device)

        def planner_for(eval_seed: int):
            return load(METHODS[method].planner)(module, cfg.plan, seed=eval_seed,
                                                 device=device)
    elif method == EXTERNAL:  # an outside policy (harness eval --policy)
        device = "cpu"
        factory = load(cfg.eval.policy)

        def planner_for(eval_seed: int):
            return factory(cfg.env, seed=eval_seed, frame_skip=cfg.model.frame_skip)
    else:
        device = "cpu"

        def planner_for(eval_seed: int):
            return reference_planner(method, frame_skip=cfg.model.frame_skip, seed=eval_seed)
    with artifact_lock(out):
        if is_done("eval", out):
            return out
        remove_temporaries(out)
        ev = cfg.eval
        episodes = None
        if ev.start_split == "heldout":  # the episodes the DataModule kept out of training
            _, episodes = ds.episode_split(cfg.train.heldout_frac, seed=0)
        h = stable_hash(eval_key(cfg, method, seed))
        write_json(out / "config.json", {"method": method, "seed": seed,
                                         "config": cfg.model_dump(mode="json"), "eval_hash": h})
        prov = provenance(h, device_label(device), plugin_of(method, cfg.env))
        envs: list = []  # built once, at the first eval seed that runs
        try:
            parts = _eval_seeds(cfg, method, seed, out, ds, planner_for, episodes, prov, envs)
        finally:
            close_envs(envs)
        full = pd.concat(parts, ignore_index=True)
        finish_rows(out, "eval", full, [out / f"seed{es}.parquet" for es in ev.eval_seeds],
                    episodes=len(full), sr=float(full.success.mean()))
    return out


def _eval_seeds(cfg: Config, method: str, seed: int, out: Path, ds, planner_for, episodes,
                prov: dict, envs: list) -> list:
    """The episodes of every eval seed of one cell, each seed's written as it finishes (a
    seed already written is read back); ``envs`` is filled at the first seed that runs and
    reused by the others."""
    import pandas as pd

    from harness.evaluate import (
        failure_frames,
        make_envs,
        run_episodes,
        sample_starts,
        typical_failures,
        write_strip,
    )

    ev = cfg.eval
    parts = []
    for es in ev.eval_seeds:
        part = out / f"seed{es}.parquet"
        done = read_part(part)  # damaged or unverifiable: evaluated again
        if done is not None:
            parts.append(done)
            continue
        if not envs:
            envs += make_envs(cfg.env, min(ev.num_envs, ev.episodes),
                              resolution=ds.resolution, env_kwargs=ds.env_kwargs)
        planner = planner_for(es)
        starts = sample_starts(ds, ev, es, episodes)
        goals = starts + ev.goal_offset
        first = es == ev.eval_seeds[0]
        with Bar(f"eval {cfg.env} {method} s{seed} e{es}", len(starts)) as bar:
            res = run_episodes(cfg.env, planner, ds.state[starts], ds.state[goals],
                               resolution=ds.resolution, env_kwargs=ds.env_kwargs,
                               budget=ev.budget,
                               goal_offset=ev.goal_offset, num_envs=ev.num_envs,
                               keep_frames=ev.strips if first else 0,
                               progress=lambda d: bar.update(d), envs=envs)
        if first:
            kept = [r for r in res if r.frames is not None]
            write_strip(out / "strip.png", [r.frames for r in kept],
                        [r.success for r in kept])
            # typical failures: start, end and goal of failed episodes at evenly spaced
            # quantiles of their final distance
            picks = typical_failures(res, ev.strips)
            if picks:
                write_strip(out / "failures.png", failure_frames(
                    cfg.env, res, picks, ds.state[starts], ds.state[goals],
                    resolution=ds.resolution, env_kwargs=ds.env_kwargs),
                    [False] * len(picks))
        df = pd.DataFrame({
            "env": cfg.env, "method": method, "train_seed": seed, "eval_seed": es,
            "episode": np.arange(len(res)), "start_row": starts,
            "success": [r.success for r in res],
            "steps_to_success": [r.steps_to_success for r in res],
            "final_distance": [r.final_distance for r in res], "hard": [r.hard for r in res],
            "wall_s": [r.wall_s for r in res], "plan_s": [r.plan_s for r in res],
            "preset": cfg.preset, "h": cfg.plan.h,
            "goal_offset": ev.goal_offset, "budget": ev.budget,
            "start_split": ev.start_split,
            # why an episode fails: each part of the success rule at the end and the start
            **{f"err_{k}": [r.parts[k] for r in res] for k in (res[0].parts or {})},
            **{f"err0_{k}": [r.parts0[k] for r in res] for k in (res[0].parts0 or {})},
            **prov,
            **({"external_policy": ev.policy, "plugin": module_package(ev.policy)}
               if method == EXTERNAL else {}),
        })
        write_part(df, part)
        parts.append(df)
    return parts


def _evaluate_libero(cfg: LiberoConfig, method: str, seed: int, runs: Path, out: Path) -> Path:
    """A Table 2 cell: every task's episodes under LIBERO's checker (``harness.libero``)."""
    from harness import libero  # torch and the LIBERO client, only where Table 2 runs

    open_dataset(cfg, runs)  # its demonstrations exist (the init split depends on them)
    run = finished_model(cfg, method, seed, runs) if method in LIBERO_METHODS else None
    with artifact_lock(out):
        if is_done("eval", out):
            return out
        out.mkdir(parents=True, exist_ok=True)
        remove_temporaries(out)
        libero.evaluate(cfg, method, seed, out, run)
    return out


def probe(cfg: Config, method: str, seed: int, runs: Path) -> Path:
    """Probe the frozen encoder of a trained model on its dataset; return the folder holding
    ``probes.parquet`` and ``decode.png``."""
    from models.devices import device_label, run_device
    from probes.run import probe as probe_model

    out = probe_dir(cfg, method, seed, runs)
    if is_done("probe", out):
        return out
    ds = open_dataset(cfg, runs)
    run = finished_model(cfg, method, seed, runs)
    device = run_device(run)
    with artifact_lock(out):
        if is_done("probe", out):
            return out
        remove_temporaries(out)
        with Bar(f"encode {cfg.env} {method} s{seed}", len(ds)) as bar:
            df = probe_model(cfg.probe, run, ds, out, seed=seed,
                             features=features_path(cfg, method, seed, runs), device=device,
                             progress=lambda done, total: bar.update(done, total, "frames"))
        for i, (col, val) in enumerate((("env", cfg.env), ("method", method),
                                        ("train_seed", seed))):
            df.insert(i, col, val)
        df["preset"] = cfg.preset
        h = stable_hash(probe_key(cfg, method, seed))
        for k, v in provenance(h, device_label(device), plugin_of(method, cfg.env)).items():
            df[k] = v
        finish_rows(out, "probe", df, rows=len(df))
    return out


def run_stage(kind: str, cfg: AnyConfig, method: str, seed: int, runs: Path) -> Path:
    """Run one stage by name (the scheduler's entry point)."""
    if kind == "collect":
        return collect(cfg, runs)
    if kind == "train":
        return train(cfg, method, seed, runs)
    if kind == "eval":
        return evaluate(cfg, method, seed, runs)
    if kind == "probe":
        return probe(cfg, method, seed, runs)
    raise ValueError(f"unknown stage {kind!r}; choose from {', '.join(STAGES)}")

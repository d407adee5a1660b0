"""Table 2: LIBERO-Goal, per-task success rate of RWM (delta predictor) and behaviour cloning.

LIBERO-Goal does not fit the goal-image protocol of ``harness.experiments`` (no goal image, no
start rows with a goal 25 steps later, a success test per task), so it has its own small runner
over the same kinds of artifacts::

    <runs>/datasets/libero_goal-<hash>/                 scripted demonstrations (Arrow + manifest)
    <runs>/models/libero_goal-<method>-s<seed>-<hash>/   config.json, model.pt, summary.json
    <runs>/evals/libero_goal-<method>-s<seed>-<hash>/    episodes.parquet (one row per episode)
    <runs>/results/table2-<preset>[-<hash>]/             episodes.parquet + meta.json (the
                                                         results contract of harness.experiments)

Protocol: for each task T0..T9, ``eval.episodes`` episodes per eval seed, each from one of
LIBERO's fixed init states that the demonstrations did not start from (``data.init_split`` ..
49), LIBERO's 10 settling no-op steps, then at most ``eval.max_steps`` env steps; success when
LIBERO's checker of the task's BDDL goal holds after any step. The policy replans every
``eval.h`` env steps. Folders are content-addressed by exactly the fields each stage reads, so a
rerun skips what is complete; every stage takes the artifact's lock.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from envs.config import ConfigError, Section, parse
from envs.files import read_json, write_json, write_parquet
from envs.libero import N_TASKS, TASKS, LiberoGoal
from envs.libero_demos import LiberoDataConfig, collect_demos, stop_workers
from envs.libero_scripted import SCRIPT_VERSION
from envs.libero_venv import unavailable_reason
from harness.config import _raw, stable_hash, to_dict
from harness.progress import Bar
from harness.runs import TRAIN_RUNTIME, artifact_lock, provenance, suffixed
from models.config import TrainConfig
from models.libero import METHODS, LiberoModelConfig, LiberoPolicy, load
from models.libero import train as train_model
from reports.schema import results_meta

EXPERIMENT = "table2"
NOT_COMPARABLE = ("scripted demonstrations, reduced evaluation: not comparable to the "
                  "published numbers")
"""The label of every Table 2 produced here while the data are scripted (not LIBERO's human
demonstrations) and the evaluation is reduced."""


class LiberoEvalConfig(Section):
    """The LIBERO-Goal evaluation protocol (RC-aux's: LIBERO's checker, 50 episodes per task,
    at most 600 steps)."""

    episodes: int = Field(50, ge=1)
    """Episodes per task and eval seed."""
    max_steps: int = Field(600, ge=1)
    """Env steps per episode at most (after the settling wait)."""
    wait_steps: int = Field(10, ge=0)
    """No-op steps after the reset while the objects settle (LIBERO's evaluation: 10)."""
    h: int = Field(5, ge=1)
    """Closed-loop interval: env steps executed between two replans (a multiple of the model's
    frame skip keeps the latent history on the model-step grid)."""
    eval_seeds: tuple[int, ...] = Field((0,), min_length=1)
    """Eval seeds (each draws its episodes' init states)."""
    train_seeds: tuple[int, ...] = Field((0, 42, 3072), min_length=1)
    """Training seeds of the learned rows."""
    tasks: tuple[int, ...] = Field(tuple(range(N_TASKS)), min_length=1)
    """Tasks evaluated (T0..T9)."""
    workers: int = Field(2, ge=1)
    """Parallel evaluation processes (one LIBERO worker each)."""


class Table2Config(Section):
    """Everything Table 2 reads; ``--set section.field=value`` overrides any field."""

    preset: Literal["smoke", "quick", "paper"] = "quick"
    data: LiberoDataConfig = LiberoDataConfig()
    model: LiberoModelConfig = LiberoModelConfig()
    train: TrainConfig = TrainConfig()
    eval: LiberoEvalConfig = LiberoEvalConfig()


PRESETS = ("smoke", "quick", "paper")


def _preset(name: str) -> dict[str, dict[str, Any]]:
    if name == "smoke":  # tests: one task, seconds of training, one short episode
        return {"data": dict(tasks=(8,), attempts_per_task=2, demos_per_task=2, max_steps=200,
                             resolution=32, workers=1),
                "model": dict(latent_dim=8, cnn_width=8, proprio_hidden=8, task_dim=4,
                              idm_hidden=32, segment=2),
                "train": dict(max_steps=6, batch_size=8, val_every=6, lr=1e-3,
                              precision="32-true", warmup_frac=0.1),
                "eval": dict(episodes=1, max_steps=20, wait_steps=2, train_seeds=(0,),
                             tasks=(8,), workers=1)}
    if name == "quick":  # 2 CPU cores, about an hour
        return {"data": dict(attempts_per_task=10, demos_per_task=8, max_steps=350,
                             resolution=64, workers=2),
                "model": dict(latent_dim=64, cnn_width=16),
                "train": dict(max_steps=1000, batch_size=48, val_every=500, lr=5e-4),
                "eval": dict(episodes=5, max_steps=300, train_seeds=(0,), workers=2)}
    if name == "paper":  # GPUs: ViT-Small, 50 episodes x 600 steps per task, 3 training seeds
        return {"data": dict(attempts_per_task=100, demos_per_task=50, max_steps=600,
                             resolution=224, workers=8),
                "model": dict(encoder="vit_small", latent_dim=384, idm_hidden=512,
                              proprio_hidden=128, task_dim=32),
                "train": dict(epochs=20, batch_size=128, lr=5e-4),
                "eval": dict(episodes=50, max_steps=600, train_seeds=(0, 42, 3072),
                             workers=8)}
    raise ConfigError(f"unknown preset {name!r} for table2; choose from {', '.join(PRESETS)}")


def make_config(preset: str = "quick", overrides: list[str] | tuple[str, ...] = ()
                ) -> Table2Config:
    """The resolved Table 2 config of a preset with ``section.field=value`` overrides."""
    d = {"preset": preset, **_preset(preset)}
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"bad override {item!r}: expected section.field=value")
        key, value = (s.strip() for s in item.split("=", 1))
        section, _, name = key.partition(".")
        cls = Table2Config.model_fields.get(section)
        if cls is None or section == "preset":
            raise ConfigError(f"unknown config section {section!r} for table2; choose from "
                              "data, model, train, eval")
        fields = cls.annotation.model_fields
        if name not in fields:
            raise ConfigError(f"unknown key {key!r}; valid {section} keys: {', '.join(fields)}")
        d.setdefault(section, {})[name] = _raw(value, fields[name].annotation)
    cfg = parse(Table2Config, d)
    if cfg.model.frame_skip % cfg.data.render_every:
        raise ConfigError(f"data.render_every={cfg.data.render_every} must divide "
                          f"model.frame_skip={cfg.model.frame_skip}")
    if cfg.model.encoder == "vit_small" and cfg.data.resolution % 14:
        raise ConfigError("model.encoder=vit_small needs data.resolution a multiple of 14")
    if max(cfg.eval.tasks + cfg.data.tasks) >= N_TASKS or min(cfg.eval.tasks + cfg.data.tasks) < 0:
        raise ConfigError(f"task ids must be in 0..{N_TASKS - 1}")
    if cfg.data.init_split >= 50:
        raise ConfigError("data.init_split must leave init states for the evaluation (< 50)")
    return cfg


# --- keys and folders ---------------------------------------------------------------------------
def _hash(obj) -> str:
    return stable_hash(obj)


def data_key(cfg: Table2Config) -> dict:
    d = cfg.data.model_dump(mode="json")
    d.pop("workers")
    return {"env": "libero_goal", "data": d, "schema": 1, "script": SCRIPT_VERSION}


def model_key(cfg: Table2Config, method: str, seed: int) -> dict:
    train = {k: v for k, v in cfg.train.model_dump(mode="json").items()
             if k not in TRAIN_RUNTIME}
    return {"data": data_key(cfg), "method": method, "model": cfg.model.model_dump(mode="json"),
            "train": {**train, "seed": seed}}


def eval_key(cfg: Table2Config, method: str, seed: int) -> dict:
    ev = cfg.eval.model_dump(mode="json")
    for k in ("workers", "train_seeds"):
        ev.pop(k)
    return {"model": model_key(cfg, method, seed), "eval": ev,
            "init_split": cfg.data.init_split}


def dataset_dir(cfg: Table2Config, runs: Path) -> Path:
    return Path(runs) / "datasets" / f"libero_goal-{_hash(data_key(cfg))}"


def model_dir(cfg: Table2Config, method: str, seed: int, runs: Path) -> Path:
    return Path(runs) / "models" / f"libero_goal-{method}-s{seed}-" \
        f"{_hash(model_key(cfg, method, seed))}"


def eval_dir(cfg: Table2Config, method: str, seed: int, runs: Path) -> Path:
    return Path(runs) / "evals" / f"libero_goal-{method}-s{seed}-" \
        f"{_hash(eval_key(cfg, method, seed))}"


# --- the stages ---------------------------------------------------------------------------------
def collect(cfg: Table2Config, runs: Path) -> Path:
    out = dataset_dir(cfg, runs)
    if (out / "manifest.json").exists():
        return out
    with artifact_lock(out):
        if not (out / "manifest.json").exists():
            with Bar("collect libero_goal (scripted)", len(cfg.data.tasks)) as bar:
                collect_demos(cfg.data, out, progress=lambda d, t: bar.update(d, t, "tasks"))
    return out


def train(cfg: Table2Config, method: str, seed: int, runs: Path) -> Path:
    from envs.dataset import TrajectoryDataset

    out = model_dir(cfg, method, seed, runs)

    def done():
        return (read_json(out / "status.json", {}) or {}).get("state") == "done"

    if done():
        return out
    with artifact_lock(out):
        if not done():
            ds = TrajectoryDataset(dataset_dir(cfg, runs), env_id="rwm/LiberoGoal-v0")
            train_model(method, ds, out, model=cfg.model, train=cfg.train, seed=seed)
    return out


def init_states(cfg: Table2Config, task: int, eval_seed: int) -> np.ndarray:
    """The init-state numbers of one (task, eval seed): drawn from those the demonstrations did
    not use (``data.init_split`` .. 49)."""
    pool = np.arange(cfg.data.init_split, 50)
    rng = np.random.default_rng(np.random.SeedSequence([eval_seed, task]))
    return rng.choice(pool, size=cfg.eval.episodes, replace=len(pool) < cfg.eval.episodes)


def run_task(cfg_d: dict, method: str, seed: int, task: int, runs: str) -> list[dict]:
    """Evaluate one (method, training seed, task) over every eval seed; a pool worker."""
    import torch

    cfg = parse(Table2Config, cfg_d)
    torch.set_num_threads(1)
    module = load(model_dir(cfg, method, seed, Path(runs)))
    policy = LiberoPolicy(module, cfg.eval.h)
    env = LiberoGoal(resolution=cfg.data.resolution, task=task)
    rows = []
    for es in cfg.eval.eval_seeds:
        for i, init in enumerate(init_states(cfg, task, es)):
            t0 = time.perf_counter()
            env.reset(options={"init": int(init), "wait": cfg.eval.wait_steps})
            policy.reset()
            t, first = 0, -1
            while t < cfg.eval.max_steps and first < 0:
                acts = policy(env.render(), env.proprio(), task)
                for a in acts[: cfg.eval.max_steps - t]:
                    t += 1
                    if env.advance(a):
                        first = t
                        break
            rows.append({"task": task, "task_name": TASKS[task], "eval_seed": es,
                         "episode": i, "init": int(init), "success": first > 0,
                         "steps_to_success": first,
                         "wall_s": round(time.perf_counter() - t0, 2)})
    env.close()
    return rows


def evaluate(cfg: Table2Config, method: str, seed: int, runs: Path, pool=None) -> Path:
    """Every task of one (method, training seed); ``episodes.parquet`` in its eval folder."""
    import pandas as pd

    out = eval_dir(cfg, method, seed, runs)
    if (read_json(out / "status.json", {}) or {}).get("state") == "done":
        return out
    with artifact_lock(out):
        parts = []
        todo = []
        for task in cfg.eval.tasks:
            part = out / f"task{task}.parquet"
            if part.exists():
                parts.append(pd.read_parquet(part))
            else:
                todo.append(task)
        args = [(to_dict(cfg), method, seed, t, str(runs)) for t in todo]
        results = pool.map(run_task, *zip(*args)) if (pool is not None and args) else \
            [run_task(*a) for a in args]
        prov = provenance(_hash(eval_key(cfg, method, seed)), "cpu")
        for task, rows in zip(todo, results):
            df = pd.DataFrame(rows)
            df.insert(0, "env", "libero_goal")
            df.insert(1, "method", method)
            df.insert(2, "train_seed", seed)
            df["hard"] = True
            df["preset"] = cfg.preset
            df["max_steps"] = cfg.eval.max_steps
            df["h"] = cfg.eval.h
            for k, v in prov.items():
                df[k] = v
            write_parquet(df, out / f"task{task}.parquet")
            parts.append(df)
        full = pd.concat(parts, ignore_index=True).sort_values(["task", "eval_seed", "episode"])
        write_parquet(full, out / "episodes.parquet")
        write_json(out / "status.json", {"state": "done", "episodes": len(full),
                                         "sr": float(full.success.mean())})
    return out


# --- the experiment -----------------------------------------------------------------------------
def results_dir(cfg: Table2Config, runs: Path, overrides) -> Path:
    extra = {"overrides": list(overrides)} if overrides else {}
    return Path(runs) / "results" / suffixed(f"{EXPERIMENT}-{cfg.preset}", extra)


def run(preset: str = "quick", runs: Path = Path("runs"), *, methods: list[str] | None = None,
        overrides: list[str] | tuple[str, ...] = (), log=print) -> Path:
    """Collect, train and evaluate Table 2; write its results folder; return it."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    import pandas as pd

    cfg = make_config(preset, overrides)
    methods = list(methods or METHODS)
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"unknown method {m!r} for table2; choose from {', '.join(METHODS)}")
    why = unavailable_reason()
    if why:
        raise ConfigError(f"LIBERO is not available: {why}")
    runs = Path(runs)
    t0 = time.perf_counter()
    walls: dict[str, float] = {}
    failures: dict[str, str] = {}
    stamp = time.perf_counter()
    data = collect(cfg, runs)
    walls["collect"] = round(time.perf_counter() - stamp, 1)
    manifest = read_json(data / "manifest.json", {})
    for f in manifest.get("demo_success", []):
        log(f"demonstrations T{f['task']} {f['name']}: {f['succeeded']}/{f['attempts']} "
            "succeeded")
    cells = {}
    pool = None
    if cfg.eval.workers > 1:
        pool = ProcessPoolExecutor(cfg.eval.workers, mp_context=get_context("spawn"))
    try:
        for m in methods:
            for s in cfg.eval.train_seeds:
                cid = f"libero_goal-{m}-s{s}"
                try:
                    stamp = time.perf_counter()
                    mdir = train(cfg, m, s, runs)
                    walls[f"train {cid}"] = round(time.perf_counter() - stamp, 1)
                    log(f"trained {cid}: {mdir}")
                    stamp = time.perf_counter()
                    edir = evaluate(cfg, m, s, runs, pool)
                    walls[f"eval {cid}"] = round(time.perf_counter() - stamp, 1)
                    log(f"evaluated {cid}: SR {read_json(edir / 'status.json', {}).get('sr')}")
                    cells[cid] = {"env": "libero_goal", "method": m, "seed": s, "tag": "",
                                  "artifact": str(edir.relative_to(runs)), "strip": None,
                                  "dataset": str(data.relative_to(runs)), "config": to_dict(cfg),
                                  "model": {"folder": str(mdir.relative_to(runs)),
                                            **{k: v for k, v in (read_json(
                                                mdir / "summary.json", {}) or {}).items()
                                               if k in ("steps", "wall_s")
                                               or k.startswith("val/")}}}
                except KeyboardInterrupt:
                    raise
                except Exception as e:  # recorded per cell; the others go on
                    failures[cid] = f"{type(e).__name__}: {e}"
                    log(f"failed {cid}: {e}")
    except BaseException:
        if pool is not None:
            stop_workers(pool)
            pool = None
        raise
    finally:
        if pool is not None:
            pool.shutdown()
    out = results_dir(cfg, runs, overrides)
    out.mkdir(parents=True, exist_ok=True)
    frames = []
    for cid, c in cells.items():
        df = pd.read_parquet(runs / c["artifact"] / "episodes.parquet")
        df["cell"], df["tag"] = cid, ""
        frames.append(df)
    full = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    write_parquet(full, out / "episodes.parquet")
    keep = ("env", "policy", "episodes", "episode_steps", "env_steps", "resolution",
            "render_every", "collect_wall_s", "content_hash", "provenance", "demo_success")
    write_json(out / "meta.json", results_meta(
        experiment=EXPERIMENT, table="table2",
        description="Table 2: LIBERO-Goal per-task SR of RWM (delta predictor, proprio "
                    "fusion, task conditioning) and a behaviour-cloning reference",
        preset=cfg.preset, stage="eval", rows="episodes.parquet", envs=["libero_goal"],
        methods=methods, seeds=list(cfg.eval.train_seeds), tags={"": []},
        overrides=list(overrides),
        protocol={"eval.episodes": cfg.eval.episodes, "eval.max_steps": cfg.eval.max_steps,
                  "eval.wait_steps": cfg.eval.wait_steps, "eval.h": cfg.eval.h,
                  "eval.eval_seeds": list(cfg.eval.eval_seeds),
                  "eval.tasks": list(cfg.eval.tasks),
                  "init_states": f"LIBERO's init states {cfg.data.init_split}..49 (the "
                                 "demonstrations start from the others)",
                  "train_seeds": list(cfg.eval.train_seeds),
                  "success": "LIBERO's checker of the task's BDDL goal, any step"},
        comparability=NOT_COMPARABLE, cells=cells, datasets={str(data.relative_to(runs)): {
            k: manifest[k] for k in keep if k in manifest}},
        demo_success=manifest.get("demo_success", []), failures=failures, stage_wall_s=walls,
        wall_s=round(time.perf_counter() - t0, 1),
        created=time.strftime("%Y-%m-%dT%H:%M:%S")))
    return out

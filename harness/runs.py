"""The runs folder: where every artifact lives, content-addressed, with provenance.

::

    runs/
      datasets/<env>-<hash>/           manifest.json + Arrow shards
      models/<env>-<method>-s<seed>-<hash>/  config.json, checkpoints/, metrics.csv, status.json
      evals/<env>-<method>-s<seed>-<hash>/   episodes.parquet, strip.png, status.json
      results/<experiment>/            tidy tables (parquet/csv) of an experiment
      probes/, sweeps/, report/
"""

from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import time
from pathlib import Path

from harness.config import Config, stable_hash, to_dict

DEFAULT_RUNS = "runs"


def runs_root(runs: str | Path | None = None) -> Path:
    """``--runs`` if given, else ``$HARNESS_RUNS``, else ``runs/``."""
    root = Path(runs or os.environ.get("HARNESS_RUNS") or DEFAULT_RUNS)
    root.mkdir(parents=True, exist_ok=True)
    return root


def data_key(cfg: Config) -> dict:
    """What determines a dataset (the worker count does not: data are identical)."""
    d = to_dict(cfg.data)
    d.pop("workers")
    return {"env": cfg.env, "data": d, "schema": 1}


def dataset_dir(cfg: Config, runs: Path) -> Path:
    return runs / "datasets" / f"{cfg.env}-{stable_hash(data_key(cfg))}"


def model_key(cfg: Config, method: str, seed: int) -> dict:
    train = to_dict(cfg.train)
    for k in ("num_workers", "threads", "val_every"):
        train.pop(k)
    if not train.get("heldout_frac"):  # fields added later keep old hashes at their defaults
        train.pop("heldout_frac", None)
    train["seed"] = seed
    return {"data": data_key(cfg), "model": to_dict(cfg.model), "train": train, "method": method}


def model_dir(cfg: Config, method: str, seed: int, runs: Path) -> Path:
    return runs / "models" / f"{cfg.env}-{method}-s{seed}-{stable_hash(model_key(cfg, method, seed))}"


PLAN_FIELDS = {"rwm": ("h", "horizon"), "oracle": ("h", "horizon"), "lewm": ("cem_samples", "cem_iters", "cem_topk",
                                                  "cem_horizon", "cem_receding")}
"""The plan fields each method reads (other methods read none), so that changing CEM settings
does not invalidate RWM evaluations and vice versa."""


def eval_key(cfg: Config, method: str, seed: int) -> dict:
    ev = to_dict(cfg.eval)
    for k in ("num_envs", "strips", "train_seeds"):
        ev.pop(k)
    plan = {k: v for k, v in to_dict(cfg.plan).items() if k in PLAN_FIELDS.get(method, ())}
    model = model_key(cfg, method, seed) if method not in ("random", "noop") else {
        "data": data_key(cfg), "method": method, "frame_skip": cfg.model.frame_skip}
    return {"model": model, "plan": plan, "eval": ev}


def eval_dir(cfg: Config, method: str, seed: int, runs: Path) -> Path:
    return runs / "evals" / f"{cfg.env}-{method}-s{seed}-{stable_hash(eval_key(cfg, method, seed))}"


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


def read_json(path: Path, default=None):
    try:
        return json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return default


@functools.lru_cache(maxsize=1)
def git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent.parent
        out = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=here,
                             capture_output=True, text=True, timeout=5)
        commit = out.stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("torch", "lightning", "numpy", "gymnasium", "mujoco", "dm-control", "ogbench",
                "pymunk", "optuna"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    return out


def device_name() -> str:
    try:
        import torch

        if torch.cuda.is_available():
            return torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def provenance(cfg_hash: str) -> dict[str, str]:
    v = package_versions()
    return {
        "config_hash": cfg_hash,
        "git_commit": git_commit(),
        "torch_version": v.get("torch", ""),
        "packages": json.dumps(v, sort_keys=True),
        "device": device_name(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }

"""The runs folder: where every artifact lives, content-addressed, locked while it is built.

::

    runs/
      datasets/<env>-<hash>/                     manifest.json + Arrow shards
      models/<env>-<method>-s<seed>-<hash>/      config.json, checkpoints/, metrics.csv, model.ckpt
      evals/<env>-<method>-s<seed>-<hash>/       episodes.parquet, strip.png, status.json
      features/<env>-<method>-s<seed>-<hash>/    features.npz (frozen z and z~ of one model)
      probes/<env>-<method>-s<seed>-<hash>/      probes.parquet, decode.png, status.json
      results/<experiment>-<preset>[-<hash>]/    an experiment's tidy rows and meta.json
      sweeps/, report/

An artifact's folder name hashes exactly the config fields its stage reads plus its inputs'
keys (:func:`data_key`, :func:`model_key`, :func:`eval_key`, :func:`probe_key`), so a LeWM
setting never retrains RWM and ``plan.h`` never retrains anything. While a stage builds an
artifact it holds :func:`artifact_lock` on it.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from envs import ENV_PACKAGES, POLICY_FIELDS
from envs.files import ArtifactError
from envs.libero_scripted import SCRIPT_VERSION
from harness.config import EXTERNAL, AnyConfig, Config, LiberoConfig, stable_hash, to_dict
from models.methods import LIBERO_METHODS, METHODS, REFERENCES, model_fields
from models.methods import method as spec_of
from probes.features import FEATURES_VERSION

DEFAULT_RUNS = "runs"
TRAIN_RUNTIME = ("num_workers", "threads", "val_every", "val_batches", "final_val_batches",
                 "accelerator", "strategy", "logger", "devices")
"""``train`` fields left out of model keys as they are: those that do not change the trained
weights (where the logs go, the strategy, which device type runs it, as an ``auto`` accelerator
already did), ``devices``, which is added when it is not 1 (several data-parallel processes
train on a larger effective batch), and ``threads``, added when it is not 1 (the CPU's reductions
in another order give other weights), so the keys of one-device, one-thread runs stay what they
were."""
EVAL_RUNTIME = ("num_envs", "strips", "train_seeds")
"""``eval`` fields that do not change an evaluation's rows (left out of eval keys)."""


class RunsFolderError(ValueError):
    """A runs folder that is missing, not a folder, or not writable (the message says which)."""


def runs_root(runs: str | Path | None = None, create: bool = True) -> Path:
    """``--runs`` if given, else ``$HARNESS_RUNS``, else ``runs/``: created if missing (unless
    ``create`` is false: it must exist) and checked to be a writable folder."""
    root = Path(runs or os.environ.get("HARNESS_RUNS") or DEFAULT_RUNS)
    if not create and not root.is_dir():
        raise RunsFolderError(f"runs folder {root} does not exist (give --runs or "
                              "$HARNESS_RUNS the folder your runs wrote)")
    return writable_folder(root, "runs folder", "--runs")


def writable_folder(path: Path, what: str = "folder", option: str = "--runs") -> Path:
    """``path``, created if missing, after checking that it is a folder this process can write
    (permissions, a read-only filesystem); RunsFolderError says what is wrong."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise RunsFolderError(f"{what} {path} is a file, not a folder; give {option} a "
                              "folder") from None
    except OSError as e:
        raise RunsFolderError(f"cannot create the {what} {path}: {e.strerror}; give {option} "
                              "a writable folder") from None
    if not path.is_dir():
        raise RunsFolderError(f"{what} {path} is not a folder; give {option} a folder")
    try:
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as e:
        raise RunsFolderError(f"{what} {path} is not writable ({e.strerror}); give {option} "
                              "a writable folder") from None
    return path


# --- keys: exactly what each artifact depends on --------------------------------------------------
def data_key(cfg: AnyConfig) -> dict:
    """What determines a dataset: the data fields, less the worker count (the data are identical)
    and the policy parameters that its policy does not read (LIBERO-Goal: and the scripted
    policy's version)."""
    if isinstance(cfg, LiberoConfig):
        d = to_dict(cfg.data)
        d.pop("workers")
        if d.get("render", True):  # demonstrations with frames keep the keys they had
            d.pop("render", None)
        return {"env": cfg.env, "data": d, "schema": 1, "script": SCRIPT_VERSION}
    d = to_dict(cfg.data)
    d.pop("workers")
    if d.get("render", True):  # datasets with frames keep the keys they had before the option
        d.pop("render", None)
    read = set(POLICY_FIELDS.get((cfg.env, cfg.data.policy), {}).values())
    for fields in POLICY_FIELDS.values():
        for f in set(fields.values()) - read:
            d.pop(f, None)
    key = {"env": cfg.env, "data": d, "schema": 1}
    if cfg.env in ENV_PACKAGES:  # a plug-in's env: another version is another dataset
        key["env_plugin"] = ENV_PACKAGES[cfg.env]
    return key


def model_key(cfg: AnyConfig, method: str, seed: int) -> dict:
    """The data key, the ``model`` fields the method reads, its own section, the ``train``
    fields that change the weights, the seed, and the key of the model it trains on."""
    if isinstance(cfg, LiberoConfig):  # "trainer": trained by models.train since it has one
        train = {k: v for k, v in to_dict(cfg.train).items() if k not in TRAIN_RUNTIME}
        model = to_dict(cfg.model)
        if model["encoder"] != "mlp":  # the pixel models keep the keys they had
            for k in ("mlp_hidden", "mlp_layers"):
                model.pop(k)
        for k, default in (("delta_history", 1), ("delta_target", "next"),
                           ("int_path", "interpolation")):
            if model[k] == default:  # models from before the option keep their keys
                model.pop(k)
        return {"data": data_key(cfg), "method": method, "model": model,
                "train": {**train, "seed": seed}, "trainer": 2}
    spec = spec_of(method)
    model = model_fields(method, to_dict(cfg.model))
    train = {k: v for k, v in to_dict(cfg.train).items() if k not in TRAIN_RUNTIME}
    if cfg.train.devices != 1:  # data-parallel: devices x batch_size per step
        train["devices"] = cfg.train.devices
    if max(1, cfg.train.threads) != 1:  # CPU reductions in another order: other weights
        train["threads"] = cfg.train.threads
    key = {"data": data_key(cfg), "method": method, "model": model,
           spec.section: to_dict(getattr(cfg, spec.section)), "train": {**train, "seed": seed}}
    if spec.trains_on:
        key["trains_on"] = model_key(cfg, spec.trains_on, seed)
    if spec.package:  # a plug-in's method: another version of its code is another model
        key["plugin"] = spec.package
    if cfg.env in ENV_PACKAGES:
        key["env_plugin"] = ENV_PACKAGES[cfg.env]
    return key


def eval_key(cfg: AnyConfig, method: str, seed: int) -> dict:
    """The model's key (a reference row: the data key and frame skip), the ``plan`` fields the
    method reads and the protocol fields (LIBERO-Goal: and the init states it draws from; its
    reference rows read no demonstration and do not replan: the floors are keyed by the env
    alone, the scripted ceiling by the script's version, neither by ``eval.h``, so new
    demonstrations or another closed-loop interval do not evaluate them again)."""
    if isinstance(cfg, LiberoConfig):
        ev = {k: v for k, v in to_dict(cfg.eval).items() if k != "train_seeds"}
        if method in LIBERO_METHODS:
            model = model_key(cfg, method, seed)
        else:  # they act at every env step: eval.h is not theirs (its default keeps their keys)
            ev["h"] = type(cfg.eval).model_fields["h"].default
            model = {"env": cfg.env, "method": method}
            if method == "scripted":
                model["script"] = SCRIPT_VERSION
        return {"model": model, "eval": ev, "init_split": cfg.data.init_split}
    if method in REFERENCES or method == EXTERNAL:
        model = {"data": data_key(cfg), "method": method, "frame_skip": cfg.model.frame_skip}
        fields: tuple[str, ...] = ()
    else:
        model, fields = model_key(cfg, method, seed), METHODS[method].plan_fields
    ev = {k: v for k, v in to_dict(cfg.eval).items() if k not in EVAL_RUNTIME}
    policy = ev.pop("policy", "")  # read by the external row only (the others keep their keys)
    if method == EXTERNAL:
        model["policy"] = {"entry": policy, "package": module_package(policy)}
    key = {"model": model, "plan": {k: getattr(cfg.plan, k) for k in fields}, "eval": ev}
    if cfg.eval.start_split == "heldout":  # the held-out episodes are train.heldout_frac's
        key["heldout_frac"] = cfg.train.heldout_frac
    return key


def probe_key(cfg: Config, method: str, seed: int) -> dict:
    return {"model": model_key(cfg, method, seed), "probe": to_dict(cfg.probe),
            "features_version": FEATURES_VERSION}


# --- folders ----------------------------------------------------------------------------------------
def dataset_dir(cfg: AnyConfig, runs: Path) -> Path:
    return Path(runs) / "datasets" / f"{cfg.env}-{stable_hash(data_key(cfg))}"


def _cell(kind: str, cfg: AnyConfig, method: str, seed: int, runs: Path, key: dict) -> Path:
    return Path(runs) / kind / f"{cfg.env}-{method}-s{seed}-{stable_hash(key)}"


def model_dir(cfg: AnyConfig, method: str, seed: int, runs: Path) -> Path:
    return _cell("models", cfg, method, seed, runs, model_key(cfg, method, seed))


def eval_dir(cfg: AnyConfig, method: str, seed: int, runs: Path) -> Path:
    return _cell("evals", cfg, method, seed, runs, eval_key(cfg, method, seed))


def probe_dir(cfg: Config, method: str, seed: int, runs: Path) -> Path:
    return _cell("probes", cfg, method, seed, runs, probe_key(cfg, method, seed))


def features_path(cfg: Config, method: str, seed: int, runs: Path) -> Path:
    """The features cache of one model, shared by its probes of every probe config."""
    return _cell("features", cfg, method, seed, runs, model_key(cfg, method, seed)) \
        / "features.npz"


def suffixed(name: str, extra: dict) -> str:
    """``name``, plus a short hash of ``extra`` when it is not empty (non-default choices)."""
    return f"{name}-{stable_hash(extra, 8)}" if extra else name


# --- locking ----------------------------------------------------------------------------------------
@contextlib.contextmanager
def artifact_lock(folder: Path, on_wait: Callable[[str], None] | None = None):
    """Hold an exclusive lock on the artifact ``folder`` (a ``.<name>.lock`` file beside it),
    so that two processes never build one artifact at once. If another process holds it, say so
    through ``on_wait`` (default: stderr) and wait. Re-check completion after acquiring it."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    lock = folder.with_name(f".{folder.name}.lock")
    try:
        handle = open(lock, "a")
    except (IsADirectoryError, NotADirectoryError, PermissionError) as e:
        raise ArtifactError(f"{lock}: the lock file of {folder.name} cannot be opened "
                            f"({e.strerror}); remove it and run the same command again") from None
    with handle as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            msg = f"waiting for {folder} (another process is building it)"
            (on_wait or (lambda m: print(m, file=sys.stderr, flush=True)))(msg)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# --- provenance -------------------------------------------------------------------------------------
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
                "pymunk", "optuna", "pydantic"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    for spec in [m.package for m in METHODS.values()] + list(ENV_PACKAGES.values()):
        if spec:  # the plug-in packages
            name, _, ver = spec.partition("==")
            out[name] = ver
    return out


def module_package(entry: str) -> str:
    """``name==version`` of the installed distribution that holds an entry point's top-level
    module ("" for one outside any installed package, such as a script's folder)."""
    from importlib.metadata import packages_distributions, version

    top = entry.split(":")[0].split(".")[0]
    dists = packages_distributions().get(top, [])
    return f"{dists[0]}=={version(dists[0])}" if dists else ""


def plugin_of(method: str, env: str) -> str:
    """The plug-in packages a row comes from (its method's, its env's), "" for built-in ones."""
    spec = METHODS.get(method)
    pkgs = [spec.package if spec is not None else "", ENV_PACKAGES.get(env, "")]
    return ", ".join(p for p in pkgs if p)


def provenance(cfg_hash: str, device: str, plugin: str = "") -> dict[str, str]:
    """The provenance columns of a result row; ``device`` is the device that ran the stage,
    ``plugin`` the plug-in packages of its method or env (:func:`plugin_of`; a ``plugin``
    column only when there is one)."""
    v = package_versions()
    return {**({"plugin": plugin} if plugin else {}),
        "config_hash": cfg_hash,
        "git_commit": git_commit(),
        "torch_version": v.get("torch", ""),
        "packages": json.dumps(v, sort_keys=True),
        "device": device,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }

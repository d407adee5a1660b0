"""The probe experiment: frozen encoders, state and action MLP probes, R^2 on an episode split.

``probe(cfg, method, seed, runs)`` probes one trained model (trained first if missing)::

    runs/probes/<env>-<method>-s<seed>-<hash>/
        features.npz, features.json   z and z~ (the hash key: checkpoint, dataset, grid)
        probes.parquet                one row per probe x eval_on x split
        decode.png, decode.json       the physical-state decoding strip
        status.json

The folder hash covers the features key and the probe config; features of the same model and
dataset are reused from a sibling folder when only the probe config changed.

The episode split is ``TrajectoryDataset.episode_split(probe.val_frac, seed=0)`` whatever the
training seed, so every encoder is probed on the same validation episodes. The probes' own seed
is the training seed. The state probe is trained on z of the training episodes and evaluated on
z and z~; the action probe is trained on (z_t, z_{t+1}) and evaluated on (z_t, z_{t+1}),
(z_t, z~_{t+1}) and (z~_t, z~_{t+1}) (``probes.features`` defines the pair types).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd

from harness.config import Config, ConfigError, stable_hash, to_dict
from probes import features as F
from probes.probe import evaluate_probe, fit_probe

PROBE_METHODS = ("rwm", "lewm")
SPLIT_SEED = 0
ABLATION_SEED = 3072
"""The paper trains its ablation models (probes included) with seed 3072."""


def method_available(method: str) -> bool:
    import importlib.util

    if method not in PROBE_METHODS:
        return False
    return importlib.util.find_spec(f"models.{method}" if method != "rwm" else "models.lit") \
        is not None


def _check_method(method: str) -> None:
    if method not in PROBE_METHODS:
        raise ConfigError(f"unknown probe method {method!r}; choose from "
                          f"{', '.join(PROBE_METHODS)}")
    if not method_available(method):
        raise ConfigError(f"method {method!r} is not available (models/{method}.py is missing)")


def _file_hash(path: Path) -> str:
    from envs.dataset import sha256_file

    return sha256_file(path)[:16]


def features_key(cfg: Config, method: str, seed: int, run_dir: Path, ds, all_rows: bool,
                 frame_skip: int, segment: int) -> dict:
    from harness.runs import model_key

    return {"version": F.FEATURES_VERSION, "env": cfg.env, "method": method, "seed": seed,
            "model": model_key(cfg, method, seed), "checkpoint": run_dir.name,
            "checkpoint_sha256": _file_hash(run_dir / "model.ckpt"),
            "dataset": ds.content_hash, "all_rows": bool(all_rows), "frame_skip": frame_skip,
            "segment": segment}


def probe_dir(cfg: Config, method: str, seed: int, runs: Path, fkey: dict) -> Path:
    h = stable_hash({"features": fkey, "probe": to_dict(cfg.probe)})
    return runs / "probes" / f"{cfg.env}-{method}-s{seed}-{h}"


def ensure_features(cfg: Config, method: str, seed: int, runs: Path, run_dir: Path, ds,
                    module=None) -> tuple[Path, F.Features, dict]:
    """The probe folder and its (cached) features; encodes only when no cache matches."""
    from models.train import load_module

    if module is None:
        module = load_module(run_dir)
    mc = module.mcfg
    all_rows = len(ds) <= F.ALL_ROWS_MAX and ds.render_every == 1  # only rendered rows else
    fkey = features_key(cfg, method, seed, run_dir, ds, all_rows, mc.frame_skip, mc.segment)
    fhash = stable_hash(fkey, 16)
    out = probe_dir(cfg, method, seed, runs, fkey)
    path = out / "features.npz"
    if not path.exists():
        cached = F.find_cached(runs / "probes", f"{cfg.env}-{method}-s{seed}-*", fhash)
        if cached is not None:
            out.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name("features.npz.tmp")
            tmp.unlink(missing_ok=True)
            try:  # a hard link: the same bytes, no second copy on disk
                os.link(cached, tmp)
            except OSError:
                shutil.copyfile(cached, tmp)
            tmp.replace(path)
            shutil.copyfile(cached.with_suffix(".json"), path.with_suffix(".json"))
        else:
            t0 = time.perf_counter()
            feats = F.extract(module, ds, frame_skip=mc.frame_skip, segment=mc.segment,
                              all_rows=all_rows, label=f"encode {cfg.env} {method} s{seed}")
            F.save(path, feats, {**fkey, "features_hash": fhash,
                                 "encode_s": round(time.perf_counter() - t0, 2),
                                 "n_encoded": int(len(feats.z)),
                                 "n_segments": int(len(feats.ztilde))})
            return out, feats, fkey
    return out, F.load(path), fkey


def _split_mask(rows: np.ndarray, episode: np.ndarray, eps: np.ndarray) -> np.ndarray:
    return np.isin(episode[rows], eps)


def _names(ds, env: str, frame_skip: int) -> tuple[list[str], list[str]]:
    from envs import env_spec

    spec = env_spec(env)
    state = list(spec.probe_state_names)
    if len(state) != ds.probe_state.shape[1]:
        state = [f"s{i}" for i in range(ds.probe_state.shape[1])]
    action = [f"a{k}_{j}" for k in range(frame_skip) for j in range(ds.action_dim)]
    return state, action


def _per_dim_json(names: list[str], vals: list[float]) -> str:
    return json.dumps({n: (round(v, 6) if np.isfinite(v) else None) for n, v in zip(names, vals)})


def fit_and_score(feats: F.Features, ds, env: str, train_eps: np.ndarray, val_eps: np.ndarray,
                  pcfg, seed: int) -> tuple[list[dict], dict]:
    """Train both probes on the training episodes and score every pair type on both splits.
    Returns the result rows (without provenance) and the trained probes."""
    fs = feats.index.frame_skip
    sets, pairs = F.pair_sets(feats.index)
    state_names, action_names = _names(ds, env, fs)
    recs: list[dict] = []

    def score(probe_name, probe, eval_on, x, y, rows, names, n_train):
        for split, eps in (("train", train_eps), ("val", val_eps)):
            mask = _split_mask(rows, ds.episode, eps)
            r = evaluate_probe(probe, x[mask], y[mask])
            recs.append({"probe": probe_name, "eval_on": eval_on, "split": split, "r2": r.r2,
                         "r2_pooled": r.pooled, "r2_per_dim": _per_dim_json(names, r.per_dim),
                         "n": r.n, "n_train": n_train, "probe_steps": probe.steps})

    # state probe: z -> probe_state, trained on z of the training episodes
    zs = sets["z"]
    x = feats.gather(zs)
    y = ds.probe_state[zs.rows]
    tr = _split_mask(zs.rows, ds.episode, train_eps)
    state_probe = fit_probe(x[tr], y[tr], pcfg, seed=seed)
    for name in F.STATE_SETS:
        pts = sets[name]
        score("state", state_probe, name, feats.gather(pts), ds.probe_state[pts.rows], pts.rows,
              state_names, int(tr.sum()))
    # action probe: (z_t, z_{t+1}) -> the action block between them
    zz = pairs["z_z"]
    x = feats.gather_pairs(zz)
    y = F.action_blocks(ds.action, zz.target_rows, fs)
    tr = _split_mask(zz.target_rows, ds.episode, train_eps)
    action_probe = fit_probe(x[tr], y[tr], pcfg, seed=seed + 1)
    for name in F.ACTION_SETS:
        ps = pairs[name]
        score("action", action_probe, name, feats.gather_pairs(ps),
              F.action_blocks(ds.action, ps.target_rows, fs), ps.target_rows, action_names,
              int(tr.sum()))
    return recs, {"state": state_probe, "action": action_probe}


def probe(cfg: Config, method: str, seed: int, runs: Path) -> pd.DataFrame:
    """Probe one trained encoder (training it first if missing); returns the tidy rows and
    writes ``probes.parquet`` and ``decode.png`` to its probe folder (reused when complete)."""
    from harness.pipeline import ensure_model, load_dataset
    from harness.runs import provenance, read_json, write_json
    from models.train import load_module
    from probes.decode import decode_strip

    _check_method(method)
    runs = Path(runs)
    run_dir = ensure_model(cfg, method, seed, runs)
    ds = load_dataset(cfg, runs, verify=False)
    module = load_module(run_dir)
    out, feats, fkey = ensure_features(cfg, method, seed, runs, run_dir, ds, module)
    pq = out / "probes.parquet"
    if read_json(out / "status.json", {}).get("state") == "done" and pq.exists() \
            and (out / "decode.png").exists():
        return pd.read_parquet(pq)
    t0 = time.perf_counter()
    train_eps, val_eps = ds.episode_split(cfg.probe.val_frac, seed=SPLIT_SEED)
    recs, probes = fit_and_score(feats, ds, cfg.env, train_eps, val_eps, cfg.probe, seed)
    drawn = decode_strip(cfg.env, ds, feats, probes["state"], val_eps, out / "decode.png")
    write_json(out / "decode.json", drawn)
    h = out.name.rsplit("-", 1)[-1]
    df = pd.DataFrame(recs)
    df.insert(0, "train_seed", seed)
    df.insert(0, "method", method)
    df.insert(0, "env", cfg.env)
    pc = cfg.probe
    extra = {"preset": cfg.preset, "epochs": pc.epochs, "hidden": pc.hidden, "lr": pc.lr,
             "batch_size": pc.batch_size, "val_frac": pc.val_frac, "frame_skip":
             feats.index.frame_skip, "segment": feats.index.segment,
             "all_rows": bool(fkey["all_rows"]), "n_val_episodes": len(val_eps),
             "n_train_episodes": len(train_eps), "checkpoint": str(run_dir),
             "dataset_hash": ds.content_hash, "wall_s": round(time.perf_counter() - t0, 2)}
    for k, v in {**extra, **provenance(h)}.items():
        df[k] = v
    tmp = pq.with_name(pq.name + ".tmp")
    df.to_parquet(tmp, index=False)
    tmp.replace(pq)
    write_json(out / "status.json", {"state": "done", "rows": len(df)})
    return df


def probe_table(df: pd.DataFrame, title: str = "probe R^2"):
    """A rich table: one line per (env, method, seed, probe, eval_on), R^2 on train and val."""
    from rich.table import Table

    t = Table(title=title)
    for c in ("env", "method", "seed", "probe", "eval on"):
        t.add_column(c)
    for c in ("R² train", "R² val", "R² val pooled", "n val"):
        t.add_column(c, justify="right")
    if df.empty:
        return t
    order = {k: i for i, k in enumerate(F.STATE_SETS + F.ACTION_SETS)}
    keys = ["env", "method", "train_seed", "probe", "eval_on"]
    wide = df.pivot_table(index=keys, columns="split", values=["r2", "r2_pooled", "n"],
                          aggfunc="first")
    items = sorted(wide.iterrows(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2],
                                                    kv[0][3] != "state", order[kv[0][4]]))
    for (env, method, seed, pname, eval_on), row in items:
        def f(v):
            return "-" if v is None or not np.isfinite(v) else f"{v:.3f}"

        t.add_row(env, method, str(seed), pname, eval_on, f(row[("r2", "train")]),
                  f(row[("r2", "val")]), f(row[("r2_pooled", "val")]),
                  str(int(row[("n", "val")])))
    return t


def print_table(df: pd.DataFrame, title: str = "probe R^2") -> None:
    from rich.console import Console

    Console().print(probe_table(df, title))


def run_probes(preset: str, envs: list[str], runs: Path, overrides: list[str] | None = None,
               methods: list[str] | None = None, seeds: list[int] | None = None) -> Path:
    """``harness run probes``: every env x encoder (rwm, lewm; lewm skipped with a note while
    models/lewm.py is missing); writes ``results/probes-<preset>/probes.parquet`` and copies the
    decoding strips beside it; returns that folder.

    The seed is the paper's ablation seed 3072 where the preset trains it, else the preset's
    first training seed (``seeds`` overrides)."""
    from harness.config import apply_overrides, make_config
    from harness.progress import console
    from harness.runs import write_json

    runs = Path(runs)
    methods = list(methods or PROBE_METHODS)
    for m in methods:
        if m not in PROBE_METHODS:
            raise ConfigError(f"unknown probe method {m!r}; choose from {', '.join(PROBE_METHODS)}")
    avail = [m for m in methods if method_available(m)]
    for m in methods:
        if m not in avail:
            console.print(f"note: skipping {m} (models/{m}.py is not available yet)",
                          highlight=False)
    out = runs / "results" / f"probes-{preset}"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    frames, failures = [], {}
    for env in envs:
        cfg = apply_overrides(make_config(preset, env), overrides or [])
        ts = list(cfg.eval.train_seeds)
        use = seeds or [ABLATION_SEED if ABLATION_SEED in ts else ts[0]]
        for m in avail:
            for s in use:
                try:
                    df = probe(cfg, m, s, runs)
                except (KeyboardInterrupt, ConfigError):
                    raise
                except Exception as e:  # one failed cell is reported, the others still run
                    failures[f"{env} {m} s{s}"] = f"{type(e).__name__}: {e}"
                    console.print(f"[red]failed[/red] probe {env} {m} s{s}: {e}")
                    continue
                frames.append(df)
                png = _probe_folder_of(runs, df) / "decode.png"
                if png.exists():
                    shutil.copyfile(png, out / f"decode-{env}-{m}.png")
    full = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    tmp = out / "probes.parquet.tmp"
    full.to_parquet(tmp, index=False)
    tmp.replace(out / "probes.parquet")
    write_json(out / "meta.json", {"experiment": "probes", "preset": preset, "envs": envs,
                                   "methods": avail, "skipped": [m for m in methods
                                                                 if m not in avail],
                                   "failures": failures,
                                   "wall_s": round(time.perf_counter() - t0, 1)})
    print_table(full, f"probe R^2 ({preset}; val = episode-split validation)")
    console.print(f"results: {out / 'probes.parquet'}", highlight=False)
    return out


def _probe_folder_of(runs: Path, df: pd.DataFrame) -> Path:
    r = df.iloc[0]
    return runs / "probes" / f"{r['env']}-{r['method']}-s{r['train_seed']}-{r['config_hash']}"

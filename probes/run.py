"""The probe of one trained encoder: frozen features, state and action MLP probes, R^2 on an
episode split, and the physical-state decoding strip.

``probe(pcfg, run_dir, ds, out, seed=..., features=...)`` probes the model of a finished run folder
on its dataset and writes into ``out``::

    decode.png, decode.json     the physical-state decoding strip

and returns the tidy rows (one per probe x eval_on x split; the caller adds its provenance and
writes them). ``features`` is the path of the features cache (``features.npz`` and
``features.json``: z and z~ of this checkpoint on this dataset), shared by every probe config of
one model: it is encoded once and re-encoded only when its key (checkpoint, dataset, grid)
changes.

The episode split is ``TrajectoryDataset.episode_split(probe.val_frac, seed=0)`` whatever the
training seed, so every encoder is probed on the same validation episodes. The probes' own seed
is the training seed. The state probe is trained on z of the training episodes and evaluated on
z and z~; the action probe is trained on (z_t, z_{t+1}) and evaluated on (z_t, z_{t+1}),
(z_t, z~_{t+1}) and (z~_t, z~_{t+1}) (``probes.features`` defines the pair types).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from envs import env_spec
from envs.dataset import sha256_file
from envs.files import read_json, write_json
from models.checkpoints import load_module
from probes import features as F
from probes.config import ProbeConfig
from probes.decode import decode_strip
from probes.probe import evaluate_probe, fit_probe

SPLIT_SEED = 0


def features_key(run_dir: Path, ds, frame_skip: int, segment: int, all_rows: bool) -> dict:
    """What the features of a checkpoint on a dataset depend on."""
    return {"version": F.FEATURES_VERSION, "checkpoint_sha256":
            sha256_file(Path(run_dir) / "model.ckpt")[:16], "dataset": ds.content_hash,
            "all_rows": bool(all_rows), "frame_skip": frame_skip, "segment": segment}


def ensure_features(module, run_dir: Path, ds, path: Path, *, device=None,
                    progress: Callable[[int, int], None] | None = None) -> F.Features:
    """The features of ``module`` on ``ds``, from the cache at ``path`` when its key matches."""
    mc = module.mcfg
    all_rows = len(ds) <= F.ALL_ROWS_MAX and ds.render_every == 1  # else rendered rows only
    key = features_key(run_dir, ds, mc.frame_skip, module.segment, all_rows)
    if path.exists() and read_json(path.with_suffix(".json"), {}).get("key") == key:
        return F.load(path)
    t0 = time.perf_counter()
    feats = F.extract(module, ds, frame_skip=mc.frame_skip, segment=module.segment,
                      all_rows=all_rows, device=device, progress=progress)
    F.save(path, feats, {"key": key, "encode_s": round(time.perf_counter() - t0, 2),
                         "n_encoded": int(len(feats.z)), "n_segments": int(len(feats.ztilde))})
    return feats


def _split_mask(rows: np.ndarray, episode: np.ndarray, eps: np.ndarray) -> np.ndarray:
    return np.isin(episode[rows], eps)


def _names(ds, env: str, frame_skip: int) -> tuple[list[str], list[str]]:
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


def probe(pcfg: ProbeConfig, run_dir: Path, ds, out: Path, *, seed: int, features: Path,
          device=None, progress: Callable[[int, int], None] | None = None) -> pd.DataFrame:
    """Probe the encoder of the finished run ``run_dir`` on ``ds``: the tidy rows, with the
    probe settings; writes ``decode.png`` and ``decode.json`` into ``out``. The encoder runs on
    ``device`` (default: the CPU), ``progress(done, total)`` follows the encoding."""
    run_dir, out = Path(run_dir), Path(out)
    module = load_module(run_dir, device or "cpu")
    feats = ensure_features(module, run_dir, ds, Path(features), device=device,
                            progress=progress)
    t0 = time.perf_counter()
    train_eps, val_eps = ds.episode_split(pcfg.val_frac, seed=SPLIT_SEED)
    recs, probes = fit_and_score(feats, ds, ds.env, train_eps, val_eps, pcfg, seed)
    drawn = decode_strip(ds.env, ds, feats, probes["state"], val_eps, out / "decode.png")
    write_json(out / "decode.json", drawn)
    df = pd.DataFrame(recs)
    settings = {"epochs": pcfg.epochs, "hidden": pcfg.hidden, "lr": pcfg.lr,
                "batch_size": pcfg.batch_size, "val_frac": pcfg.val_frac,
                "frame_skip": feats.index.frame_skip, "segment": feats.index.segment,
                "all_rows": len(ds) <= F.ALL_ROWS_MAX, "n_val_episodes": len(val_eps),
                "n_train_episodes": len(train_eps), "checkpoint": str(run_dir),
                "dataset_hash": ds.content_hash, "wall_s": round(time.perf_counter() - t0, 2)}
    for k, v in settings.items():
        df[k] = v
    return df

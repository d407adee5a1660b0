"""What a dataset is made of: the numbers a user needs to judge it (issue: data provenance).

``dataset_provenance(states, probe, actions, episode, env)`` returns, for one dataset:

- ``policy`` (filled in by the caller) and, per action dimension, the mean, standard deviation
  and lag-1 autocorrelation within episodes (the anchors' PushT demonstrations: std ~0.2 per
  axis, strongly correlated in time; uniform random actions: std 0.58, no correlation);
- the motion of each object per ``goal_offset`` env steps (the evaluation's goal offset): for
  each motion group of the env (``MOTION``: PushT agent, block position and block angle; TwoRoom
  agent; Cube cube position and arm joints; Reacher joints) the mean and median displacement
  between rows ``goal_offset`` apart in the same episode, angles wrapped;
- ``already_solved_frac``: the fraction of evaluation starts (rows with at least
  ``goal_offset`` steps left) whose goal, the same episode's state ``goal_offset`` steps later,
  already holds at t = 0 under the env's own success test (le-wm issue 23: such starts inflate
  SR), measured on up to ``max_pairs`` starts drawn as the evaluation draws them.

Collection records the block for the default goal offset (25 steps) in the manifest; a report
on an evaluation with another ``eval.goal_offset`` reads ``provenance_for(folder, offset)``,
which computes the block for that offset once and keeps it beside the manifest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs import ENV_MOTION, make_env
from envs.files import read_json, write_json

Array = np.ndarray

MOTION: dict[str, tuple[tuple[str, tuple[int, ...], str, str], ...]] = {
    "pusht": (("agent", (0, 1), "linear", "px"), ("block", (2, 3), "linear", "px"),
              ("block_angle", (4,), "angle", "rad")),
    "tworoom": (("agent", (0, 1), "linear", "px"),),
    "cube": (("cube", (7, 8, 9), "linear", "m"), ("arm_joints", (0, 1, 2, 3, 4, 5), "angle", "rad")),
    "reacher": (("joints", (0, 1), "angle", "rad"),),
}
"""Per env: (name, probe-state indices, linear | angle, unit) of each object whose motion is
reported."""


def _wrap(x: Array) -> Array:
    return (x + np.pi) % (2 * np.pi) - np.pi


def action_stats(actions: Array, episode: Array, last: Array) -> dict[str, list[float]]:
    """Per-dimension mean, std and lag-1 autocorrelation (pairs within an episode)."""
    a = np.asarray(actions, np.float64)[~last]  # the last row of an episode has no action
    ep = np.asarray(episode)[~last]
    same = ep[1:] == ep[:-1]
    lag1 = []
    for i in range(a.shape[1]):
        x, y = a[1:, i][same], a[:-1, i][same]
        ok = len(x) > 2 and x.std() > 0 and y.std() > 0
        lag1.append(float(np.corrcoef(x, y)[0, 1]) if ok else float("nan"))
    return {"mean": a.mean(0).round(4).tolist(), "std": a.std(0).round(4).tolist(),
            "lag1_autocorr": np.round(lag1, 3).tolist()}


def motion_stats(probe: Array, episode: Array, env: str, offset: int) -> dict[str, dict]:
    """Mean and median displacement of each motion group between rows ``offset`` apart."""
    probe = np.asarray(probe, np.float64)
    out: dict[str, dict] = {}
    if len(probe) <= offset:
        return out
    same = episode[offset:] == episode[:-offset]
    for name, idx, kind, unit in MOTION.get(env) or ENV_MOTION.get(env, ()):
        d = probe[offset:, list(idx)] - probe[:-offset, list(idx)]
        if kind == "angle":
            d = _wrap(d)
        dist = np.linalg.norm(d, axis=1)[same]
        if dist.size:
            out[name] = {"mean": round(float(dist.mean()), 4),
                         "median": round(float(np.median(dist)), 4), "unit": unit}
    return out


def already_solved_fraction(env, states: Array, starts: Array, goal_offset: int) -> float:
    """Fraction of (start, start + goal_offset) pairs whose goal holds at the start."""
    hits = sum(env.success_between(states[r], states[r + goal_offset]) for r in starts)
    return hits / max(1, len(starts))


def dataset_provenance(env_name: str, states: Array, probe: Array, actions: Array,
                       episode: Array, *, goal_offset: int = 25, max_pairs: int = 2000,
                       seed: int = 0) -> dict:
    """The provenance block of one dataset (see the module docstring)."""
    episode = np.asarray(episode)
    n = len(episode)
    change = np.flatnonzero(np.diff(episode)) + 1
    ends = np.concatenate([change, [n]]) - 1
    last_of = np.repeat(ends, np.diff(np.concatenate([[0], change, [n]])))
    last = np.arange(n) == last_of
    rows = np.flatnonzero(np.arange(n) + goal_offset <= last_of)
    rng = np.random.default_rng(seed)
    starts = rng.choice(rows, size=min(max_pairs, len(rows)), replace=False) if len(rows) else rows
    env = make_env(env_name, resolution=16)
    try:
        solved = already_solved_fraction(env, states, starts, goal_offset)
    finally:
        env.close()
    return {
        "goal_offset": int(goal_offset),
        "actions": action_stats(actions, episode, last),
        "motion_per_goal_offset": motion_stats(probe, episode, env_name, goal_offset),
        "already_solved_frac": round(float(solved), 4),
        "already_solved_pairs": int(len(starts)),
    }


def provenance_for(folder: str | Path, goal_offset: int, manifest: dict | None = None) -> dict:
    """The provenance block of the dataset in ``folder`` for ``goal_offset``: the manifest's
    when it was computed for that offset, else computed from the data once and kept in
    ``provenance-o<offset>.json`` beside the manifest (empty if the folder has no manifest).
    ``manifest``: the folder's manifest, when the caller has read it already."""
    from envs.dataset import MANIFEST, TrajectoryDataset

    folder = Path(folder)
    m = manifest if manifest is not None else (read_json(folder / MANIFEST, {}) or {})
    prov = m.get("provenance") or {}
    if not m or prov.get("goal_offset") == goal_offset:
        return prov
    side = folder / f"provenance-o{int(goal_offset)}.json"
    kept = read_json(side, None)
    if isinstance(kept, dict) and kept.get("goal_offset") == goal_offset:
        return kept
    ds = TrajectoryDataset(folder, verify=False)
    out = {"policy": m.get("policy"), **dataset_provenance(
        m["env"], ds.state, ds.probe_state, ds.action, ds.episode, goal_offset=goal_offset)}
    del ds
    write_json(side, out)
    return out


def format_provenance(prov: dict) -> list[str]:
    """Human-readable lines (``harness collect`` prints them)."""
    a = prov.get("actions", {})
    lines = [
        f"policy: {prov.get('policy', '?')}",
        "actions: mean " + _vec(a.get("mean")) + "  std " + _vec(a.get("std"))
        + "  lag-1 autocorr " + _vec(a.get("lag1_autocorr")),
    ]
    motion = prov.get("motion_per_goal_offset", {})
    if motion:
        parts = [f"{k} {v['mean']:.3g} {v['unit']} (median {v['median']:.3g})"
                 for k, v in motion.items()]
        lines.append(f"motion per {prov.get('goal_offset')} steps: " + ", ".join(parts))
    if "already_solved_frac" in prov:
        lines.append(f"eval starts already solved at t=0: {100 * prov['already_solved_frac']:.1f}%"
                     f" of {prov.get('already_solved_pairs')}")
    return lines


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in (v or [])) + "]"

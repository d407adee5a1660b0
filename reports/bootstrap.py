"""Bootstrap intervals of the INTACT success rate: of one set of rows, of a difference, of a macro.

A replicate resamples at both levels the aggregate of :mod:`reports.aggregate` averages over:

1. **training seeds**, with replacement (the cluster level: a checkpoint is one draw of the
   training); with a single training seed this level is fixed and the interval is over episodes
   only (:attr:`Interval.episodes_only`, and its text says so);
2. **episodes**, with replacement within each (env, training seed, eval seed).

The replicate's SR is then aggregated as the table's is: mean over eval seeds per checkpoint,
mean over the resampled training seeds (a macro: mean over envs per training seed, only seeds
that have every env, then over the resampled seeds). The interval is the 2.5 and 97.5
percentiles of ``B`` replicates (default 2000).

Every draw comes from a generator seeded by ``seed`` and by what it resamples (the env, the
training seed, the eval seed and the episode ids; the set of training seeds), never by the
order of the calls, so an interval is the same whatever else is computed. The same key is the
same draw, which is what pairs a difference: two methods with the same training seeds get the
same seed draws, and on the same (env, training seed, eval seed) with the same episode ids
(the same starts and goals) the same episode draws. Where they do not share them, the two sides
are resampled independently. A training seed drawn twice in one replicate reuses that
replicate's episode draw (slightly wider intervals than fresh draws would give).

Needs numpy and pandas only.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
import pandas as pd

B = 2000
"""Replicates per interval."""
SEED = 0
"""The seed of every draw (with the key of what is drawn)."""
LEVEL = 0.95
"""Coverage of the percentile interval."""

_NAN = float("nan")


@dataclass(frozen=True)
class Interval:
    """A point estimate (the INTACT aggregate of all the rows, as in the tables) and its
    percentile interval, in SR points."""

    mean: float
    low: float
    high: float
    n_seeds: int = 0
    """Training seeds behind it (the fewer side of a difference)."""
    n_episodes: int = 0

    @property
    def measured(self) -> bool:
        return not any(math.isnan(x) for x in (self.mean, self.low, self.high))

    @property
    def episodes_only(self) -> bool:
        """One training seed: the interval is over episodes only."""
        return self.n_seeds == 1

    def text(self, signed: bool = False) -> str:
        """``"62.0 [48.5, 75.0]"`` (``"+12.0 [...]"`` with ``signed``), ``"-"`` if unmeasured."""
        if not self.measured:
            return "-"
        f = "{:+.1f}" if signed else "{:.1f}"
        return f"{f.format(self.mean)} [{self.low:.1f}, {self.high:.1f}]"


NOT_MEASURED = Interval(_NAN, _NAN, _NAN)


def _rng(seed: int, key: tuple) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(repr(key).encode())])


def _prepare(rows: pd.DataFrame | None, value: str = "success") -> pd.DataFrame:
    """The columns the resampling reads; rows of older results without ``env``, ``train_seed``,
    ``eval_seed`` or ``episode`` get one env, seed or eval seed, episodes in row order."""
    if rows is None or not len(rows) or value not in rows:
        return pd.DataFrame(columns=["env", "train_seed", "eval_seed", "episode", "x"])
    d = pd.DataFrame({"x": rows[value].astype(float).to_numpy()}, index=rows.index)
    for col, default in (("env", ""), ("train_seed", 0), ("eval_seed", 0)):
        d[col] = rows[col].to_numpy() if col in rows else default
    if "episode" in rows:
        d["episode"] = rows["episode"].to_numpy()
    else:
        d["episode"] = d.groupby(["env", "train_seed", "eval_seed"]).cumcount().to_numpy()
    return d[d["x"].notna()]


def _checkpoints(d: pd.DataFrame, b: int, seed: int) -> tuple[dict, dict]:
    """Per (env, training seed): the point SR (mean over eval seeds of their means, in %) and
    its ``b`` replicates with the episodes resampled."""
    point: dict[tuple, list[float]] = {}
    reps: dict[tuple, list[np.ndarray]] = {}
    for (env, ts, es), g in d.groupby(["env", "train_seed", "eval_seed"], sort=True):
        g = g.sort_values("episode", kind="stable")
        x = g["x"].to_numpy()
        key = ("episodes", str(env), _plain(ts), _plain(es),
               tuple(_plain(e) for e in g["episode"]))
        idx = _rng(seed, key).integers(0, len(x), size=(b, len(x)))
        point.setdefault((env, ts), []).append(100 * float(x.mean()))
        reps.setdefault((env, ts), []).append(100 * x[idx].mean(axis=1))
    return ({k: float(np.mean(v)) for k, v in point.items()},
            {k: np.mean(np.stack(v), axis=0) for k, v in reps.items()})


def _plain(v):
    """A key part that reprs the same for numpy and Python numbers."""
    return v.item() if isinstance(v, np.generic) else v


def _over_seeds(per_seed: dict, b: int, seed: int) -> tuple[float, np.ndarray]:
    """Point mean over training seeds and its replicates with the seeds resampled."""
    seeds = sorted(per_seed, key=repr)
    point = float(np.mean([per_seed[s][0] for s in seeds]))
    m = np.stack([per_seed[s][1] for s in seeds], axis=1)  # (b, seeds)
    if len(seeds) == 1:
        return point, m[:, 0]
    idx = _rng(seed, ("seeds", tuple(_plain(s) for s in seeds))).integers(
        0, len(seeds), size=(b, len(seeds)))
    return point, np.take_along_axis(m, idx, axis=1).mean(axis=1)


def _sr_reps(rows, b: int, seed: int, macro: bool = False):
    """(point, replicates, training seeds, episodes) of the SR of ``rows`` (one env unless
    ``macro``), or None when there are none."""
    d = _prepare(rows)
    if not len(d):
        return None
    point, reps = _checkpoints(d, b, seed)
    envs = sorted({e for e, _ in point}, key=repr)
    if not macro and len(envs) > 1:
        raise ValueError(f"rows of {len(envs)} envs ({', '.join(map(str, envs))}): give one "
                         "env's rows, or ask for the macro")
    per_seed: dict = {}
    for ts in sorted({t for _, t in point}, key=repr):
        if all((e, ts) in point for e in envs):  # a macro only over seeds with every env
            per_seed[ts] = (float(np.mean([point[(e, ts)] for e in envs])),
                            np.mean(np.stack([reps[(e, ts)] for e in envs]), axis=0))
    if not per_seed:
        return None
    p, r = _over_seeds(per_seed, b, seed)
    return p, r, len(per_seed), len(d)


def _interval(point: float, reps: np.ndarray, n_seeds: int, n_eps: int,
              level: float) -> Interval:
    lo, hi = np.percentile(reps, [50 * (1 - level), 50 * (1 + level)])
    return Interval(point, float(lo), float(hi), n_seeds, n_eps)


def sr_interval(rows: pd.DataFrame | None, b: int = B, seed: int = SEED, level: float = LEVEL,
                macro: bool = False) -> Interval:
    """The INTACT SR (%) of ``rows`` (one env's episodes of one method and setting; with
    ``macro``, several envs' and the SR is their macro) and its percentile interval."""
    got = _sr_reps(rows, b, seed, macro)
    return NOT_MEASURED if got is None else _interval(*got, level)


def diff_interval(a: pd.DataFrame | None, b_rows: pd.DataFrame | None, b: int = B,
                  seed: int = SEED, level: float = LEVEL, macro: bool = False) -> Interval:
    """SR(a) - SR(b_rows) in points and its percentile interval, paired where the two share
    training seeds and episodes (see the module docstring)."""
    x, y = _sr_reps(a, b, seed, macro), _sr_reps(b_rows, b, seed, macro)
    if x is None or y is None:
        return NOT_MEASURED
    return _interval(x[0] - y[0], x[1] - y[1], min(x[2], y[2]), x[3] + y[3], level)


def describe(b: int = B, seed: int = SEED, level: float = LEVEL) -> str:
    """The bootstrap in a sentence, for the report."""
    return (f"{100 * level:g} % percentile intervals from a bootstrap of {b} replicates "
            f"(seed {seed}): training seeds resampled with replacement, then episodes with "
            "replacement within each (training seed, eval seed); differences paired over the "
            "training seeds and episodes the two sides share. With a single training seed the "
            "interval is over episodes only.")

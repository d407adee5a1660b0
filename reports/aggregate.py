"""Aggregation of tidy episode rows, done once, here (DESIGN.md).

The INTACT protocol: SR per checkpoint = mean over eval seeds of the per-seed success rate; then
mean +- sample std across training seeds. The macro average is computed per training seed (mean
over envs) and then aggregated the same way. This module needs pandas only (no torch).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

ENV_ORDER = ["pusht", "cube", "reacher", "tworoom"]
"""Column order of the paper's Table 1."""
METHOD_ORDER = ["rwm", "gcidm", "lewm", "oracle", "oracle_gc", "random", "noop"]


def per_checkpoint(df: pd.DataFrame, keys=("env", "method"), value: str = "success",
                   hard_only: bool = False) -> pd.DataFrame:
    """SR (%) per (keys..., train_seed): mean over eval seeds of per-seed means."""
    d = df[df["hard"]] if hard_only else df
    keys = list(keys)
    per_seed = d.groupby(keys + ["train_seed", "eval_seed"])[value].mean().mul(100)
    return per_seed.groupby(keys + ["train_seed"]).mean().rename("sr").reset_index()


def mean_std(x) -> tuple[float, float, int]:
    """Mean and sample std (NaN for a single value) of the non-missing values, and their
    count; (NaN, NaN, 0) when there are none."""
    x = pd.Series(x, dtype=float).dropna()
    if not len(x):
        return np.nan, np.nan, 0
    return float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else np.nan, len(x)


def _mean_std_row(x: pd.Series) -> pd.Series:
    return pd.Series(dict(zip(("mean", "std", "n_seeds"), mean_std(x))))


def sr_table(df: pd.DataFrame, keys=("env", "method"), hard_only: bool = False,
             macro_over: str = "env") -> pd.DataFrame:
    """Long table: keys..., mean, std, n_seeds (SR in %), with macro rows (env = 'macro')."""
    ck = per_checkpoint(df, keys, hard_only=hard_only)
    out = ck.groupby(list(keys)).sr.apply(_mean_std_row).unstack().reset_index()
    others = [k for k in keys if k != macro_over]
    if macro_over in keys and len(ck):
        # macro per training seed, only over seeds that have every env
        n_env = ck[macro_over].nunique()
        grp = ck.groupby(others + ["train_seed"]).sr
        macro = grp.mean()[grp.count() == n_env].rename("sr").reset_index()
        if len(macro):
            m = macro.groupby(others).sr.apply(_mean_std_row).unstack().reset_index()
            m[macro_over] = "macro"
            out = pd.concat([out, m], ignore_index=True)
    return out


def fmt(mean: float, std: float) -> str:
    if np.isnan(mean):
        return "-"
    return f"{mean:.1f}" if np.isnan(std) else f"{mean:.1f} ± {std:.1f}"


def wide(long: pd.DataFrame, row: str = "method", col: str = "env") -> pd.DataFrame:
    """Formatted wide table: rows = methods, columns = envs (+ macro), cells 'mean ± std'."""
    long = long.copy()
    long["cell"] = [fmt(m, s) for m, s in zip(long["mean"], long["std"])]
    w = long.pivot(index=row, columns=col, values="cell")
    cols = [c for c in ENV_ORDER if c in w.columns] + [c for c in w.columns
                                                       if c not in ENV_ORDER and c != "macro"]
    if "macro" in w.columns:
        cols.append("macro")
    rows = [r for r in METHOD_ORDER if r in w.index] + [r for r in w.index
                                                        if r not in METHOD_ORDER]
    return w.loc[rows, cols].fillna("-")

"""The claims ledger: each of the paper's claims with this run's verdict and the numbers behind it.

``ledger(results)`` takes the tidy result tables of a run (``table1``, ``table3``, ``closeloop``
episodes; ``probes`` rows; any may be missing) and returns one :class:`Claim` per claim of the
paper, each ``holds``, ``fails`` or ``not measured``. The rules are fixed here, in the open:

- **RWM SR per env** (Table 1): holds if our RWM mean is at least the paper's minus 5 points.
- **RWM above LeWM** on Cube, Reacher and TwoRoom (Table 1: 100 / 97.9 / 99.7 against 74 / 86 /
  87): holds if RWM's mean SR is above LeWM's on every one of them.
- **RWM at least as good as GC-IDM** on the same envs (Table 1, direct methods): likewise.
- **L_int is what makes plans executable** (Table 3: every loss set with L_int reaches 95-96 %,
  enc+consist 39 %): holds if every loss set with L_int is at least 20 points above
  enc+consist.
- **More frequent replanning helps** (closed-loop interval: macro 98.3 % at h=5, 69.2 % at
  h=25): holds if the macro SR at h=5 is above the one at h=25.
- **RWM's probes are comparable to LeWM's** (state and action R^2 on the episode-split
  validation set): holds if, averaged over envs, RWM's R^2 is no more than 0.1 below LeWM's for
  both the state and the action probe.
- **RWM's planning is far cheaper than CEM's**: holds if the time a LeWM evaluation episode
  spends in its planner (column ``plan_s``) is at least 10x an RWM one's, on the envs both were
  evaluated on (rows without ``plan_s``: the episodes' wall time, which also holds the
  simulation and rendering both share, so that ratio understates the planners' own;
  ``harness bench plan`` measures the planners alone).

SR is the INTACT aggregate (mean over eval seeds per checkpoint, then mean across training
seeds) of :mod:`reports.aggregate`. This module needs pandas only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from reports import published
from reports.aggregate import sr_table

HOLDS, FAILS, NOT_MEASURED = "holds", "fails", "not measured"
PAPER_MARGIN = 5.0
"""Points below the paper's SR that still count as reproducing it."""
TABLE3_GAP = 20.0
"""Points every loss set with L_int must be above enc+consist."""
PROBE_MARGIN = 0.1
"""How much lower RWM's mean probe R^2 may be than LeWM's and still be comparable."""
SPEEDUP = 10.0
"""How many times cheaper an RWM evaluation episode must be than a LeWM one."""
ORDER_ENVS = ("cube", "reacher", "tworoom")


@dataclass(frozen=True)
class Claim:
    claim: str
    """The paper's claim, in a sentence."""
    paper: str
    """The paper's numbers behind it."""
    ours: str
    """This run's numbers."""
    verdict: str
    """holds, fails or not measured."""
    source: str
    """Where the claim is in the paper."""


def _sr(df: pd.DataFrame | None, keys: tuple[str, ...]) -> dict[tuple, float]:
    if df is None or not len(df):
        return {}
    long = sr_table(df, keys=keys)
    return {tuple(r[k] for k in keys): float(r["mean"]) for _, r in long.iterrows()}


def _f(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"


def rwm_per_env(table1: pd.DataFrame | None) -> list[Claim]:
    sr = _sr(table1, ("env", "method"))
    row = next(r for r in published.TABLE1 if r.key == "rwm")
    out = []
    for env, val in row.values.items():
        ours = sr.get((env, "rwm"))
        if ours is None or val is None:
            verdict = NOT_MEASURED
        else:
            verdict = HOLDS if ours >= val.mean - PAPER_MARGIN else FAILS
        out.append(Claim(f"RWM reaches the paper's SR on {env} (within {PAPER_MARGIN:g} points)",
                         f"{val}", _f(ours), verdict, published.SOURCE_TABLE1))
    return out


def above(table1: pd.DataFrame | None, other: str, label: str) -> Claim:
    sr = _sr(table1, ("env", "method"))
    paper_rwm = next(r for r in published.TABLE1 if r.key == "rwm").values
    paper_other = next(r for r in published.TABLE1 if r.key == other).values
    pairs = [(e, sr.get((e, "rwm")), sr.get((e, other))) for e in ORDER_ENVS]
    measured = [(e, a, b) for e, a, b in pairs if a is not None and b is not None]
    if len(measured) < len(ORDER_ENVS):
        verdict = NOT_MEASURED
    else:
        verdict = HOLDS if all(a > b for _, a, b in measured) else FAILS
    paper = ", ".join(f"{e} {paper_rwm[e].mean:g} vs {paper_other[e].mean:g}" for e in ORDER_ENVS)
    ours = ", ".join(f"{e} {_f(a)} vs {_f(b)}" for e, a, b in pairs)
    return Claim(f"RWM is above {label} on Cube, Reacher and TwoRoom", paper, ours, verdict,
                 published.SOURCE_TABLE1)


def _rwm_rows(d: pd.DataFrame | None) -> pd.DataFrame | None:
    """RWM's rows (an ablation's folder also holds the oracle trained with each setting)."""
    if d is None or not len(d) or "method" not in d:
        return d
    return d[d["method"] == "rwm"]


def table3_order(table3: pd.DataFrame | None) -> Claim:
    table3 = _rwm_rows(table3)
    d = table3[table3["env"] == "pusht"] if table3 is not None and len(table3) else None
    sr = {k[0]: v for k, v in _sr(d, ("tag",)).items()}
    paper = ", ".join(f"{k} {v}" for k, v in published.TABLE3.items())
    ours = ", ".join(f"{k} {_f(v)}" for k, v in sr.items()) or "-"
    with_int = sorted(set(d.loc[d["loss_int"].astype(bool), "tag"])) if d is not None and \
        "loss_int" in d else []
    without = sorted(set(d.loc[~d["loss_int"].astype(bool), "tag"])) if with_int else []
    if "enc+consist" not in without or not with_int:
        verdict = NOT_MEASURED
    else:
        gap = min(sr[k] for k in with_int) - sr["enc+consist"]
        verdict = HOLDS if gap >= TABLE3_GAP else FAILS
        ours += f" (smallest gap {gap:.1f} points)"
    return Claim(f"Every loss set with L_int is at least {TABLE3_GAP:g} points above "
                 "enc+consist on PushT (L_int makes the path executable)", paper, ours, verdict,
                 published.SOURCE_TABLE3)


def closeloop_order(closeloop: pd.DataFrame | None) -> Claim:
    sr = _sr(_rwm_rows(closeloop), ("env", "h"))
    h5, h25 = sr.get(("macro", 5)), sr.get(("macro", 25))
    paper = f"macro h=5 {published.CLOSELOOP_MACRO[5]}, h=25 {published.CLOSELOOP_MACRO[25]}"
    verdict = NOT_MEASURED if h5 is None or h25 is None else (HOLDS if h5 > h25 else FAILS)
    return Claim("Macro SR falls from h=5 to h=25 (replanning corrects execution errors)", paper,
                 f"macro h=5 {_f(h5)}, h=25 {_f(h25)}", verdict, published.SOURCE_CLOSELOOP)


def probes_comparable(probes: pd.DataFrame | None) -> Claim:
    source = f"{published.PAPER}, Sec. 'Can RWM learn informative representations ...'"
    paper = "broadly comparable state and action R^2 (RWM lower on TwoRoom state)"
    if probes is None or not len(probes):
        return Claim("RWM's frozen-encoder probes are comparable to LeWM's", paper, "-",
                     NOT_MEASURED, source)
    d = probes[(probes["split"] == "val") & (probes["eval_on"].isin(["z", "z_z"]))]
    r2 = d.groupby(["probe", "method", "env"])["r2"].mean().groupby(["probe", "method"]).mean()
    parts, ok = [], []
    for probe in ("state", "action"):
        a, b = r2.get((probe, "rwm")), r2.get((probe, "lewm"))
        if a is None or b is None:
            ok.append(None)
            continue
        parts.append(f"{probe} R^2 RWM {a:.2f} vs LeWM {b:.2f}")
        ok.append(a >= b - PROBE_MARGIN)
    verdict = NOT_MEASURED if None in ok else (HOLDS if all(ok) else FAILS)
    return Claim("RWM's frozen-encoder probes are comparable to LeWM's (mean over envs, "
                 f"within {PROBE_MARGIN:g})", paper, "; ".join(parts) or "-", verdict, source)


def planning_cost(table1: pd.DataFrame | None) -> Claim:
    claim = (f"RWM's plan is far cheaper than LeWM's CEM (its planning time per evaluation "
             f"episode at least {SPEEDUP:g}x smaller)")
    paper = "no rollout, no search: one encoder call and one IDM batch per replan"
    if table1 is None or not len(table1):
        return Claim(claim, paper, "-", NOT_MEASURED, published.PAPER)
    # the time inside the planner (rows of older evaluations have only the episode's wall
    # time, which also holds the simulation and rendering that both methods share)
    d = table1[table1["method"].isin(["rwm", "lewm"])]
    timed = d[d["plan_s"].notna()] if "plan_s" in d else d.iloc[:0]
    col = "plan_s" if set(timed["method"]) == {"rwm", "lewm"} else "wall_s"
    d = timed if col == "plan_s" else d
    if col not in d:
        return Claim(claim, paper, "-", NOT_MEASURED, published.PAPER)
    envs = sorted(set(d.loc[d.method == "rwm", "env"]) & set(d.loc[d.method == "lewm", "env"]))
    if not envs:
        return Claim(claim, paper, "-", NOT_MEASURED, published.PAPER)
    w = d[d.env.isin(envs)].groupby("method")[col].mean()  # the same envs for both
    ratio = w["lewm"] / max(w["rwm"], 1e-9)
    what = "planning" if col == "plan_s" else "wall time (with the simulation)"
    ours = (f"{1000 * w['rwm']:.1f} ms (RWM) vs {1000 * w['lewm']:.0f} ms (LeWM) of {what} "
            f"per episode, {ratio:.0f}x")
    return Claim(claim, paper, ours, HOLDS if ratio >= SPEEDUP else FAILS, published.PAPER)


def ledger(results: dict[str, pd.DataFrame | None]) -> list[Claim]:
    """Every claim with its verdict; ``results`` maps experiment names to their tables."""
    t1 = results.get("table1")
    return [
        *rwm_per_env(t1),
        above(t1, "lewm", "LeWM (CEM)"),
        above(t1, "gcidm", "GC-IDM"),
        table3_order(results.get("table3")),
        closeloop_order(results.get("closeloop")),
        probes_comparable(results.get("probes")),
        planning_cost(t1),
    ]


def summary(claims: list[Claim]) -> str:
    """``"3 of 10 claims hold, 5 fail, 2 not measured"``."""
    n = {v: sum(c.verdict == v for c in claims) for v in (HOLDS, FAILS, NOT_MEASURED)}
    return (f"{n[HOLDS]} of {len(claims)} claims hold, {n[FAILS]} fail, "
            f"{n[NOT_MEASURED]} not measured")

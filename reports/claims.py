"""The claims ledger: each of the paper's claims with this run's verdict and the numbers behind it.

``ledger(results)`` takes the tidy result tables of one track of a run (``table1``, ``table3``,
``closeloop`` episodes; ``probes`` rows; any may be missing) and returns one :class:`Claim` per
claim of the paper, each with a 95 % interval and a verdict: ``holds`` if the whole interval is
on the holding side of the rule's threshold, ``fails`` if the whole interval is on the failing
side, ``inconclusive`` if it straddles the threshold, ``not measured`` without the rows. The
intervals are the percentile intervals of a bootstrap (:mod:`reports.bootstrap`, B = 2000
replicates, seeded): training seeds resampled with replacement, then episodes within each
(training seed, eval seed); a difference of two SRs is paired over what its sides share (the
same env, training seeds and episodes). With a single training seed the interval is over
episodes only, and the claim's interval text says so. The rules are fixed here, in the open:

- **RWM SR per env** (Table 1): holds if RWM's SR is at least the paper's minus 5 points
  (interval: of RWM's SR).
- **RWM above LeWM** on Cube, Reacher and TwoRoom (Table 1: 100 / 97.9 / 99.7 against 74 / 86 /
  87): holds if RWM's SR minus LeWM's is above 0 on every one of them (interval: of the
  difference, per env; holds if every one is entirely above 0, fails if any is entirely below,
  inconclusive otherwise).
- **RWM at least as good as GC-IDM** on the same envs (Table 1, direct methods): likewise.
- **L_int is what makes plans executable** (Table 3: every loss set with L_int reaches 95-96 %,
  enc+consist 39 %): holds if every loss set with L_int is at least 20 points above
  enc+consist on PushT (intervals: of each difference; holds if all are entirely at or above
  20, fails if any is entirely below).
- **More frequent replanning helps** (closed-loop interval: macro 98.3 % at h=5, 69.2 % at
  h=25): holds if the macro SR at h=5 is above the one at h=25 (interval: of the difference of
  the macro SRs, over the envs both were evaluated on).
- **RWM's probes are comparable to LeWM's** (state and action R^2 on the episode-split
  validation set): holds if, averaged over envs, RWM's R^2 is no more than 0.1 below LeWM's for
  both the state and the action probe. No interval (no episodes to resample): holds or fails
  on the means.
- **RWM's planning is far cheaper than CEM's**: holds if the time a LeWM evaluation episode
  spends in its planner (column ``plan_s``) is at least 10x an RWM one's, on the envs both were
  evaluated on (rows without ``plan_s``: the episodes' wall time, which also holds the
  simulation and rendering both share, so that ratio understates the planners' own;
  ``harness bench plan`` measures the planners alone). No interval (a ratio of timings, whose
  spread is the machine's, not the episodes'): holds or fails on the means.

SR is the INTACT aggregate (mean over eval seeds per checkpoint, then mean across training
seeds) of :mod:`reports.aggregate`. This module needs pandas and numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from reports import bootstrap, published
from reports.aggregate import sr_table
from reports.bootstrap import Interval, diff_interval, sr_interval

HOLDS, FAILS, INCONCLUSIVE, NOT_MEASURED = "holds", "fails", "inconclusive", "not measured"
VERDICTS = (HOLDS, FAILS, INCONCLUSIVE, NOT_MEASURED)
PAPER_MARGIN = 5.0
"""Points below the paper's SR that still count as reproducing it."""
TABLE3_GAP = 20.0
"""Points every loss set with L_int must be above enc+consist."""
PROBE_MARGIN = 0.1
"""How much lower RWM's mean probe R^2 may be than LeWM's and still be comparable."""
SPEEDUP = 10.0
"""How many times cheaper an RWM evaluation episode must be than a LeWM one."""
ORDER_ENVS = ("cube", "reacher", "tworoom")
NO_EPISODES = "no interval (no episodes to resample)"


@dataclass(frozen=True)
class Claim:
    claim: str
    """The paper's claim, in a sentence."""
    paper: str
    """The paper's numbers behind it."""
    ours: str
    """This run's numbers."""
    verdict: str
    """holds, fails, inconclusive or not measured."""
    source: str
    """Where the claim is in the paper."""
    interval: tuple[float, float] | None = None
    """The 95 % interval (low, high) that decides the verdict (of a claim over several envs or
    loss sets: the one that fails, else the one with the lowest low); None without one."""
    interval_text: str = NO_EPISODES
    """Every interval behind the verdict, as text, and what it resamples."""


def _sr(df: pd.DataFrame | None, keys: tuple[str, ...]) -> dict[tuple, float]:
    if df is None or not len(df):
        return {}
    long = sr_table(df, keys=keys)
    return {tuple(r[k] for k in keys): float(r["mean"]) for _, r in long.iterrows()}


def _f(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"


def _rows(df: pd.DataFrame | None, **eq) -> pd.DataFrame | None:
    if df is None or not len(df) or any(k not in df for k in eq):
        return None
    m = pd.Series(True, index=df.index)
    for k, v in eq.items():
        m &= df[k] == v
    return df[m]


def verdict(iv: Interval, threshold: float, strict: bool = False) -> str:
    """holds if the whole interval is on the holding side (above ``threshold``, or at or above
    it unless ``strict``), fails if the whole interval is below it, inconclusive otherwise."""
    if not iv.measured:
        return NOT_MEASURED
    if iv.low > threshold or (not strict and iv.low >= threshold):
        return HOLDS
    return FAILS if iv.high < threshold else INCONCLUSIVE


def verdict_all(ivs: dict[str, Interval], threshold: float, strict: bool = False
                ) -> tuple[str, Interval | None]:
    """One verdict over several intervals (holds if every one holds, fails if any fails,
    inconclusive otherwise, not measured if any is) and the interval that decides it."""
    vs = {k: verdict(iv, threshold, strict) for k, iv in ivs.items()}
    if not ivs or NOT_MEASURED in vs.values():
        return NOT_MEASURED, None
    if FAILS in vs.values():
        return FAILS, min((iv for k, iv in ivs.items() if vs[k] == FAILS), key=lambda x: x.high)
    low = min(ivs.values(), key=lambda x: x.low)
    return (HOLDS if all(v == HOLDS for v in vs.values()) else INCONCLUSIVE), low


def _span(iv: Interval | None) -> tuple[float, float] | None:
    return None if iv is None or not iv.measured else (iv.low, iv.high)


def _iv_text(parts: list[tuple[str, Interval]], signed: bool = False) -> str:
    """``"cube +10.0 [2.0, 18.0], reacher ..."`` and, with one training seed, that the
    intervals are over episodes only."""
    got = [(k, iv) for k, iv in parts if iv.measured]
    if not got:
        return "-"
    text = ", ".join(f"{k} {iv.text(signed)}".strip() for k, iv in got)
    if any(iv.episodes_only for _, iv in got):
        text += "; over episodes only (1 training seed)"
    return text


def rwm_per_env(table1: pd.DataFrame | None, b: int = bootstrap.B) -> list[Claim]:
    row = next(r for r in published.TABLE1 if r.key == "rwm")
    out = []
    for env, val in row.values.items():
        iv = sr_interval(_rows(table1, env=env, method="rwm"), b)
        if val is None:
            v = NOT_MEASURED
        else:
            v = verdict(iv, val.mean - PAPER_MARGIN)
        ours = iv.mean if iv.measured else None
        out.append(Claim(f"RWM reaches the paper's SR on {env} (within {PAPER_MARGIN:g} points)",
                         f"{val}", _f(ours), v, published.SOURCE_TABLE1, _span(iv),
                         _iv_text([("", iv)])))
    return out


def above(table1: pd.DataFrame | None, other: str, label: str, b: int = bootstrap.B) -> Claim:
    sr = _sr(table1, ("env", "method"))
    paper_rwm = next(r for r in published.TABLE1 if r.key == "rwm").values
    paper_other = next(r for r in published.TABLE1 if r.key == other).values
    pairs = [(e, sr.get((e, "rwm")), sr.get((e, other))) for e in ORDER_ENVS]
    diffs = {e: diff_interval(_rows(table1, env=e, method="rwm"),
                              _rows(table1, env=e, method=other), b) for e in ORDER_ENVS}
    v, decide = verdict_all(diffs, 0.0, strict=True)
    paper = ", ".join(f"{e} {paper_rwm[e].mean:g} vs {paper_other[e].mean:g}" for e in ORDER_ENVS)
    ours = ", ".join(f"{e} {_f(a)} vs {_f(b_)}" for e, a, b_ in pairs)
    return Claim(f"RWM is above {label} on Cube, Reacher and TwoRoom", paper, ours, v,
                 published.SOURCE_TABLE1, _span(decide),
                 "RWM minus " + label.split(" ")[0] + ": " + _iv_text(list(diffs.items()), True))


def _rwm_rows(d: pd.DataFrame | None) -> pd.DataFrame | None:
    """RWM's rows (an ablation's folder also holds the oracle trained with each setting)."""
    if d is None or not len(d) or "method" not in d:
        return d
    return d[d["method"] == "rwm"]


def table3_order(table3: pd.DataFrame | None, b: int = bootstrap.B) -> Claim:
    table3 = _rwm_rows(table3)
    d = table3[table3["env"] == "pusht"] if table3 is not None and len(table3) else None
    sr = {k[0]: v for k, v in _sr(d, ("tag",)).items()}
    paper = ", ".join(f"{k} {v}" for k, v in published.TABLE3.items())
    ours = ", ".join(f"{k} {_f(v)}" for k, v in sr.items()) or "-"
    with_int = sorted(set(d.loc[d["loss_int"].astype(bool), "tag"])) if d is not None and \
        "loss_int" in d else []
    without = sorted(set(d.loc[~d["loss_int"].astype(bool), "tag"])) if with_int else []
    span, text = None, NO_EPISODES
    if "enc+consist" not in without or not with_int:
        v = NOT_MEASURED
        text = "-"
    else:
        gap = min(sr[k] for k in with_int) - sr["enc+consist"]
        base = _rows(d, tag="enc+consist")
        gaps = {k: diff_interval(_rows(d, tag=k), base, b) for k in with_int}
        v, decide = verdict_all(gaps, TABLE3_GAP)
        span = _span(decide)
        ours += f" (smallest gap {gap:.1f} points)"
        text = "minus enc+consist: " + _iv_text(list(gaps.items()), True)
    return Claim(f"Every loss set with L_int is at least {TABLE3_GAP:g} points above "
                 "enc+consist on PushT (L_int makes the path executable)", paper, ours, v,
                 published.SOURCE_TABLE3, span, text)


def closeloop_order(closeloop: pd.DataFrame | None, b: int = bootstrap.B) -> Claim:
    rwm = _rwm_rows(closeloop)
    sr = _sr(rwm, ("env", "h"))
    h5, h25 = sr.get(("macro", 5)), sr.get(("macro", 25))
    paper = f"macro h=5 {published.CLOSELOOP_MACRO[5]}, h=25 {published.CLOSELOOP_MACRO[25]}"
    a, z = _rows(rwm, h=5), _rows(rwm, h=25)
    if a is not None and z is not None:  # the macro of each over the envs both were run on
        envs = set(a["env"]) & set(z["env"])
        a, z = a[a["env"].isin(envs)], z[z["env"].isin(envs)]
    iv = diff_interval(a, z, b, macro=True)
    v = NOT_MEASURED if h5 is None or h25 is None else verdict(iv, 0.0, strict=True)
    return Claim("Macro SR falls from h=5 to h=25 (replanning corrects execution errors)", paper,
                 f"macro h=5 {_f(h5)}, h=25 {_f(h25)}", v, published.SOURCE_CLOSELOOP,
                 _span(iv), _iv_text([("h=5 minus h=25", iv)], True))


def probes_comparable(probes: pd.DataFrame | None) -> Claim:
    source = f"{published.PAPER}, Sec. 'Can RWM learn informative representations ...'"
    paper = "broadly comparable state and action R^2 (RWM lower on TwoRoom state)"
    if probes is None or not len(probes):
        return Claim("RWM's frozen-encoder probes are comparable to LeWM's", paper, "-",
                     NOT_MEASURED, source, None, "-")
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
    v = NOT_MEASURED if None in ok else (HOLDS if all(ok) else FAILS)
    return Claim("RWM's frozen-encoder probes are comparable to LeWM's (mean over envs, "
                 f"within {PROBE_MARGIN:g})", paper, "; ".join(parts) or "-", v, source, None,
                 "no interval (R^2 per probe and training seed, no episodes to resample); "
                 "the verdict is on the means")


def planning_cost(table1: pd.DataFrame | None) -> Claim:
    claim = (f"RWM's plan is far cheaper than LeWM's CEM (its planning time per evaluation "
             f"episode at least {SPEEDUP:g}x smaller)")
    paper = "no rollout, no search: one encoder call and one IDM batch per replan"
    if table1 is None or not len(table1):
        return Claim(claim, paper, "-", NOT_MEASURED, published.PAPER, None, "-")
    # the time inside the planner (rows of older evaluations have only the episode's wall
    # time, which also holds the simulation and rendering that both methods share)
    d = table1[table1["method"].isin(["rwm", "lewm"])]
    timed = d[d["plan_s"].notna()] if "plan_s" in d else d.iloc[:0]
    col = "plan_s" if set(timed["method"]) == {"rwm", "lewm"} else "wall_s"
    d = timed if col == "plan_s" else d
    if col not in d:
        return Claim(claim, paper, "-", NOT_MEASURED, published.PAPER, None, "-")
    envs = sorted(set(d.loc[d.method == "rwm", "env"]) & set(d.loc[d.method == "lewm", "env"]))
    if not envs:
        return Claim(claim, paper, "-", NOT_MEASURED, published.PAPER, None, "-")
    w = d[d.env.isin(envs)].groupby("method")[col].mean()  # the same envs for both
    ratio = w["lewm"] / max(w["rwm"], 1e-9)
    what = "planning" if col == "plan_s" else "wall time (with the simulation)"
    ours = (f"{1000 * w['rwm']:.1f} ms (RWM) vs {1000 * w['lewm']:.0f} ms (LeWM) of {what} "
            f"per episode, {ratio:.0f}x")
    return Claim(claim, paper, ours, HOLDS if ratio >= SPEEDUP else FAILS, published.PAPER,
                 None, "no interval (a ratio of timings: their spread is the machine's, not "
                 "the episodes'); the verdict is on the means")


def ledger(results: dict[str, pd.DataFrame | None], b: int = bootstrap.B) -> list[Claim]:
    """Every claim with its interval and verdict; ``results`` maps experiment names to their
    tables (one track: the pixel presets' or the state preset's)."""
    t1 = results.get("table1")
    return [
        *rwm_per_env(t1, b),
        above(t1, "lewm", "LeWM (CEM)", b),
        above(t1, "gcidm", "GC-IDM", b),
        table3_order(results.get("table3"), b),
        closeloop_order(results.get("closeloop"), b),
        probes_comparable(results.get("probes")),
        planning_cost(t1),
    ]


def summary(claims: list[Claim]) -> str:
    """``"3 of 10 claims hold, 4 fail, 1 inconclusive, 2 not measured"``."""
    n = {v: sum(c.verdict == v for c in claims) for v in VERDICTS}
    return (f"{n[HOLDS]} of {len(claims)} claims hold, {n[FAILS]} fail, "
            f"{n[INCONCLUSIVE]} inconclusive, {n[NOT_MEASURED]} not measured")

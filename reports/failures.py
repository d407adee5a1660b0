"""Why episodes fail: which part of the success test a failed episode misses, and whether the
agent disturbed what was already in place.

Each evaluation row carries, for every part of its env's success test (``GoalEnv.SUCCESS_PARTS``),
``err_<part>``: the part's error at the episode's end (at success, or at the end of the budget),
and ``err0_<part>``: its error at the start, before any action. From those rows:

- :func:`failure_table`: per (env, method) and part, the failed episodes, the share of them that
  end outside the part's tolerance, and their median final error;
- :func:`disturbed`: per (env, method) and group of parts already within tolerance at the start
  (PushT's block pose on its easy goals), the share of episodes that end with it outside;
- :func:`summary`: one sentence per (env, method) naming the part that fails most;
- :func:`html`: the three as one HTML fragment (a table with a caption and the sentences).

The tolerances come from :data:`TOLERANCES`, a copy of the envs' ``SUCCESS_PARTS`` (reports never
import envs; ``tests/test_failures.py`` checks the copy), or from the ``tolerances`` argument.
Rows of an env with no tolerances, or without ``err_`` values (older results), are left out.
This module needs pandas and numpy only.
"""

from __future__ import annotations

import html as _html
import math

import numpy as np
import pandas as pd

from reports.aggregate import ENV_ORDER, METHOD_ORDER
from reports.tables import env_label, method_label

Tolerances = dict[str, dict[str, float]]

TOLERANCES: Tolerances = {
    "pusht": {"pos": 20.0, "agent": 20.0, "block": 20.0, "angle": math.pi / 9},
    "cube": {"cube": 0.04},
    "reacher": {"shoulder": 0.05, "wrist": 0.05, "max_joint": 0.05},
    "tworoom": {"dist": 16.0},
}
"""env -> part -> tolerance, in the env's units: a copy of each env's ``SUCCESS_PARTS``."""
RULE: dict[str, tuple[str, ...]] = {
    "pusht": ("pos", "angle"),
    "cube": ("cube",),
    "reacher": ("shoulder", "wrist"),
    "tworoom": ("dist",),
}
"""env -> the parts its success test is made of (``SUCCESS_RULE``); the other parts are
informative. An env missing here counts every part as a rule part."""
INCLUSIVE: dict[str, bool] = {"pusht": False, "cube": True, "reacher": False, "tworoom": False}
"""env -> whether a part is within at ``err <= tol`` (True) or ``err < tol`` (``SUCCESS_INCLUSIVE``;
absent: False)."""
UNITS: dict[str, dict[str, str]] = {
    "pusht": {"pos": "px", "agent": "px", "block": "px", "angle": "rad"},
    "cube": {"cube": "m"},
    "reacher": {"shoulder": "rad", "wrist": "rad", "max_joint": "rad"},
    "tworoom": {"dist": "px"},
}
PART_LABEL: dict[str, dict[str, str]] = {
    "pusht": {"pos": "the agent and block position", "agent": "the agent position",
              "block": "the block position", "angle": "the block angle"},
    "cube": {"cube": "the cube position"},
    "reacher": {"shoulder": "the shoulder", "wrist": "the wrist", "max_joint": "some joint"},
    "tworoom": {"dist": "the goal position"},
}
BREAKDOWN: dict[str, dict[str, tuple[str, ...]]] = {"pusht": {"pos": ("block", "agent")}}
"""env -> rule part -> the informative parts that break it down (quoted after it in
:func:`summary`)."""
GROUPS: dict[str, dict[str, tuple[str, ...]]] = {"pusht": {"block_pose": ("block", "angle")}}
"""env -> group name -> parts: groups of parts checked together by :func:`disturbed`, beside
every part on its own. PushT's ``block_pose`` is the block in place (position and angle), the
complement of its hard goals."""
EASY: dict[str, str] = {"pusht": "block_pose", "cube": "cube", "reacher": "max_joint",
                        "tworoom": "dist"}
"""env -> the group :func:`summary` quotes for "already in place" goals (for PushT and Cube these
are exactly the goals that are not hard)."""
GROUP_LABEL: dict[str, dict[str, str]] = {
    "pusht": {"block_pose": "the block already in place"},
    "cube": {"cube": "the cube already in place"},
    "reacher": {"max_joint": "the arm already in place"},
    "tworoom": {"dist": "the agent already at the goal"},
}
KEYS = ("env", "method")


# --- helpers -------------------------------------------------------------------------------------
def _within(err: pd.Series, tol: float, inclusive: bool) -> pd.Series:
    """Whether each error is within ``tol`` (NaN never is)."""
    e = pd.to_numeric(err, errors="coerce").astype(float)
    return (e <= tol) if inclusive else (e < tol)


def _parts(env: str, df: pd.DataFrame, tolerances: Tolerances, prefix: str = "err_") -> list[str]:
    """The parts of ``env`` (tolerance order) that ``df`` has ``<prefix><part>`` values for."""
    return [p for p in tolerances.get(env, {})
            if f"{prefix}{p}" in df and df[f"{prefix}{p}"].notna().any()]


def _with_errors(d: pd.DataFrame, parts: list[str]) -> pd.DataFrame:
    """The rows of ``d`` with some final error (rows of older results, concatenated with new
    ones, have none and are left out)."""
    return d[d[[f"err_{p}" for p in parts]].notna().any(axis=1)]


def _rule(env: str, tolerances: Tolerances, rule) -> tuple[str, ...]:
    rule = RULE if rule is None else rule
    return tuple(rule.get(env, tuple(tolerances.get(env, {}))))


def _inclusive(env: str, inclusive) -> bool:
    return bool((INCLUSIVE if inclusive is None else inclusive).get(env, False))


def _order(df: pd.DataFrame, keys) -> pd.DataFrame:
    """Rows sorted by env and method in the tables' order, then by the other keys."""
    if df.empty:
        return df.reset_index(drop=True)
    rank = {"env": {e: i for i, e in enumerate(ENV_ORDER)},
            "method": {m: i for i, m in enumerate(METHOD_ORDER)}}
    sort = []
    for k in keys:
        if k in rank:
            df[f"_{k}_rank"] = df[k].map(rank[k]).fillna(len(rank[k]))
            sort += [f"_{k}_rank", k]
        else:
            sort.append(k)
    df = df.sort_values(sort + ["_pos"], kind="stable")
    return df.drop(columns=[c for c in df if c.startswith("_")]).reset_index(drop=True)


def _groups(df: pd.DataFrame, keys):
    keys = list(keys)
    for k, g in df.groupby(keys, sort=False, dropna=False):
        yield dict(zip(keys, k if isinstance(k, tuple) else (k,))), g


# --- tables --------------------------------------------------------------------------------------
def failure_table(df: pd.DataFrame, tolerances: Tolerances | None = None, keys=KEYS,
                  rule: dict[str, tuple[str, ...]] | None = None,
                  inclusive: dict[str, bool] | None = None) -> pd.DataFrame:
    """One row per (``keys``..., part): ``episodes``, ``failures`` (episodes not successful),
    ``part``, ``rule`` (a term of the success test, else informative), ``tol``, ``missed`` (failed
    episodes ending outside the part's tolerance), ``miss_share`` (``missed / failures``),
    ``only_share`` (for a rule part: the share of failures where it is the only rule part
    outside; NaN for informative parts), ``median_err`` (median final error of the failures).
    Shares and medians are NaN without failures; shares of rule parts may sum past 1 (a failure
    can miss several parts)."""
    tolerances = TOLERANCES if tolerances is None else tolerances
    out = []
    for env, d in df.groupby("env", sort=False):
        parts = _parts(env, d, tolerances)
        if not parts:
            continue
        incl, rparts = _inclusive(env, inclusive), _rule(env, tolerances, rule)
        for k, g in _groups(_with_errors(d, parts), keys):
            failed = ~g["success"].astype(bool)
            n_fail = int(failed.sum())
            outside = {p: ~_within(g[f"err_{p}"], tolerances[env][p], incl) for p in parts}
            n_rule_out = sum(outside[p].astype(int) for p in rparts if p in outside)
            for i, p in enumerate(parts):
                missed = int((outside[p] & failed).sum())
                is_rule = p in rparts
                only = int((outside[p] & failed & (n_rule_out == 1)).sum())
                errs = pd.to_numeric(g.loc[failed, f"err_{p}"], errors="coerce").dropna()
                out.append({**k, "part": p, "rule": is_rule, "tol": float(tolerances[env][p]),
                            "episodes": len(g), "failures": n_fail, "missed": missed,
                            "miss_share": missed / n_fail if n_fail else np.nan,
                            "only_share": only / n_fail if n_fail and is_rule else np.nan,
                            "median_err": float(errs.median()) if len(errs) else np.nan,
                            "_pos": i})
    cols = [*keys, "part", "rule", "tol", "episodes", "failures", "missed", "miss_share",
            "only_share", "median_err"]
    return _order(pd.DataFrame(out, columns=[*cols, "_pos"]), keys)


def disturbed(df: pd.DataFrame, tolerances: Tolerances | None = None, keys=KEYS,
              groups: dict[str, dict[str, tuple[str, ...]]] | None = None,
              inclusive: dict[str, bool] | None = None) -> pd.DataFrame:
    """One row per (``keys``..., group): a group is each part on its own and each group of
    ``groups`` (default :data:`GROUPS`). ``parts`` (``+``-joined), ``episodes``, ``in_place``
    (episodes whose every part of the group is within tolerance at the start), ``disturbed``
    (of those, the episodes ending with some part of the group outside), ``share``
    (``disturbed / in_place``, NaN when none was in place). Needs ``err0_`` and ``err_`` columns."""
    tolerances = TOLERANCES if tolerances is None else tolerances
    groups = GROUPS if groups is None else groups
    out = []
    for env, d in df.groupby("env", sort=False):
        parts = [p for p in _parts(env, d, tolerances) if f"err0_{p}" in d]
        if not parts:
            continue
        incl, tol = _inclusive(env, inclusive), tolerances[env]
        named = {p: (p,) for p in parts}
        named.update({n: ps for n, ps in groups.get(env, {}).items() if set(ps) <= set(parts)})
        for k, g in _groups(_with_errors(d, parts), keys):
            for i, (name, ps) in enumerate(named.items()):
                at_start = np.logical_and.reduce([_within(g[f"err0_{p}"], tol[p], incl)
                                                  for p in ps])
                left = np.logical_or.reduce([~_within(g[f"err_{p}"], tol[p], incl) for p in ps])
                n_in, n_dis = int(at_start.sum()), int((at_start & left).sum())
                out.append({**k, "group": name, "parts": "+".join(ps), "episodes": len(g),
                            "in_place": n_in, "disturbed": n_dis,
                            "share": n_dis / n_in if n_in else np.nan, "_pos": i})
    cols = [*keys, "group", "parts", "episodes", "in_place", "disturbed", "share"]
    return _order(pd.DataFrame(out, columns=[*cols, "_pos"]), keys)


def _pct(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.0f} %"


def _num(x: float) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def summary(df: pd.DataFrame, tolerances: Tolerances | None = None, keys=KEYS,
            rule: dict[str, tuple[str, ...]] | None = None,
            inclusive: dict[str, bool] | None = None) -> pd.DataFrame:
    """One row per (``keys``...): ``episodes``, ``failures``, ``top_part`` (the rule part the most
    failures end outside of; ties: the first in the env's part order), ``top_share``,
    ``easy_group`` (:data:`EASY`), ``easy_in_place``, ``easy_share`` (the share of those
    disturbed) and ``text``, e.g. "PushT, RWM: 62 % of 40 failures miss the block angle; 30 % of
    10 goals with the block already in place disturbed"."""
    tolerances = TOLERANCES if tolerances is None else tolerances
    ft = failure_table(df, tolerances, keys, rule, inclusive)
    dis = disturbed(df, tolerances, keys, inclusive=inclusive)
    keys = list(keys)
    out = []
    for k, g in _groups(ft, keys) if not ft.empty else ():
        env = k["env"]
        labels = PART_LABEL.get(env, {})
        n, n_fail = int(g["episodes"].iloc[0]), int(g["failures"].iloc[0])
        head = ", ".join(str(x) for x in [env_label(env), method_label(k["method"])]
                         + [k[c] for c in keys if c not in ("env", "method")])
        r = g[g["rule"]]
        row = {**k, "episodes": n, "failures": n_fail, "top_part": None, "top_share": np.nan,
               "easy_group": EASY.get(env), "easy_in_place": 0, "easy_share": np.nan}
        if n_fail and len(r):
            top = r.loc[r["miss_share"].idxmax()]
            row.update(top_part=top["part"], top_share=float(top["miss_share"]))
            text = (f"{head}: {_pct(top['miss_share'])} of {n_fail} failures miss "
                    f"{labels.get(top['part'], top['part'])}")
            sub = [p for p in BREAKDOWN.get(env, {}).get(top["part"], ()) if p in set(g["part"])]
            if sub:
                share = g.set_index("part")["miss_share"]
                text += " (" + ", ".join(f"{labels.get(p, p)} alone: {_pct(share[p])}"
                                         for p in sub) + ")"
        else:
            text = f"{head}: no failures in {n} episode{'' if n == 1 else 's'}"
        easy = EASY.get(env)
        if easy is not None and not dis.empty:
            sel = dis[(dis["group"] == easy)
                      & np.logical_and.reduce([dis[c] == k[c] for c in keys])]
            if len(sel):
                n_in = int(sel["in_place"].iloc[0])
                row.update(easy_in_place=n_in, easy_share=float(sel["share"].iloc[0]))
                what = GROUP_LABEL.get(env, {}).get(easy, f"{easy} in place")
                if n_in:
                    text += f"; {_pct(row['easy_share'])} of {n_in} goals with {what} disturbed"
        row["text"] = text
        out.append(row)
    cols = [*keys, "episodes", "failures", "top_part", "top_share", "easy_group",
            "easy_in_place", "easy_share", "text"]
    return pd.DataFrame(out, columns=cols)


def html(df: pd.DataFrame, tolerances: Tolerances | None = None, keys=KEYS,
         caption: str | None = None) -> str:
    """An HTML fragment: a ``<table class="results" id="table-failures">`` with a caption, one
    row per (``keys``...), and the :func:`summary` sentences as a list of notes; ``""`` when
    ``df`` has no rows with ``err_`` columns for a known env."""
    tolerances = TOLERANCES if tolerances is None else tolerances
    ft = failure_table(df, tolerances, keys)
    if ft.empty:
        return ""
    dis = disturbed(df, tolerances, keys)
    summ = summary(df, tolerances, keys)
    keys = list(keys)
    e = _html.escape
    caption = caption or (
        "Why episodes fail. Misses: for each part of the success test (informative parts in "
        "italics), the share of failed episodes ending outside its tolerance, with their median "
        "final error. Disturbed: of the episodes whose part (or group) was already within "
        "tolerance at the start, the share ending outside it (groups never in place: left out).")
    extra = [c for c in keys if c not in ("env", "method")]
    head = ["Env", "Method", *extra, "Episodes", "Failures", "Misses (median final error)",
            "Disturbed (of those in place at the start)"]
    head_al = ["l", "l", *("l" for _ in extra), "r", "r", "l", "l"]
    rows = []
    for k, g in _groups(ft, keys):
        env = k["env"]
        units = UNITS.get(env, {})
        misses = []
        for _, r in g.iterrows():
            unit = units.get(r["part"], "")
            cell = (f"{e(r['part'])} {_pct(r['miss_share'])} "
                    f"({_num(r['median_err'])}{' ' + e(unit) if unit else ''}; "
                    f"tol {_num(r['tol'])})")
            misses.append(cell if r["rule"] else f"<i>{cell}</i>")
        dsel = dis[np.logical_and.reduce([dis[c] == k[c] for c in keys])] if not dis.empty \
            else dis
        dcells = [f"{e(r['parts'])} {_pct(r['share'])} of {int(r['in_place'])}"
                  for _, r in dsel.iterrows() if r["in_place"]]
        cells = [e(env_label(env)), e(method_label(k["method"])), *(e(str(k[c])) for c in extra),
                 str(int(g["episodes"].iloc[0])), str(int(g["failures"].iloc[0])),
                 " &middot; ".join(misses), " &middot; ".join(dcells) or "n/a"]
        rows.append("<tr>" + "".join(f'<td class="{a}">{c}</td>' for a, c in zip(head_al, cells))
                    + "</tr>")
    out = ['<table class="results" id="table-failures">', f"<caption>{e(caption)}</caption>",
           "<thead><tr>" + "".join(f'<th class="{a}">{e(h)}</th>' for h, a in zip(head, head_al))
           + "</tr></thead>",
           "<tbody>", *rows, "</tbody>", "</table>"]
    if len(summ):
        out.append('<ul class="notes">' + "".join(f"<li>{e(t)}</li>" for t in summ["text"])
                   + "</ul>")
    return "\n".join(out)

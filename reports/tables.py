"""Table builders: tidy result rows in, Markdown / LaTeX (booktabs) / HTML strings out.

Each table is first built as a :class:`Table` (a title, column headers, and blocks of rows; a
block is ``measured``, ``reference`` or ``published``), then rendered by :func:`reports.render.render`. The
builders are pure functions of DataFrames, so golden-text tests pin their output. Published
numbers always sit in their own block (Table 1) or their own, labelled column (Table 3, closed
loop): they are never mixed into our measured rows.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from reports import published as pub
from reports.aggregate import ENV_ORDER, METHOD_ORDER, fmt, mean_std, sr_table
from reports.render import Block, Table, render

ENV_LABEL = {"pusht": "PushT", "cube": "Cube", "reacher": "Reacher", "tworoom": "TwoRoom",
             "macro": "Macro"}
METHOD_LABEL = {"rwm": "RWM", "lewm": "LeWM (CEM)", "gcidm": "GC-IDM",
                "oracle": "state oracle", "oracle_gc": "GC state oracle",
                "random": "random actions", "noop": "no-op", "external": "external policy"}
METHOD_INFERENCE = {"rwm": "Representation plan + IDM", "lewm": "CEM", "gcidm":
                    "Goal-conditioned IDM", "oracle": "RWM plan + IDM on the true state",
                    "oracle_gc": "GC policy on the true state",
                    "random": "uniform random actions", "noop": "zero action"}
LEARNED = ("rwm", "gcidm", "lewm")
CEILING = ("oracle", "oracle_gc")
"""Rows that bound what the data and the planner allow: the state oracle (RWM's planner and IDM
on the true state) and, in the state track, the GC policy on the true state (the GC-IDM head
over the state oracle's fixed latent)."""
REFERENCE = ("random", "noop")
EXTERNAL = ("external",)
"""The row of an outside policy (``harness eval --policy``)."""
LOSS_TERMS = ("loss_int", "loss_enc", "loss_consist")
"""The row columns of Table 3's loss switches (written by the runner from each cell's config)."""




# --- helpers -------------------------------------------------------------------------------------
def env_label(e: str) -> str:
    return ENV_LABEL.get(e, str(e))


def method_label(m: str) -> str:
    return METHOD_LABEL.get(m, str(m))


def method_inference(m: str, df: pd.DataFrame | None = None) -> str:
    """A method's Inference cell: the built-in one's, else where its rows come from (a plug-in
    package's method, or an outside policy evaluated by ``harness eval --policy``)."""
    if m in METHOD_INFERENCE:
        return METHOD_INFERENCE[m]
    if df is None or not len(df) or "method" not in df:
        return ""
    rows = df[df["method"] == m]
    if "external_policy" in rows and rows["external_policy"].notna().any():
        return f"external policy {rows['external_policy'].dropna().iloc[0]}"
    if "plugin" in rows and rows["plugin"].notna().any():
        return f"plug-in {rows['plugin'].dropna().iloc[0]}"
    return ""


def envs_in(df: pd.DataFrame) -> list[str]:
    present = list(pd.unique(df["env"])) if "env" in df else []
    return [e for e in ENV_ORDER if e in present] + sorted(e for e in present
                                                          if e not in ENV_ORDER)


def _cells(long: pd.DataFrame, index: str, index_value, envs: list[str]) -> list[str]:
    sub = long[long[index] == index_value].set_index("env")
    out = []
    for e in envs + ["macro"]:
        if e in sub.index:
            r = sub.loc[e]
            out.append(fmt(float(r["mean"]), float(r["std"])))
        else:
            out.append("-")
    return out


def _seeds(df: pd.DataFrame, **eq) -> str:
    d = df
    for k, val in eq.items():
        d = d[d[k] == val]
    return str(d["train_seed"].nunique()) if len(d) else "0"


def _episodes(df: pd.DataFrame, **eq) -> str:
    d = df
    for k, val in eq.items():
        d = d[d[k] == val]
    return str(len(d))


def cell_keys(df: pd.DataFrame) -> list[str]:
    """The columns that identify one evaluated cell (a checkpoint under one config)."""
    keys = ["env", "method", "train_seed"]
    for k in ("tag", "h"):
        if k in df and df[k].nunique() > 1:
            keys.append(k)
    return keys


def _protocol_note(df: pd.DataFrame) -> str:
    parts = []
    for col in ("preset", "goal_offset", "budget", "start_split", "h"):
        if col in df and len(df) and not (col == "h" and df[col].nunique() > 1):
            vals = sorted(map(str, pd.unique(df[col])))
            parts.append(f"{col}={'/'.join(vals)}")
    if {"env", "method", "train_seed", "eval_seed"} <= set(df.columns) and len(df):
        n = df.groupby(cell_keys(df) + ["eval_seed"]).size()
        lo, hi = int(n.min()), int(n.max())
        parts.append(f"episodes/eval-seed={lo}" + (f"-{hi}" if hi != lo else ""))
        parts.append("eval_seeds=" + ",".join(map(str, sorted(pd.unique(df["eval_seed"])))))
    return "Protocol: " + " ".join(parts) + "; success at any step within the budget."


AGG_NOTE = ("Measured SR (%): mean over eval seeds within each training seed, then mean ± sample "
            "std across training seeds (no std with one seed); macro = mean over envs per "
            "training seed, only for seeds that have every env.")


def sr_long(df: pd.DataFrame, keys=("env", "method"), hard_only: bool = False,
            macro_over: str = "env") -> pd.DataFrame:
    """``aggregate.sr_table``, with its columns kept when no row qualifies (no hard goals)."""
    d = df[df["hard"].astype(bool)] if hard_only and len(df) else df
    if not len(d):
        return pd.DataFrame(columns=[*keys, "mean", "std", "n_seeds"])
    return sr_table(df, keys=keys, hard_only=hard_only, macro_over=macro_over)


# --- Table 1 -------------------------------------------------------------------------------------
def _ceiling_title(members: list[str], label: str) -> str:
    if members == ["oracle"]:
        return f"Ceiling: RWM's planner and IDM on the true state, measured ({label})"
    return f"Ceilings: the true state as the latent, measured ({label})"


def table1_spec(df: pd.DataFrame, with_published: bool = True,
                floors: pd.DataFrame | None = None, floors_from: str = "") -> Table:
    """Table 1: our rows (all goals, hard goals), the ceilings (the state oracles), the floors
    random/no-op, then the paper's. ``floors``: rows of another results folder (``floors_from``)
    whose random/no-op rows stand in for floors these rows lack (the state track's Table 1
    borrows the pixel track's: the floors use no observation), on the envs measured here."""
    measured = envs_in(df) if len(df) else []
    envs = list(ENV_ORDER) + [e for e in measured if e not in ENV_ORDER]
    cols = ["Method", "Inference"] + [env_label(e) for e in envs] + ["Macro", "Seeds"]
    blocks: list[Block] = []
    borrowed = None
    if len(df) and floors is not None and len(floors) and "method" in floors and "env" in floors \
            and not set(REFERENCE) & set(df["method"]):
        borrowed = floors[floors["method"].isin(REFERENCE) & floors["env"].isin(measured)]
        borrowed = borrowed if len(borrowed) else None
    if len(df):
        present = list(pd.unique(df["method"]))
        order = [m for m in METHOD_ORDER if m in present] + sorted(
            m for m in present if m not in METHOD_ORDER)
        splits = [("all goals", False)] + ([("hard goals", True)] if "hard" in df else [])
        for label, hard in splits:
            d = df[df["hard"].astype(bool)] if hard else df
            if not len(d):
                continue
            long = sr_long(df, hard_only=hard)
            groups = [("measured", [m for m in order if m not in REFERENCE + CEILING
                                    + EXTERNAL],
                       f"Ours, measured ({label})", long, d),
                      ("measured", [m for m in order if m in EXTERNAL],
                       f"External policies, evaluated here, not trained here ({label})", long,
                       d),
                      ("reference", [m for m in order if m in CEILING],
                       _ceiling_title([m for m in order if m in CEILING], label), long, d),
                      ("reference", [m for m in order if m in REFERENCE],
                       f"Reference floors, measured ({label})", long, d)]
            if borrowed is not None and (not hard or "hard" in borrowed):
                bd = borrowed[borrowed["hard"].astype(bool)] if hard else borrowed
                groups[-1] = ("reference", [m for m in REFERENCE if m in set(bd["method"])],
                              f"Reference floors, measured in {floors_from or 'another run'} "
                              f"(they use no observation) ({label})",
                              sr_long(borrowed, hard_only=hard), bd)
            for kind, members, title, lg, dd in groups:
                rows = [[method_label(m), method_inference(m, df)]
                        + _cells(lg, "method", m, envs) + [_seeds(dd, method=m)]
                        for m in members]
                if rows:
                    blocks.append(Block(title, rows, kind))
    if with_published:
        rows = []
        for r in pub.TABLE1:
            cells = [str(r.values[e]) if r.values.get(e) is not None else "-" for e in envs]
            rows.append([r.method, r.inference] + cells
                        + [str(r.macro) if r.macro is not None else "-", "-"])
        blocks.append(Block(f"Published: {pub.SOURCE_TABLE1}; not our measurements", rows,
                            "published"))
    notes = [AGG_NOTE, _protocol_note(df)] if len(df) else []
    if len(df) and set(measured) != set(ENV_ORDER):
        notes.append("Our macro averages only the envs measured here ("
                     + ", ".join(env_label(e) for e in measured) + "); the published macro "
                     "averages the paper's four.")
    if len(df):
        notes.append("Hard goals: goals that need the object moved (PushT, Cube), the other "
                     "room (TwoRoom) or a real joint move (Reacher), as flagged by the env.")
    notes += [f"Published block: {pub.TABLE1_NOTE} † = {pub._DAGGER}."]
    return Table("table1", "Table 1: success rate (%) on the continuous-control benchmarks",
                 cols, blocks, notes, "ll" + "r" * (len(envs) + 2))


# --- Table 3 -------------------------------------------------------------------------------------
def tag_order(tags) -> list[str]:
    """Loss-set tags in the paper's Table 3 order, then any others."""
    tags = [t for t in tags if isinstance(t, str)]
    return [t for t in pub.TABLE3 if t in tags] + sorted(t for t in tags if t not in pub.TABLE3)


def _loss_flags(df: pd.DataFrame, tag: str) -> list[str]:
    """The L_int / L_enc / L_consist marks of a tag, from its rows' loss columns."""
    rows = df[df["tag"] == tag] if len(df) and "tag" in df else df.iloc[:0]
    if not len(rows) or not set(LOSS_TERMS) <= set(rows.columns):
        return ["?", "?", "?"]
    return ["✓" if bool(rows[c].iloc[0]) else "" for c in LOSS_TERMS]


def table3_spec(df: pd.DataFrame) -> Table:
    """Table 3: SR by loss set (``tag``), our columns per env and method (RWM, then the state
    oracle trained with the same loss set where it ran), then the paper's PushT column."""
    envs = envs_in(df)
    present = list(pd.unique(df["method"])) if len(df) and "method" in df else ["rwm"]
    methods = [m for m in METHOD_ORDER if m in present] + sorted(
        m for m in present if m not in METHOD_ORDER)
    multi = len(methods) > 1
    cols = ["Loss set", "L_int", "L_enc", "L_consist"]
    for m in methods:
        for e in envs:
            who = f"{method_label(m)} " if multi else ""
            cols += [f"{who}{env_label(e)} SR", f"{who}{env_label(e)} hard"]
    cols += ["Seeds", "PushT SR (published)"]
    tags = tag_order(pd.unique(df["tag"])) if len(df) else list(pub.TABLE3)
    longs = {}
    if len(df):
        for hard in (False, True):
            longs[hard] = sr_long(df, keys=("method", "tag", "env"), hard_only=hard,
                                  macro_over="none") if (not hard or "hard" in df) else None
    rows = []
    for t in tags:
        row = [t] + _loss_flags(df, t)
        for m in methods:
            for e in envs:
                for hard in (False, True):
                    lg = longs[hard]
                    if lg is None:
                        row.append("-")
                        continue
                    hit = lg[(lg["method"] == m) & (lg["tag"] == t) & (lg["env"] == e)]
                    row.append(fmt(float(hit["mean"].iloc[0]), float(hit["std"].iloc[0]))
                               if len(hit) else "-")
        row.append(_seeds(df[df["method"] == methods[0]], tag=t) if len(df) else "0")
        p = pub.TABLE3.get(t)
        row.append(str(p) if p is not None else "-")
        rows.append(row)
    notes = [AGG_NOTE.split(";")[0] + ".", _protocol_note(df)] if len(df) else []
    if "oracle" in methods:
        notes.append("State oracle: RWM's planner and IDM with the true probe state as the "
                     "latent, its IDM trained with the same loss set (L_consist has nothing to "
                     "train there); the gap to RWM is what the representation costs.")
    notes.append(f"Published column: {pub.SOURCE_TABLE3} (training seed 3072); not our "
                 "measurements.")
    return Table("table3", "Table 3: component ablation of the RWM objective", cols,
                 [Block("Ours, measured (published values in the last column)", rows)], notes,
                 "l" + "c" * 3 + "r" * (len(cols) - 4))


# --- closed-loop interval ------------------------------------------------------------------------
def closeloop_spec(df: pd.DataFrame) -> Table:
    """SR per env and macro for each closed-loop interval h, with the paper's macro column."""
    envs = envs_in(df)
    multi = len(df) and "method" in df and df["method"].nunique() > 1
    cols = (["Method"] if multi else []) + ["h"] + [env_label(e) for e in envs] + [
        "Macro", "Seeds", "Macro (published)"]
    rows = []
    if len(df):
        methods = [m for m in METHOD_ORDER if m in set(df["method"])] + sorted(
            m for m in set(df["method"]) if m not in METHOD_ORDER)
        for m in methods:
            d = df[df["method"] == m]
            long = sr_long(d, keys=("env", "h"), macro_over="env")
            for h in sorted(int(x) for x in pd.unique(d["h"])):
                p = pub.CLOSELOOP_MACRO.get(h) if m == "rwm" else None
                rows.append(([method_label(m)] if multi else []) + [str(h)]
                            + _cells(long, "h", h, envs) + [_seeds(d, h=h)]
                            + [str(p) if p is not None else "-"])
    else:
        for h in sorted(pub.CLOSELOOP_MACRO):
            rows.append([str(h), "-", "-", str(pub.CLOSELOOP_MACRO[h])])
    notes = [AGG_NOTE, _protocol_note(df)] if len(df) else []
    if len(df) and set(envs) != set(ENV_ORDER):
        notes.append("Our macro averages only the envs measured here ("
                     + ", ".join(env_label(e) for e in envs) + "); the published macro "
                     "averages the paper's four.")
    notes.append(f"Published column: {pub.SOURCE_CLOSELOOP}; the paper gives the macro SR at "
                 "h=5 and h=25 only; not our measurements.")
    return Table("closeloop", "Closed-loop interval: SR (%) against the replanning interval h",
                 cols, [Block("Ours, measured (published values in the last column)", rows)],
                 notes)


# --- probes --------------------------------------------------------------------------------------
PROBE_EVAL_LABEL = {"z": "z", "z_tilde": "z~", "z_z": "(z_t, z_t+1)",
                    "z_ztilde": "(z_t, z~_t+1)", "ztilde_ztilde": "(z~_t, z~_t+1)"}
PROBE_EVAL_ORDER = ["z", "z_tilde", "z_z", "z_ztilde", "ztilde_ztilde"]


def probe_spec(probes: pd.DataFrame, split: str = "val") -> Table:
    """R^2 of the state and action probes per env: rows (method, probe, evaluated on)."""
    d = probes[probes["split"] == split] if len(probes) else probes
    envs = envs_in(d)
    cols = ["Encoder", "Probe", "Evaluated on"] + [env_label(e) for e in envs] + ["Seeds"]
    rows = []
    if len(d):
        for m in [x for x in ("lewm", "rwm") if x in set(d["method"])] + sorted(
                set(d["method"]) - {"lewm", "rwm"}):
            for probe in [p for p in ("state", "action") if p in set(d["probe"])]:
                sub = d[(d["method"] == m) & (d["probe"] == probe)]
                ons = [o for o in PROBE_EVAL_ORDER if o in set(sub["eval_on"])] + sorted(
                    set(sub["eval_on"]) - set(PROBE_EVAL_ORDER))
                for on in ons:
                    s = sub[sub["eval_on"] == on]
                    row = [method_label(m).split(" ")[0], probe, PROBE_EVAL_LABEL.get(on, on)]
                    for e in envs:
                        x = s[s["env"] == e]["r2"].astype(float)
                        row.append(_r2(x))
                    row.append(str(s["train_seed"].nunique()) if "train_seed" in s else "-")
                    rows.append(row)
    notes = [f"R^2 on the {'episode-split validation' if split == 'val' else split} set, mean ± "
             "std across training seeds; probes are trained on z (state) or (z_t, z_t+1) "
             "(action) only.",
             f"The paper reports these as figures; its text gives a state-probe R^2 of "
             f"{pub.STATE_PROBE_R2_ENC['without L_enc']} without and "
             f"{pub.STATE_PROBE_R2_ENC['with L_enc']} with L_enc ({pub.SOURCE_PROBES})."]
    return Table("probes", "Probes: R^2 of frozen-encoder state and action probes", cols,
                 [Block("Ours, measured", rows)], notes, "lll" + "r" * (len(envs) + 1))


def _r2(x: pd.Series) -> str:
    m, s, n = mean_std(x)
    if not n:
        return "-"
    return f"{m:.3f}" if np.isnan(s) else f"{m:.3f} ± {s:.3f}"


# --- other experiments ---------------------------------------------------------------------------
SCALING_AXES = {"max_steps": ("train", "training steps", "Training steps"),
                "episodes": ("data", "episodes", "Episodes")}
"""A scaling experiment's axis (its rows' column) -> (config section, axis label, column)."""


def scaling_axis(meta: dict) -> str:
    """The axis a scaling results folder varies, from its tags' overrides (``meta["tags"]``):
    ``episodes`` (``data.episodes=N``) or ``max_steps`` (``train.max_steps=N``, the default)."""
    keys = {o.split("=", 1)[0].split(".", 1)[-1] for over in (meta.get("tags") or {}).values()
            for o in over}
    return next((a for a in SCALING_AXES if a in keys), "max_steps")


def scaling_models(meta: dict, axis: str = "max_steps") -> dict:
    """(env, method, axis value) -> the model facts of a scaling results folder's cells."""
    out = {}
    section = SCALING_AXES[axis][0]
    for c in (meta.get("cells") or {}).values():
        value = ((c.get("config") or {}).get(section) or {}).get(axis)
        if c.get("model") and value is not None:
            out[(c["env"], c["method"], int(value))] = c["model"]
    return out



def tagged_spec(df: pd.DataFrame, name: str = "results") -> Table:
    """SR per (method, tag) and env: the table of an experiment without a builder of its own."""
    envs = envs_in(df)
    cols = ["Method", "Tag"] + [env_label(e) for e in envs] + ["Macro", "Seeds"]
    rows = []
    if len(df):
        d = df.assign(tag=df["tag"] if "tag" in df else "")
        long = sr_long(d, keys=("method", "tag", "env"))
        methods = [m for m in METHOD_ORDER if m in set(d["method"])] + sorted(
            set(d["method"]) - set(METHOD_ORDER))
        for m in methods:
            for t in pd.unique(d[d["method"] == m]["tag"]):
                sub = long[(long["method"] == m) & (long["tag"] == t)]
                rows.append([method_label(m), str(t)] + _cells(sub, "tag", t, envs)
                            + [_seeds(d, method=m, tag=t)])
    return Table(name, f"{name}: success rate (%)", cols, [Block("Ours, measured", rows)],
                 [AGG_NOTE, _protocol_note(df)] if len(df) else [], "ll" + "r" * (len(envs) + 2))


def scaling_spec(df: pd.DataFrame, models: dict | None = None, axis: str = "max_steps"
                 ) -> Table:
    """SR against the training budget (``axis="max_steps"``) or the data (``"episodes"``, the
    same step budget) per env: RWM beside the state oracle, with each point's validation action
    R^2 (encoded pairs / constructed paths) and the paper's RWM value. ``models`` maps (env,
    method, axis value) to the model's validation metrics (the results folder's
    ``meta.json``)."""
    envs = envs_in(df)
    models = models or {}
    _, what, head = SCALING_AXES[axis]
    cols = ["Env", head, "RWM SR", "RWM hard", "Oracle SR", "RWM val R² enc / int",
            "Oracle val R² enc / int", "RWM train s", "RWM SR (published)"]
    rows = []
    if len(df) and axis in df:
        long = sr_long(df, keys=("env", "method", axis), macro_over="none")
        hard = sr_long(df, keys=("env", "method", axis), hard_only=True,
                       macro_over="none") if "hard" in df else long.iloc[:0]
        paper = next((r for r in pub.TABLE1 if r.key == "rwm"), None)

        def cell(lg, e, m, n):
            hit = lg[(lg["env"] == e) & (lg["method"] == m) & (lg[axis] == n)]
            return fmt(float(hit["mean"].iloc[0]), float(hit["std"].iloc[0])) if len(hit) else "-"

        def r2(e, m, n):
            v = models.get((e, m, int(n)), {})
            a, b = v.get("val/r2_enc"), v.get("val/r2_int")
            return "-" if a is None else f"{a:.2f} / {b:.2f}"

        for e in envs:
            for n in sorted(int(x) for x in pd.unique(df[df["env"] == e][axis])):
                wall = models.get((e, "rwm", n), {}).get("wall_s")
                pv = paper.values.get(e) if paper else None
                rows.append([env_label(e), str(n), cell(long, e, "rwm", n),
                             cell(hard, e, "rwm", n), cell(long, e, "oracle", n),
                             r2(e, "rwm", n), r2(e, "oracle", n),
                             "-" if wall is None else f"{wall:.0f}",
                             str(pv) if pv is not None else "-"])
    notes = [AGG_NOTE.split(";")[0] + ".", _protocol_note(df)] if len(df) else []
    notes.append(("Every point is a model trained from scratch with that many optimiser steps "
                  "(its own warmup and cosine schedule) on the same dataset; " if axis ==
                  "max_steps" else "Every point is a model trained from scratch with the same "
                  "optimiser steps on a dataset of that many episodes (the larger datasets "
                  "extend the smaller ones: episode e is seeded by (seed, e)); ")
                 + "R² of the IDM's action blocks on the validation split, from encoded "
                 "neighbours (enc) and along the constructed path (int). Wall times were "
                 "measured on whatever machine ran them, possibly shared.")
    name = "scaling" if axis == "max_steps" else "scaling_data"
    return Table(name, f"Scaling: SR against {what}, RWM and the state oracle",
                 cols, [Block("Ours, measured (the paper's RWM value in the last column)", rows)],
                 notes, "lr" + "r" * (len(cols) - 2))


# --- Table 2: LIBERO-Goal ------------------------------------------------------------------------
LIBERO_LABEL = {"rwm_libero": ("RWM", "delta predictor + IDM, proprio fusion, task id"),
                "bc_libero": ("BC", "action head on the same encoder, task id")}
LIBERO_BOUNDS = {"random": ("random actions", "floor: uniform in [-1, 1]^7"),
                 "noop": ("no-op", "floor: the zero action"),
                 "scripted": ("scripted expert", "ceiling: the demonstrator, without noise")}
"""Table 2's untrained rows (``models.methods.LIBERO_REFERENCES``), measured under the same
protocol: what no learning reaches and what the demonstrator itself reaches."""


def libero_tasks(meta: dict) -> int:
    """How many task columns Table 2 has: LIBERO-Goal's tasks as the published rows give them,
    and at least every task the run evaluated (``protocol["eval.tasks"]``)."""
    evaluated = (meta.get("protocol") or {}).get("eval.tasks") or []
    return max([len(r.tasks) for r in pub.TABLE2] + [max(evaluated, default=-1) + 1])


def _frac(m: float, s: float) -> str:
    if np.isnan(m):
        return "-"
    return f"{m:.2f}" if np.isnan(s) else f"{m:.2f} ± {s:.2f}"


def table2_spec(df: pd.DataFrame, meta: dict | None = None, with_published: bool = True
                ) -> Table:
    """Table 2: per-task SR (fractions, T0..T9) and the mean of our rows, the scripted
    demonstrations' success per task, then the paper's rows in their own block. While the data
    are scripted and the evaluation reduced (``meta["comparability"]``), the title says so."""
    meta = meta or {}
    n_tasks = libero_tasks(meta)
    tasks = [f"T{i}" for i in range(n_tasks)]
    cols = ["Method", "Inference"] + tasks + ["Mean", "Seeds"]
    blocks: list[Block] = []
    if len(df):
        per = (df.groupby(["method", "train_seed", "task"])["success"].mean()
               .astype(float).reset_index())
        present = list(pd.unique(df["method"]))
        learned = [m for m in LIBERO_LABEL if m in present] + sorted(
            m for m in present if m not in LIBERO_LABEL and m not in LIBERO_BOUNDS)
        bounds = [m for m in LIBERO_BOUNDS if m in present]

        def row(m: str, label: str, how: str) -> list[str]:
            d = per[per["method"] == m]
            cells = []
            for i in range(n_tasks):
                x = d[d["task"] == i]["success"]
                mu, sd, _ = mean_std(x) if len(x) else (np.nan, np.nan, 0)
                cells.append(_frac(mu, sd))
            means = d.groupby("train_seed")["success"].mean()  # mean over the evaluated tasks
            mu, sd, _ = mean_std(means)
            return [label, how] + cells + [_frac(mu, sd), str(d["train_seed"].nunique())]

        if learned:
            blocks.append(Block("Ours, measured (SR per task, mean ± std across training "
                                "seeds)", [row(m, *LIBERO_LABEL.get(m, (m, ""))) for m in learned]))
        if bounds:
            blocks.append(Block("Floors and ceiling, measured under the same protocol",
                                [row(m, *LIBERO_BOUNDS[m]) for m in bounds], "reference"))
    demos = meta.get("demo_success") or []
    if demos:
        by = {int(f["task"]): f for f in demos}
        cells = [f"{by[i]['succeeded']}/{by[i]['attempts']}" if i in by else "-"
                 for i in range(n_tasks)]
        total = sum(f["succeeded"] for f in demos)
        blocks.append(Block("Training data: scripted demonstrations kept / attempted per task",
                            [["scripted policy", "waypoints from object poses, with noise"]
                             + cells + [str(total), "-"]], "reference"))
    if with_published:
        rows = [[r.method + (" (external)" if r.external else ""), r.size]
                + [str(x) for x in r.tasks] + [str(r.mean), "3" if r.key else "-"]
                for r in pub.TABLE2]
        blocks.append(Block(f"Published: {pub.SOURCE_TABLE2}; not our measurements", rows,
                            "published"))
    title = "Table 2: per-task success rate on LIBERO-Goal"
    label = meta.get("comparability")
    if label:
        title += f" ({label})"
    notes = []
    proto = meta.get("protocol") or {}
    if proto:
        notes.append("Protocol: " + "; ".join(
            f"{k.split('.', 1)[-1]}={v}" for k, v in proto.items() if k != "train_seeds") + ".")
    if len(df):
        n = df.groupby(["method", "train_seed", "task"]).size()
        notes.append(f"Episodes per (method, training seed, task): {int(n.min())}"
                     + (f"-{int(n.max())}" if n.max() != n.min() else "")
                     + ". A task without demonstrations is still evaluated (its SR shows what "
                       "the model does without data for it).")
    if label:
        notes.append(f"Our rows: {label}. The published rows were trained on LIBERO's human "
                     "demonstrations (50 per task) and evaluated on 50 episodes x 600 steps.")
    notes.append(f"Published block: {pub.TABLE2_NOTE}")
    return Table("table2", title, cols, blocks, notes, "ll" + "r" * (n_tasks + 2))


def _scaling(df: pd.DataFrame, meta: dict) -> Table:
    axis = scaling_axis(meta)
    return scaling_spec(df, scaling_models(meta, axis), axis)


TABLES: dict[str, Callable[..., list[Table]]] = {
    "table1": lambda df, meta, published, floors, floors_from: [
        table1_spec(df, with_published=published, floors=floors, floors_from=floors_from)],
    "table2": lambda df, meta, published, *_: [table2_spec(df, meta, with_published=published)],
    "table3": lambda df, *_: [table3_spec(df)],
    "closeloop": lambda df, *_: [closeloop_spec(df)],
    "probes": lambda df, *_: [probe_spec(df)],
    "scaling": lambda df, meta, *_: [_scaling(df, meta)],
    "tagged": lambda df, meta, *_: [tagged_spec(df, meta.get("experiment", "results"))],
}
"""Each kind of table (``reports.schema.TABLE_KINDS``; a results folder's ``meta["table"]``)
-> its builder (rows, meta, with published rows, Table 1's borrowed floors and their source)."""


def experiment_tables(df: pd.DataFrame, meta: dict, published: bool = True,
                      floors: pd.DataFrame | None = None, floors_from: str = "") -> list[Table]:
    """The tables of one results folder's rows (the report's and the terminal's), by the kind
    its ``meta["table"]`` names; ``meta`` is its meta.json (the scaling table reads its models'
    metrics there, Table 2 its protocol); ``floors`` and ``floors_from``: Table 1's borrowed
    floors (:func:`table1_spec`)."""
    return TABLES[meta.get("table", "tagged")](df, meta, published, floors, floors_from)


def protocol_line(meta: dict) -> str:
    """One line with a results folder's protocol fields (``meta["protocol"]``)."""
    proto = meta.get("protocol") or {}
    parts = [f"preset={meta.get('preset', '?')}"]
    for k, v in proto.items():
        key = k.split(".", 1)[-1]
        if key == "horizon" and v == 0:
            v = "shrinking"
        parts.append(f"{key}={v}")
    return "protocol: " + " ".join(parts)


# --- string-returning entry points ---------------------------------------------------------------
def table1(df: pd.DataFrame, fmt: str = "md", with_published: bool = True) -> str:
    return render(table1_spec(df, with_published), fmt)


def table3(df: pd.DataFrame, fmt: str = "md") -> str:
    return render(table3_spec(df), fmt)


def closeloop_table(df: pd.DataFrame, fmt: str = "md") -> str:
    return render(closeloop_spec(df), fmt)


def probe_table(probes: pd.DataFrame, fmt: str = "md") -> str:
    return render(probe_spec(probes), fmt)


def published_table1(fmt: str = "md") -> str:
    """The published Table 1 block alone (what a report shows before any result exists)."""
    return render(table1_spec(pd.DataFrame(), with_published=True), fmt)

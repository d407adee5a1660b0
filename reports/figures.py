"""Figure builders (matplotlib, Agg, no pyplot state): result rows in, a PNG path out.

Each function writes one PNG under ``out`` and returns its path, or returns ``None`` when its
input is missing or empty (the report then says so). Strip copiers copy the PNGs that other
stages drew (probe decodes, evaluation episodes), found through the results folder's
``meta.json``, next to the report.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from reports import published as pub  # noqa: E402
from reports.aggregate import mean_std, per_checkpoint, sr_table  # noqa: E402
from reports.results import ResultSet  # noqa: E402
from reports.tables import (  # noqa: E402
    LEARNED,
    PROBE_EVAL_LABEL,
    REFERENCE,
    env_label,
    envs_in,
    method_label,
    tag_order,
)

COLORS = {"rwm": "#2b6cb0", "lewm": "#dd6b20", "gcidm": "#38a169", "oracle": "#805ad5",
          "oracle_gc": "#b794f4", "random": "#a0aec0",
          "noop": "#4a5568", "macro": "#1a202c", "pusht": "#2b6cb0", "cube": "#d53f8c",
          "reacher": "#38a169", "tworoom": "#dd6b20",
          "z": "#2b6cb0", "z_tilde": "#90cdf4", "z_z": "#2f855a", "z_ztilde": "#68d391",
          "ztilde_ztilde": "#c6f6d5"}
DPI = 110


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=DPI, bbox_inches="tight", metadata={"Software": None})
    tmp.replace(path)
    return path


def _style(ax, ylabel: str, ylim=None) -> None:
    ax.spines[["top", "right"]].set_visible(False)
    ax.grid(axis="y", color="#e2e8f0", linewidth=0.8)
    ax.set_axisbelow(True)
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)


def _grouped_bars(ax, groups: list[str], series: list[tuple[str, str, list, list]]) -> None:
    """series: (label, colour key, means, stds) with one value per group."""
    n = max(1, len(series))
    width = 0.8 / n
    x = np.arange(len(groups))
    for i, (label, key, means, stds) in enumerate(series):
        pos = x - 0.4 + width * (i + 0.5)
        err = None if all(np.isnan(s) for s in stds) else [0 if np.isnan(s) else s
                                                            for s in stds]
        ax.bar(pos, [0 if np.isnan(m) else m for m in means], width * 0.92, yerr=err,
               color=COLORS.get(key, None), label=label, capsize=2 if err else 0,
               error_kw={"lw": 0.8})
        for p, m in zip(pos, means):
            if np.isnan(m):
                ax.text(p, 0.01, "n/a", ha="center", va="bottom", fontsize=7, color="#718096",
                        rotation=90)
    ax.set_xticks(x, groups)


def _probe_val(probes: pd.DataFrame | None) -> pd.DataFrame | None:
    if probes is None or not len(probes):
        return None
    d = probes[probes["split"] == "val"] if "split" in probes else probes
    return d if len(d) else None


# --- probes --------------------------------------------------------------------------------------
def probe_r2_figure(probes: pd.DataFrame | None, out: Path,
        name: str = "probe-r2.png") -> Path | None:
    """State and action probe R^2 per env, LeWM vs RWM encoders (validation split)."""
    d = _probe_val(probes)
    if d is None:
        return None
    panels = [("state", "z", "State probe (from z)"),
              ("action", "z_z", "Action probe (from (z_t, z_t+1))")]
    d = d[[(p, o) in {(a, b) for a, b, _ in panels} for p, o in zip(d["probe"], d["eval_on"])]]
    if not len(d):
        return None
    envs = envs_in(d)
    methods = [m for m in ("lewm", "rwm") if m in set(d["method"])] + sorted(
        set(d["method"]) - {"lewm", "rwm"})
    fig = Figure(figsize=(9, 3.4))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (probe, on, title) in zip(axes, panels):
        s = d[(d["probe"] == probe) & (d["eval_on"] == on)]
        series = []
        for m in methods:
            ms = [mean_std(s[(s["method"] == m) & (s["env"] == e)]["r2"]) for e in envs]
            series.append((method_label(m).split(" ")[0], m, [x[0] for x in ms],
                           [x[1] for x in ms]))
        _grouped_bars(ax, [env_label(e) for e in envs], series)
        ax.set_title(title, fontsize=10)
        _style(ax, "R² (validation)" if ax is axes[0] else "", (min(0, _floor(d)), 1.05))
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, frameon=False, fontsize=8, loc="lower center",
               ncol=len(labels), bbox_to_anchor=(0.5, -0.06))
    fig.suptitle("State and action probing of LeWM and RWM encoder representations",
                 fontsize=11)
    return _save(fig, out / name)


def _floor(d: pd.DataFrame) -> float:
    lo = float(np.nanmin(d["r2"].astype(float))) if len(d) else 0.0
    return max(-1.0, np.floor(lo * 10) / 10) if lo < 0 else 0.0


def constructed_probe_figure(probes: pd.DataFrame | None, out: Path,
        name: str = "probe-constructed.png") -> Path | None:
    """RWM probes on constructed points: state z vs z~; action (z,z) vs (z,z~) vs (z~,z~)."""
    d = _probe_val(probes)
    if d is None:
        return None
    d = d[d["method"] == "rwm"]
    panels = [("state", ["z", "z_tilde"], "State probe (trained on z)"),
              ("action", ["z_z", "z_ztilde", "ztilde_ztilde"],
               "Action probe (trained on (z_t, z_t+1))")]
    if not len(d[d["eval_on"].isin(["z_tilde", "z_ztilde", "ztilde_ztilde"])]):
        return None
    envs = envs_in(d)
    fig = Figure(figsize=(9, 3.4))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, (probe, ons, title) in zip(axes, panels):
        s = d[d["probe"] == probe]
        series = []
        for on in ons:
            ms = [mean_std(s[(s["eval_on"] == on) & (s["env"] == e)]["r2"]) for e in envs]
            series.append((PROBE_EVAL_LABEL[on], on, [x[0] for x in ms], [x[1] for x in ms]))
        _grouped_bars(ax, [env_label(e) for e in envs], series)
        ax.set_title(title, fontsize=10)
        ax.legend(frameon=False, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1),
                  ncol=len(ons), title="evaluated on", title_fontsize=8)
        _style(ax, "R² (validation)" if ax is axes[0] else "", (min(0, _floor(d)), 1.05))
    fig.suptitle("Information retained by constructed (interpolated) RWM representations",
                 fontsize=11)
    return _save(fig, out / name)


# --- success rates -------------------------------------------------------------------------------
def closeloop_figure(df: pd.DataFrame | None, out: Path,
        name: str = "closeloop.png") -> Path | None:
    """SR against the closed-loop interval h, per env and macro, with the published macro."""
    if df is None or not len(df) or "h" not in df:
        return None
    d = df[df["method"] == "rwm"] if "rwm" in set(df["method"]) else df
    long = sr_table(d, keys=("env", "h"))
    fig = Figure(figsize=(6.4, 3.8))
    ax = fig.subplots()
    for e in envs_in(d) + ["macro"]:
        s = long[long["env"] == e].sort_values("h")
        if not len(s):
            continue
        hs, m, sd = s["h"].astype(int).to_numpy(), s["mean"].to_numpy(float), s["std"].to_numpy(
            float)
        lw, ms = (2.6, 6) if e == "macro" else (1.5, 4)
        ax.plot(hs, m, marker="o", lw=lw, ms=ms, color=COLORS.get(e), label=env_label(e))
        if np.isfinite(sd).any():
            ax.fill_between(hs, m - np.nan_to_num(sd), m + np.nan_to_num(sd),
                            color=COLORS.get(e), alpha=0.12, lw=0)
    ph = sorted(pub.CLOSELOOP_MACRO)
    ax.plot(ph, [pub.CLOSELOOP_MACRO[h].mean for h in ph], ls="none", marker="*", ms=12,
            mfc="white", mec="#1a202c", mew=1.4, label="Macro (published, 4 envs)")
    hs_all = sorted(set(int(x) for x in d["h"]) | set(ph))
    ax.set_xticks(hs_all)
    ax.set_xlabel("closed-loop interval h (env steps executed between replans)")
    _style(ax, "success rate (%)", (0, 102))
    ax.legend(frameon=False, fontsize=8, ncol=2, loc="lower left")
    ax.set_title("Effect of the closed-loop interval", fontsize=11)
    return _save(fig, out / name)


def scaling_figure(df: pd.DataFrame | None, out: Path, models: dict | None = None,
                   name: str = "scaling.png", axis: str = "max_steps") -> Path | None:
    """SR against training steps (``axis="max_steps"``) or episodes of data (``"episodes"``)
    per env (RWM solid, the state oracle dashed, the paper's RWM value dotted) and, below, RWM's
    validation action R^2 (encoded / constructed)."""
    if df is None or not len(df) or axis not in df:
        return None
    models = models or {}
    envs = envs_in(df)
    long = sr_table(df, keys=("env", "method", axis), macro_over="none")
    paper = next((r for r in pub.TABLE1 if r.key == "rwm"), None)
    fig = Figure(figsize=(3.4 * len(envs), 5.2))
    axes = fig.subplots(2, len(envs), squeeze=False, sharex="col",
                        gridspec_kw={"height_ratios": [2, 1]})
    for k, e in enumerate(envs):
        ax, ax2 = axes[0][k], axes[1][k]
        for m, ls in (("rwm", "-"), ("oracle", "--")):
            s = long[(long["env"] == e) & (long["method"] == m)].sort_values(axis)
            if len(s):
                ax.plot(s[axis].astype(int), s["mean"].astype(float), ls, marker="o",
                        color=COLORS.get(m, "#718096"), label=method_label(m))
        pv = paper.values.get(e) if paper else None
        if pv is not None:
            ax.axhline(pv.mean, ls=":", color=COLORS["rwm"], lw=1.2, label="RWM (published)")
        ax.set_xscale("log", base=2)
        ax.set_title(env_label(e), fontsize=11)
        _style(ax, "success rate (%)" if k == 0 else "", (0, 102))
        steps = sorted({n for (env, m, n) in models if env == e and m == "rwm"})
        for key, ls in (("val/r2_enc", "-"), ("val/r2_int", "--")):
            ys = [models[(e, "rwm", n)].get(key, np.nan) for n in steps]
            if steps:
                ax2.plot(steps, ys, ls, marker=".", color=COLORS["rwm"],
                         label="RWM R² " + key.split("_")[-1])
        ax2.set_xlabel("training steps" if axis == "max_steps" else "episodes of data")
        _style(ax2, "val action R²" if k == 0 else "", (0, 1))
        if k == 0:
            ax.legend(frameon=False, fontsize=7, loc="lower right")
            ax2.legend(frameon=False, fontsize=7, loc="upper left")
    fig.suptitle("Does compute close the gap?" if axis == "max_steps" else
                 "Does data close the gap?", fontsize=11)
    return _save(fig, out / name)


def table1_figure(df: pd.DataFrame | None, out: Path,
        name: str = "table1-sr.png") -> Path | None:
    """SR per env and method (ours, bars with std), the floors, and published points."""
    if df is None or not len(df):
        return None
    long = sr_table(df)
    envs = envs_in(df)
    groups = envs + (["macro"] if (long["env"] == "macro").any() else [])
    present = set(df["method"])
    methods = [m for m in LEARNED + REFERENCE if m in present] + sorted(
        present - set(LEARNED) - set(REFERENCE))
    series = []
    for m in methods:
        s = long[long["method"] == m].set_index("env")
        series.append((method_label(m), m,
                       [float(s.loc[e, "mean"]) if e in s.index else np.nan for e in groups],
                       [float(s.loc[e, "std"]) if e in s.index else np.nan for e in groups]))
    fig = Figure(figsize=(8.5, 3.8))
    ax = fig.subplots()
    _grouped_bars(ax, [env_label(e) for e in groups], series)
    n = max(1, len(series))
    width = 0.8 / n
    first = True
    for i, (_, m, _, _) in enumerate(series):
        row = next((r for r in pub.TABLE1 if r.key == m), None)
        if row is None:
            continue
        all_envs = set(envs) >= set(pub.TABLE1[0].values)
        for j, e in enumerate(groups):
            if e == "macro" and not all_envs:
                continue  # a published 4-env macro beside our partial macro would mislead
            val = row.macro if e == "macro" else row.values.get(e)
            if val is None:
                continue
            ax.plot(j - 0.4 + width * (i + 0.5), val.mean, marker="_", ms=14, mew=2.2,
                    color="#1a202c", label="published (paper)" if first else None)
            first = False
    _style(ax, "success rate (%)", (0, 105))
    ax.legend(frameon=False, fontsize=8, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ax.set_title("Success rate (all goals): ours (bars, ± std) and published (ticks)",
                 fontsize=11)
    return _save(fig, out / name)


def table3_figure(df: pd.DataFrame | None, out: Path,
        name: str = "table3-sr.png") -> Path | None:
    """PushT SR by loss set (ours, with std across seeds) beside the published values."""
    if df is None or not len(df) or "tag" not in df:
        return None
    d = df[df["env"] == "pusht"] if "pusht" in set(df["env"]) else df
    ck = per_checkpoint(d, keys=("tag",))
    tags = tag_order(pd.unique(ck["tag"]))
    ms = [mean_std(ck[ck["tag"] == t]["sr"]) for t in tags]
    fig = Figure(figsize=(6.4, 3.6))
    ax = fig.subplots()
    _grouped_bars(ax, tags, [("ours (measured)", "rwm", [x[0] for x in ms], [x[1] for x in ms]),
                             ("published (paper)", "random",
                              [pub.TABLE3[t].mean if t in pub.TABLE3 else np.nan for t in tags],
                              [np.nan] * len(tags))])
    ax.set_xlabel("RWM loss terms switched on")
    _style(ax, f"{env_label(str(d['env'].iloc[0]))} success rate (%)", (0, 105))
    ax.legend(frameon=False, fontsize=8, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    ax.set_title("Component ablation", fontsize=11)
    return _save(fig, out / name)


# --- strips drawn by other stages ----------------------------------------------------------------
def copy_png(src: Path, dst: Path) -> Path | None:
    """Copy a PNG next to the report; None when the source is missing or not a PNG."""
    src = Path(src)
    if not src.is_file() or src.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


def decode_strips(rs: ResultSet, out: Path) -> list[tuple[str, str, Path]]:
    """The decoding strip of every cell of a probes result set that has one, copied under
    ``out``: (env, method, copied path), envs in table order, LeWM first."""
    found = []
    for cell, c in rs.cells.items():
        src = rs.strip_of(cell)
        dst = copy_png(src, out / f"decode-{cell}.png") if src else None
        if dst is not None:
            found.append((c["env"], c["method"], dst))
    order = {e: i for i, e in enumerate(envs_in(pd.DataFrame({"env": [f[0] for f in found]})))}
    return sorted(found, key=lambda f: (order.get(f[0], 99), f[1] != "lewm", f[1]))


def episode_strips(rs: ResultSet, out: Path, prefix: str = "strip",
                   by: str | None = None, kind: str = "strip") -> list[dict]:
    """One strip per (env, method[, by]) of a result set, from its first training seed that
    has one: dicts with env, method, seed, key (the ``by`` value or None) and path. The strip of
    a cell is the one its ``meta.json`` names, so it always belongs to the rows shown."""
    df = rs.df
    if df is None or not len(df) or "cell" not in df:
        return []
    keys = ["env", "method"] + ([by] if by and by in df else [])
    cells = df[keys + ["train_seed", "cell"]].drop_duplicates()
    found = []
    for kv, g in cells.groupby(keys, sort=False):
        env, method = kv[0], kv[1]
        key = kv[2] if len(keys) > 2 else None
        tail = prefix if key is None or str(key) == "" else (
            f"{prefix}-h{key}" if by == "h" else f"{prefix}-{key}")
        for _, r in g.sort_values("train_seed").iterrows():
            src = rs.strip_of(str(r["cell"]), kind)
            p = copy_png(src, out / f"{tail}-{env}-{method}-s{int(r['train_seed'])}.png") \
                if src else None
            if p is not None:
                found.append({"env": env, "method": method, "seed": int(r["train_seed"]),
                              "key": key, "path": p})
                break
    env_rank = {e: i for i, e in enumerate(envs_in(df))}
    m_rank = {m: i for i, m in enumerate(LEARNED + REFERENCE)}
    tags = tag_order([f["key"] for f in found])

    def key_rank(k):
        if isinstance(k, (int, float, np.integer, np.floating)):
            return (0, float(k), "")
        return (1, tags.index(k) if k in tags else 99, str(k))

    return sorted(found, key=lambda f: (env_rank.get(f["env"], 99), m_rank.get(f["method"], 99),
                                        key_rank(f["key"])))

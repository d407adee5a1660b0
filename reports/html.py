"""The HTML report: one self-contained ``index.html`` built from a runs folder's result files.

``build(runs, out)`` reads every ``runs/results/*/`` folder through ``reports.results`` (its
``meta.json``, its rows and the strips it names), writes every table (.md, .tex, .html) and
figure (.png) into ``out`` and an ``index.html`` that embeds the images as data URIs, so the one
file can be mailed or opened anywhere. It imports neither torch nor the models nor the harness:
pandas, matplotlib and jinja2 only (DESIGN.md). The configs it shows are the resolved configs
that ran, from ``meta.json``.
"""

from __future__ import annotations

import base64
import json
import platform
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from jinja2 import Environment, FileSystemLoader, select_autoescape
from markupsafe import Markup

from reports import bootstrap, claims, failures, figures, tables
from reports import published as pub
from reports.render import FORMATS, Table, render, to_html
from reports.results import TRACK_LABEL, ResultSet, find, ledger_rows, track_of, tracks

EXPERIMENTS = ("table1", "table3", "closeloop", "probes", "scaling")
"""The paper's parts, always shown (with "no results yet" when missing); result folders of other
experiments get a part of their own after these."""
PART_LABEL = {"table1": "Table 1 (continuous control)", "table3": "Table 3 (component ablation)",
              "closeloop": "Closed-loop interval", "probes": "Probes (state / action R²)",
              "scaling": "Scaling (SR against training steps)",
              "scaling_data": "Scaling (SR against data, state track)",
              "table2": "Table 2 (LIBERO-Goal)",
              "decode": "Physical-state decoding strips", "strips": "Episode strips"}
PROVENANCE_COLS = ("config_hash", "git_commit", "date", "device", "torch_version")
PROBE_SETTINGS = ("epochs", "hidden", "lr", "batch_size", "val_frac", "frame_skip", "segment",
                  "n_train_episodes", "n_val_episodes", "dataset_hash")
TEMPLATES = Path(__file__).parent / "templates"


@dataclass
class Report:
    """What ``build`` made: the index path and which parts the results allowed."""

    index: Path
    present: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


# --- pieces --------------------------------------------------------------------------------------
EMBED_MAX_BYTES = 400_000
EMBED_MAX_WIDTH = 1400


def data_uri(path: Path | None) -> str:
    """The PNG as a data URI; a large one (a paper-preset strip) is embedded downscaled to
    EMBED_MAX_WIDTH px wide (the full-size file stays beside the report)."""
    if path is None:
        return ""
    raw = Path(path).read_bytes()
    if len(raw) > EMBED_MAX_BYTES:
        import io

        from PIL import Image

        with Image.open(io.BytesIO(raw)) as im:
            if im.width > EMBED_MAX_WIDTH:
                im = im.resize((EMBED_MAX_WIDTH, max(1, round(im.height * EMBED_MAX_WIDTH
                                                              / im.width))), Image.LANCZOS)
                buf = io.BytesIO()
                im.save(buf, format="PNG", optimize=True)
                raw = buf.getvalue()
    return "data:image/png;base64," + base64.b64encode(raw).decode("ascii")


def _fig(path: Path | None, caption: str, out: Path) -> dict | None:
    if path is None:
        return None
    return {"src": data_uri(path), "file": str(Path(path).relative_to(out)), "caption": caption}


def _write_table(t: Table, stem: str, out: Path) -> dict:
    files = []
    for ext in FORMATS:
        p = out / f"{stem}.{ext}"
        p.write_text(render(t, ext))
        files.append(p.name)
    return {"html": Markup(to_html(t)), "files": files, "title": t.title}


def _uniq(df: pd.DataFrame, col: str) -> str:
    if col not in df:
        return "-"
    vals = list(pd.unique(df[col].dropna()))
    try:
        vals = sorted(vals)
    except TypeError:
        vals = sorted(vals, key=str)
    if col == "tag" and all(isinstance(v, str) for v in vals):
        vals = tables.tag_order(vals)
    return ", ".join(map(str, vals)) if vals else "-"


def protocol_rows(rs: ResultSet) -> list[tuple[str, str]]:
    """The protocol settings of one result set, from meta.json and the episode columns."""
    rows: list[tuple[str, str]] = []
    m = rs.meta
    for k, v in (m.get("protocol") or {}).items():
        rows.append((f"{k} (meta.json)", _short(v)))
    df = rs.df if rs.df is not None else pd.DataFrame()
    for col in ("preset", "env", "method", "tag", "h", "goal_offset", "budget", "start_split",
                "train_seed", "eval_seed"):
        if col in df and df[col].astype(str).str.len().gt(0).any():
            rows.append((f"{col} (in the rows)", _uniq(df, col)))
    if {"env", "method", "train_seed", "eval_seed"} <= set(df.columns) and len(df):
        keys = tables.cell_keys(df)
        n = df.groupby(keys + ["eval_seed"]).size()
        rows.append((f"episodes per ({', '.join(keys)}, eval_seed)",
                     f"{int(n.min())}" + (f" to {int(n.max())}" if n.max() != n.min() else "")))
        rows.append(("episodes in total", str(len(df))))
        if "hard" in df:
            rows.append(("hard goals", f"{100 * df['hard'].astype(bool).mean():.1f}% of episodes"))
    if "split" in df:
        rows.append(("probe split", _uniq(df, "split")))
    for col in PROBE_SETTINGS:
        if col in df:
            rows.append((f"probe {col} (in the rows)", _uniq(df, col)))
    if m.get("wall_s") is not None:
        rows.append(("wall time of the run", f"{m['wall_s']} s"))
    rows.extend(cost_rows(rs))
    return rows


_ID = re.compile(r'(<[^>]*?\sid=")([^"]+)(")')


def unique_ids(html: str) -> str:
    """Each element id once in the page: the second and later elements of one id (Table 1 of
    every results folder is ``table-table1``) get ``-2``, ``-3``, ..., so every link and
    ``getElementById`` finds one element; the first keeps its id."""
    taken = {m.group(2) for m in _ID.finditer(html)}
    seen: dict[str, int] = {}  # id -> the last suffix given to it (1: the first, kept)

    def fix(m: re.Match) -> str:
        name = m.group(2)
        if name not in seen:
            seen[name] = 1
            return m.group(0)
        n = seen[name] + 1
        while f"{name}-{n}" in taken:
            n += 1
        seen[name] = n
        taken.add(f"{name}-{n}")
        return f"{m.group(1)}{name}-{n}{m.group(3)}"

    return _ID.sub(fix, html)


def _minutes(s: float) -> str:
    return f"{s / 60:.1f} min"


def cost_rows(rs: ResultSet) -> list[tuple[str, str]]:
    """What the results cost, from the times their artifacts recorded when they were made (a
    resumed run's own wall time covers its last invocation only): each dataset's collection,
    each model's training, and the episodes' wall times (a batch's time shared among its
    episodes; an evaluation stage's start-up and strips are not recorded). Wall times on the
    machine and under the load each stage ran at: a lower bound of the run's cost there."""
    m = rs.meta
    coll = [d.get("collect_wall_s") for d in (m.get("datasets") or {}).values()
            if isinstance(d, dict)]
    coll = [float(v) for v in coll if isinstance(v, (int, float))]
    models: dict[str, tuple[float, object]] = {}
    for c in (m.get("cells") or {}).values():
        mod = c.get("model") if isinstance(c, dict) else None
        if isinstance(mod, dict) and isinstance(mod.get("wall_s"), (int, float)):
            models[str(mod.get("folder"))] = (float(mod["wall_s"]), c.get("seed"))
    df = rs.df
    evals = (float(pd.to_numeric(df["wall_s"], errors="coerce").fillna(0).sum())
             if df is not None and "wall_s" in df else 0.0)
    rows: list[tuple[str, str]] = []
    if coll:
        rows.append(("collection, recorded", f"{_minutes(sum(coll))} over {len(coll)} "
                                             f"dataset(s)"))
    if models:
        per_seed: dict[object, float] = {}
        for wall, seed in models.values():
            per_seed[seed] = per_seed.get(seed, 0.0) + wall
        seeds = ", ".join(f"seed {k}: {_minutes(v)}" for k, v in sorted(
            per_seed.items(), key=lambda kv: str(kv[0])))
        rows.append(("training, recorded", f"{_minutes(sum(w for w, _ in models.values()))} "
                                           f"over {len(models)} model(s) ({seeds})"))
    if evals > 0:
        rows.append(("evaluation episodes, recorded", f"{_minutes(evals)} over {len(df)} "
                     "episodes (simulation and planning; a stage's start-up, goal selection "
                     "and strips are not in it)"))
    if rows:
        total = sum(coll) + sum(w for w, _ in models.values()) + evals
        rows.append(("recorded times, summed", f"{_minutes(total)}: wall times as recorded, "
                                               "under the load each stage ran at; stages that "
                                               "ran side by side count in full"))
    return rows


def provenance_rows(rs: ResultSet) -> tuple[list[str], list[list[str]], list[str]]:
    """(columns, rows, package sets): one row per cell (env, method, training seed, tag/h)."""
    df = rs.df
    if df is None or not len(df):
        return [], [], []
    keys = [k for k in ("env", "method", "train_seed", "tag", "h", "probe") if k in df]
    if "tag" in keys and not df["tag"].astype(str).str.len().gt(0).any():
        keys.remove("tag")
    if "h" in keys and df["h"].nunique() <= 1:
        keys.remove("h")
    prov = [c for c in PROVENANCE_COLS if c in df]
    cols = keys + ["rows"] + prov
    rows = []
    for kv, g in df.groupby(keys, sort=True, dropna=False):
        kv = kv if isinstance(kv, tuple) else (kv,)
        r = [str(x) for x in kv] + [str(len(g))]
        for c in prov:
            vals = sorted(map(str, pd.unique(g[c].dropna())))
            if c == "date" and len(vals) > 1:
                r.append(f"{vals[0]} .. {vals[-1]}")
            else:
                r.append(", ".join(vals) if vals else "-")
        rows.append(r)
    packages = sorted(map(str, pd.unique(df["packages"].dropna()))) if "packages" in df else []
    pretty = []
    for p in packages:
        try:
            pretty.append(", ".join(f"{k} {v}" for k, v in json.loads(p).items()))
        except (json.JSONDecodeError, AttributeError):
            pretty.append(p)
    return cols, rows, pretty


def _flat(cfg: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for k, v in cfg.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_rows(rs: ResultSet) -> list[tuple[str, str]]:
    """The resolved config that ran, from ``meta.json``: one row per ``section.field``, its value
    or, where the cells differ, the value per env (or per tag, or per cell)."""
    cells = {cid: (c, _flat(c.get("config") or {})) for cid, c in rs.cells.items()}
    keys: list[str] = []
    for _, flat in cells.values():
        keys += [k for k in flat if k not in keys]
    rows = []
    for k in keys:
        vals = {cid: _short(flat.get(k)) for cid, (_, flat) in cells.items()}
        if len(set(vals.values())) == 1:
            rows.append((k, next(iter(vals.values()))))
            continue
        for by in ("env", "tag"):
            groups: dict[str, set[str]] = {}
            for cid, v in vals.items():
                groups.setdefault(str(cells[cid][0].get(by, "")), set()).add(v)
            if all(len(g) == 1 for g in groups.values()):
                rows.append((k, "; ".join(f"{g}: {next(iter(v))}" for g, v in groups.items())))
                break
        else:
            rows.append((k, "; ".join(f"{cid}: {v}" for cid, v in vals.items())))
    return rows


def scope(rs: ResultSet) -> str:
    """What a result set covers: preset, envs, methods, seeds and overrides (meta.json)."""
    m = rs.meta
    parts = [f"preset {rs.preset}", "envs " + ", ".join(m.get("envs") or []),
             "methods " + ", ".join(m.get("methods") or []),
             "training seeds " + ", ".join(map(str, m.get("seeds") or []))]
    if m.get("overrides"):
        parts.append("overrides " + " ".join(m["overrides"]))
    return "; ".join(parts)


def _short(v) -> str:
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(map(str, v)) + ")"
    return str(v)


def published_context() -> dict:
    t1 = tables.table1_spec(pd.DataFrame(), with_published=True)
    t1.name = "published-table1"
    t3 = [[name, str(val)] for name, val in pub.TABLE3.items()]
    cl = [[str(h), str(val)] for h, val in sorted(pub.CLOSELOOP_MACRO.items())]
    return {"table1": Markup(to_html(t1)), "table3": t3, "closeloop": cl,
            "probe_note": f"state-probe R² {pub.STATE_PROBE_R2_ENC['without L_enc']} without "
                          f"and {pub.STATE_PROBE_R2_ENC['with L_enc']} with L_enc",
            "sources": [pub.SOURCE_TABLE1, pub.SOURCE_TABLE3, pub.SOURCE_CLOSELOOP,
                        pub.SOURCE_PROBES]}


# --- sections ------------------------------------------------------------------------------------
def _section_common(rs: ResultSet) -> dict:
    cols, rows, pkgs = provenance_rows(rs)
    failures = rs.meta.get("failures", {})  # {} for a folder off the schema
    return {"name": rs.name, "preset": rs.preset, "path": str(rs.path), "error": rs.error,
            "scope": scope(rs) if rs.meta else "", "protocol": protocol_rows(rs),
            "configs": config_rows(rs), "prov_cols": cols, "prov_rows": rows,
            "packages": pkgs, "failures": [f"{k}: {v}" for k, v in failures.items()],
            "tables": [], "figures": [], "strips": []}


def _strip_caption(s: dict, what: str = "") -> str:
    key = f", {what}={s['key']}" if s.get("key") not in (None, "") else ""
    return (f"{tables.env_label(s['env'])}, {tables.method_label(s['method'])}, training seed "
            f"{s['seed']}{key}: frames at replans (grey), the last executed frame (green: "
            "success, red: failure), then the goal (blue)")


def _failure_caption(s: dict) -> str:
    return (f"{tables.env_label(s['env'])}, {tables.method_label(s['method'])}, training seed "
            f"{s['seed']}: typical failures (the failed episodes of the first eval seed at "
            "evenly spaced quantiles of their final distance, nearest first): the start (grey), "
            "the end (red), the goal (blue)")


SR_SECTIONS = {
    # experiment: (figure builder, figure file suffix, caption, strips by, strip key label)
    "table1": (figures.table1_figure, "sr", "Success rate per env, ours (bars, ± std across "
               "training seeds) with the published values (ticks).", None, ""),
    "table3": (figures.table3_figure, "sr", "SR by loss set: ours (± std across training "
               "seeds) beside the published values.", "tag", "loss set"),
    "closeloop": (figures.closeloop_figure, "h", "SR against h per env and macro (bands: ± std "
                  "across training seeds); stars: the paper's macro SR at h=5 and h=25.", "h",
                  "h"),
}
"""The evaluation experiments with a figure of their own; others get the table only."""


def section_sr(rs: ResultSet, out: Path, floors: ResultSet | None = None) -> dict:
    """An evaluation experiment: its tables, its figure and one episode strip per cell kind;
    ``floors``: a results folder whose random/no-op rows Table 1 shows where ``rs`` has none
    (the state track's, from the pixel track's)."""
    sec = _section_common(rs)
    fl = dict(floors=floors.df, floors_from=floors.name) if floors is not None else {}
    for t in tables.experiment_tables(rs.df, rs.meta, **fl):
        sec["tables"].append(_write_table(t, rs.name, out))
    why = failures.html(rs.df) if len(rs.df) else ""
    if why:  # which part of the success rule the failed episodes miss (rows with err_* columns)
        sec["tables"].append({"html": Markup(why), "files": [], "title": "Why episodes fail"})
    figure, suffix, caption, by, what = SR_SECTIONS.get(rs.experiment,
                                                        (None, "", "", "tag", "tag"))
    if figure is not None:
        sec["figures"].append(_fig(figure(rs.df, out, name=f"{rs.name}-{suffix}.png"), caption,
                                   out))
    for s in figures.episode_strips(rs, out, prefix=f"{rs.name}-strip", by=by):
        sec["strips"].append(_fig(s["path"], _strip_caption(s, what), out))
    if rs.experiment == "table1":  # what failing looks like, per cell kind
        for s in figures.episode_strips(rs, out, prefix=f"{rs.name}-failures",
                                        kind="failure_strip"):
            sec["strips"].append(_fig(s["path"], _failure_caption(s), out))
    return sec


def section_probes(rs: ResultSet, out: Path) -> dict:
    sec = _section_common(rs)
    df = rs.df
    sec["tables"].append(_write_table(tables.probe_spec(df), rs.name, out))
    sec["figures"].append(_fig(figures.probe_r2_figure(df, out, name=f"{rs.name}-r2.png"),
                               "State probe from z and action probe from (z_t, z_t+1): LeWM vs "
                               "RWM encoders, R² on the episode-split validation set.", out))
    sec["figures"].append(_fig(
        figures.constructed_probe_figure(df, out, name=f"{rs.name}-constructed.png"),
        "RWM: the state probe trained on z, evaluated on z and on constructed z~; the action "
        "probe trained on (z_t, z_t+1), evaluated on pairs with one or two constructed points.",
        out))
    for env, method, p in figures.decode_strips(rs, out / f"{rs.name}-decode"):
        sec["strips"].append(_fig(p, f"{tables.env_label(env)}, {tables.method_label(method)}: "
                                     "states decoded by the state probe and rendered in the "
                                     "simulator along one validation segment. Rows: the "
                                     "dataset frames (grey border); decoded from the encoded z "
                                     "of every point (black); decoded along the constructed "
                                     "path (black: z at the endpoints, green: z~ between).",
                                 out))
    return sec


def section_scaling(rs: ResultSet, out: Path) -> dict:
    sec = _section_common(rs)
    axis = tables.scaling_axis(rs.meta)
    models = tables.scaling_models(rs.meta, axis)
    sec["tables"].append(_write_table(tables.scaling_spec(rs.df, models, axis), rs.name, out))
    what = ("training steps (log scale): RWM (solid) and the state oracle (dashed) trained at "
            "each budget on the same data" if axis == "max_steps" else
            "episodes of data (log scale): RWM (solid) and the state oracle (dashed) trained "
            "with the same step budget on each dataset")
    sec["figures"].append(_fig(figures.scaling_figure(rs.df, out, models,
                                                      name=f"{rs.name}-{axis}.png", axis=axis),
                               f"SR against {what}; dotted: the paper's RWM. Below: RWM's "
                               "validation action R² from encoded neighbours (enc) and along "
                               "the constructed path (int).", out))
    for st in figures.episode_strips(rs, out, prefix=f"{rs.name}-strip", by="tag"):
        sec["strips"].append(_fig(st["path"], _strip_caption(st, "budget"), out))
    return sec


BUILDERS = {"probes": section_probes, "scaling": section_scaling,
            "scaling_data": section_scaling}
"""Experiments whose section is not ``section_sr``."""


# --- the claims ledger and the data -------------------------------------------------------------
def primary(found: list[ResultSet]) -> dict[str, ResultSet]:
    """Per experiment, the result set the (first track's) ledger reads: the first usable one
    in ``find``'s order (best pixel preset first, a full run before a restricted one; the state
    preset's only where no pixel preset ran)."""
    picked = tracks(found)
    return next(iter(picked.values()), {})


def track_title(track: str, picked: dict[str, ResultSet]) -> str:
    """``"Pixels (quick)"``: the track and the presets its results are read from (Table 1's
    first)."""
    order = ["table1", *sorted(set(picked) - {"table1"})]
    presets = list(dict.fromkeys(picked[k].preset for k in order if k in picked))
    return f"{TRACK_LABEL.get(track, track)} ({', '.join(presets)})"


def ledger_context(found: list[ResultSet]) -> dict:
    """One claims ledger per track (the best pixel preset's results, the state preset's), or
    one of nothing measured; titled by track when there are two."""
    picked = tracks(found) or {"pixels": {}}
    out = []
    for track, sets in picked.items():
        merged = {k: ledger_rows(found, v) for k, v in sets.items()}
        rows = claims.ledger({k: df for k, (df, _) in merged.items()})
        out.append({"id": track, "title": track_title(track, sets) if len(picked) > 1 else "",
                    "rows": [c.__dict__ for c in rows], "summary": claims.summary(rows),
                    "sources": {k: f"{' + '.join(merged[k][1])} (preset {v.preset})"
                                for k, v in sets.items()}})
    return {"tracks": out, "summary": "; ".join(
                (f"{t['title']}: " if t["title"] else "") + t["summary"] for t in out),
            "bootstrap": bootstrap.describe()}


def _track_labels(found: list[ResultSet]) -> dict[str, str]:
    """Results folder name -> its track's heading (``"Pixels (quick)"``, ``"State (state)"``)
    for each experiment's picked result set; none when only one track has results."""
    picked = tracks(found)
    if len(picked) < 2:
        return {}
    return {rs.name: f"{TRACK_LABEL.get(t, t)} ({rs.preset})"
            for t, sets in picked.items() for rs in sets.values()}


def data_rows(found: list[ResultSet]) -> tuple[list[str], list[list[str]]]:
    """One row per dataset any result set names (meta.json ``datasets``): its policy, size and
    provenance (action statistics, object motion per goal offset, solved starts)."""
    seen: dict[str, dict] = {}
    for rs in (r for r in found if not r.error):
        for path, facts in rs.meta["datasets"].items():
            seen.setdefault(path, facts)
    cols = ["Env", "Policy", "Episodes x steps", "Rendered every", "Action std", "Lag-1 autocorr",
            "Motion per goal offset (mean)", "Starts already solved", "Dataset"]
    rows = []
    for path, f in sorted(seen.items(), key=lambda kv: (kv[1].get("env", ""), kv[0])):
        prov = f.get("provenance") or {}
        act = prov.get("actions") or {}
        motion = prov.get("motion_per_goal_offset") or {}
        rows.append([
            tables.env_label(f.get("env", "?")), str(f.get("policy", "?")),
            f"{f.get('episodes', '?')} x {f.get('episode_steps', '?')}",
            str(f.get("render_every", 1)) + (f", supersample {f['env_kwargs']['supersample']}"
                                            if (f.get("env_kwargs") or {}).get("supersample")
                                            else ""),
            ", ".join(f"{x:.2f}" for x in act.get("std", [])) or "-",
            ", ".join(f"{x:.2f}" for x in act.get("lag1_autocorr", [])) or "-",
            "; ".join(f"{k} {v['mean']:.3g} {v['unit']}" for k, v in motion.items()) or "-",
            f"{100 * prov['already_solved_frac']:.1f}%" if "already_solved_frac" in prov else "-",
            path])
    return cols, rows


# --- the report ----------------------------------------------------------------------------------
def build(runs: Path, out: Path | None = None) -> Report:
    """Build the report of ``runs`` into ``out`` (default ``runs/report``)."""
    runs = Path(runs)
    out = Path(out) if out is not None else runs / "report"
    out.mkdir(parents=True, exist_ok=True)
    found = find(runs)
    report = Report(out / "index.html")
    names = list(EXPERIMENTS) + sorted({rs.experiment for rs in found}
                                       - set(EXPERIMENTS) - {"?"})
    parts = []
    labels = _track_labels(found)
    picked = tracks(found)
    for exp in names:
        sections = []
        mine = [r for r in found if r.experiment == exp]  # each track's pick first, in order
        picks = [r for t in tracks(mine).values() for r in t.values()] if labels else []
        for rs in picks + [r for r in mine if r not in picks]:
            if rs.error and rs.df is None:
                report.errors.append(f"{rs.name}: {rs.error}")
                sections.append({**_section_common(rs), "empty": True})
                continue
            if not rs.usable:
                sections.append({**_section_common(rs), "empty": True,
                                 "error": rs.error or "no result rows"})
                continue
            try:
                if exp == "table1" and rs.name in labels and track_of(rs) == "state" \
                        and "table1" in picked.get("pixels", {}):  # its floors: the pixels'
                    sec = section_sr(rs, out, floors=picked["pixels"]["table1"])
                else:
                    sec = BUILDERS.get(exp, section_sr)(rs, out)
            except Exception as e:  # one broken result set must not sink the whole report
                report.errors.append(f"{rs.name}: {type(e).__name__}: {e}")
                sec = {**_section_common(rs), "empty": True,
                       "error": f"could not build: {type(e).__name__}: {e}"}
            sec["figures"] = [f for f in sec["figures"] if f]
            sec["strips"] = [f for f in sec["strips"] if f]
            sec["track"] = labels.get(rs.name, "")
            sections.append(sec)
        ok = [s for s in sections if not s.get("empty")]
        (report.present if ok else report.missing).append(exp)
        parts.append({"id": exp, "label": PART_LABEL.get(exp, exp), "sections": sections,
                      "missing": not ok, "how": f"harness run {exp} --preset quick"})
    for rs in found:
        if rs.experiment == "?":  # a folder without a readable meta.json
            report.errors.append(f"{rs.name}: {rs.error}")
    # sub-parts that can be missing inside present results
    all_secs = [s for p in parts for s in p["sections"] if not s.get("empty")]
    has_strips = any(s["strips"] for p in parts if p["id"] != "probes"
                     for s in p["sections"] if not s.get("empty"))
    has_decode = any(s["strips"] for p in parts if p["id"] == "probes"
                     for s in p["sections"] if not s.get("empty"))
    (report.present if has_strips else report.missing).append("strips")
    (report.present if has_decode else report.missing).append("decode")
    missing_figs = []
    for p in parts:
        for s in p["sections"]:
            if not s.get("empty") and not s["figures"]:
                missing_figs.append(s["name"])
    ctx = {
        "title": "RWM reproduction report",
        "generated": time.strftime("%Y-%m-%d %H:%M:%S"),
        "runs": str(runs.resolve()),
        "host": platform.node(),
        "parts": parts,
        "present": [PART_LABEL.get(p, p) for p in report.present],
        "missing": [PART_LABEL.get(p, p) for p in report.missing],
        "errors": report.errors,
        "missing_figs": missing_figs,
        "has_strips": has_strips,
        "has_decode": has_decode,
        "n_sections": len(all_secs),
        "published": published_context(),
        "ledger": ledger_context(found),
        "data_cols": data_rows(found)[0],
        "data_rows": data_rows(found)[1],
    }
    env = Environment(loader=FileSystemLoader(str(TEMPLATES)),
                      autoescape=select_autoescape(["html"]), trim_blocks=True,
                      lstrip_blocks=True)
    html = unique_ids(env.get_template("index.html").render(**ctx))
    tmp = report.index.with_name("index.html.tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(report.index)
    (out / "report.json").write_text(json.dumps(
        {"present": report.present, "missing": report.missing, "errors": report.errors,
         "generated": ctx["generated"]}, indent=2))
    return report


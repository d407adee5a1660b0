"""The HTML report: one self-contained ``index.html`` built from a runs folder alone.

``build_report(runs, out)`` reads ``runs/results/<experiment>-<preset>/`` (episodes.parquet,
probes.parquet, meta.json, decode strips) and ``runs/evals/<cell>/strip.png``, writes every
table (.md, .tex, .html) and figure (.png) into ``out`` and an ``index.html`` that embeds the
images as data URIs, so the one file can be mailed or opened anywhere. It imports neither torch
nor the models: pandas, matplotlib and jinja2 only (DESIGN.md).
"""

from __future__ import annotations

import base64
import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from jinja2 import Environment, FileSystemLoader, select_autoescape
from markupsafe import Markup

from reports import figures, tables
from reports import published as pub

EXPERIMENTS = ("table1", "table3", "closeloop", "probes")
PART_LABEL = {"table1": "Table 1 (continuous control)", "table3": "Table 3 (component ablation)",
              "closeloop": "Closed-loop interval", "probes": "Probes (state / action R²)",
              "decode": "Physical-state decoding strips", "strips": "Episode strips"}
PRESET_ORDER = ("paper", "quick", "smoke")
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


@dataclass
class ResultSet:
    experiment: str
    preset: str
    path: Path
    df: pd.DataFrame | None = None
    meta: dict = field(default_factory=dict)
    error: str = ""

    @property
    def name(self) -> str:
        return f"{self.experiment}-{self.preset}"


# --- reading -------------------------------------------------------------------------------------
def _preset_rank(p: str) -> tuple:
    return (PRESET_ORDER.index(p) if p in PRESET_ORDER else len(PRESET_ORDER), p)


def find_results(runs: Path) -> dict[str, list[ResultSet]]:
    """Result folders by experiment, best preset first (paper, quick, smoke, others)."""
    found: dict[str, list[ResultSet]] = {e: [] for e in EXPERIMENTS}
    root = Path(runs) / "results"
    if not root.is_dir():
        return found
    for d in sorted(root.iterdir()):
        if not d.is_dir():
            continue
        exp, _, preset = d.name.partition("-")
        if exp not in found:
            continue
        rs = ResultSet(exp, preset or "?", d)
        try:
            rs.meta = json.loads((d / "meta.json").read_text()) if (d / "meta.json").exists() \
                else {}
        except (OSError, json.JSONDecodeError) as e:
            rs.error = f"meta.json unreadable: {e}"
        fname = "probes.parquet" if exp == "probes" else "episodes.parquet"
        if (d / fname).exists():
            try:
                rs.df = pd.read_parquet(d / fname)
            except Exception as e:  # a corrupt file is reported, not raised
                rs.error = f"{fname} unreadable: {type(e).__name__}: {e}"
        found[exp].append(rs)
    for exp in found:
        found[exp].sort(key=lambda r: _preset_rank(r.preset))
    return found


def _usable(rs: ResultSet) -> bool:
    return rs.df is not None and len(rs.df) > 0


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


def _write_table(t: tables.Table, stem: str, out: Path) -> dict:
    files = []
    for ext in tables.FORMATS:
        p = out / f"{stem}.{ext}"
        p.write_text(tables.render(t, ext))
        files.append(p.name)
    return {"html": Markup(tables.to_html(t)), "files": files, "title": t.title}


def _uniq(df: pd.DataFrame, col: str) -> str:
    if col not in df:
        return "-"
    vals = list(pd.unique(df[col].dropna()))
    try:
        vals = sorted(vals)
    except TypeError:
        vals = sorted(vals, key=str)
    if col == "tag":
        order = list(pub.LOSS_SETS)
        vals = sorted(vals, key=lambda t: (order.index(t) if t in order else 99, str(t)))
    return ", ".join(map(str, vals)) if vals else "-"


def protocol_rows(rs: ResultSet) -> list[tuple[str, str]]:
    """The protocol settings of one result set, from meta.json and the episode columns."""
    rows: list[tuple[str, str]] = []
    m = rs.meta
    if m.get("protocol"):
        rows.append(("protocol line", str(m["protocol"])))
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
    for sec in ("eval", "plan", "probe"):
        if isinstance(m.get(sec), dict):
            rows.append((f"{sec} config (meta.json)",
                         ", ".join(f"{k}={v}" for k, v in m[sec].items())))
    if m.get("wall_s") is not None:
        rows.append(("wall time of the run", f"{m['wall_s']} s"))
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


def presets_info() -> dict | None:
    """Preset values that differ from the dataclass defaults, per preset (and env exceptions).

    Read from ``harness.config`` (stdlib only at import; ``make_config`` is not called since it
    imports the env registry). None when it cannot be imported.
    """
    try:
        from harness.config import PRESETS, SECTIONS, Config, _preset_sections, to_dict
    except Exception:  # noqa: BLE001 - a report must still build without the harness
        return None
    envs = list(tables.ENV_ORDER)
    defaults = to_dict(Config())
    table: dict[str, dict[str, dict[str, str]]] = {}  # key -> preset -> env -> value
    for p in PRESETS:
        for e in envs:
            try:
                secs = _preset_sections(p, e)
            except Exception:  # noqa: BLE001
                continue
            for s, vals in secs.items():
                for k, val in vals.items():
                    table.setdefault(f"{s}.{k}", {}).setdefault(p, {})[e] = _short(val)
    rows = []
    for key in sorted(table, key=lambda k: (SECTIONS.index(k.split(".")[0])
                                            if k.split(".")[0] in SECTIONS else 99, k)):
        s, k = key.split(".", 1)
        d = defaults.get(s, {}).get(k)
        cells = []
        for p in PRESETS:
            per_env = table[key].get(p, {})
            cells.append(_env_cell(per_env, envs, _short(d)))
        rows.append([key, _short(d)] + cells)
    return {"columns": ["field", "default"] + list(PRESETS), "rows": rows}


def _short(v) -> str:
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(map(str, v)) + ")"
    return str(v)


def _env_cell(per_env: dict[str, str], envs: list[str], default: str) -> str:
    vals = [per_env.get(e, default) for e in envs]
    if all(x == default for x in vals):
        return ""
    common = max(set(vals), key=vals.count)
    others = [f"{e}: {x}" for e, x in zip(envs, vals) if x != common]
    return common + (f" ({'; '.join(others)})" if others else "")


def published_context() -> dict:
    t1 = tables.table1_spec(pd.DataFrame(), with_published=True)
    t1.name = "published-table1"
    t3 = [[name, "✓" if a else "", "✓" if b else "", "✓" if c else "", str(pub.TABLE3[name])]
          for name, (a, b, c) in pub.LOSS_SETS.items()]
    cl = [[str(h), str(val)] for h, val in sorted(pub.CLOSELOOP_MACRO.items())]
    return {"table1": Markup(tables.to_html(t1)), "table3": t3, "closeloop": cl,
            "probe_note": f"state-probe R² {pub.STATE_PROBE_R2_ENC['without L_enc']} without "
                          f"and {pub.STATE_PROBE_R2_ENC['with L_enc']} with L_enc",
            "sources": [pub.SOURCE_TABLE1, pub.SOURCE_TABLE3, pub.SOURCE_CLOSELOOP,
                        pub.SOURCE_PROBES]}


# --- sections ------------------------------------------------------------------------------------
def _section_common(rs: ResultSet) -> dict:
    cols, rows, pkgs = provenance_rows(rs)
    failures = rs.meta.get("failures") or {}
    return {"name": rs.name, "preset": rs.preset, "path": str(rs.path), "error": rs.error,
            "protocol": protocol_rows(rs), "prov_cols": cols, "prov_rows": rows,
            "packages": pkgs, "failures": [f"{k}: {v}" for k, v in failures.items()],
            "tables": [], "figures": [], "strips": []}


def _strip_caption(s: dict, what: str = "") -> str:
    key = f", {what}={s['key']}" if s.get("key") not in (None, "") else ""
    return (f"{tables.env_label(s['env'])}, {tables.method_label(s['method'])}, training seed "
            f"{s['seed']}{key}: frames at replans (grey), the last executed frame (green: "
            "success, red: failure), then the goal (blue)")


def section_table1(rs: ResultSet, runs: Path, out: Path) -> dict:
    sec = _section_common(rs)
    df = rs.df
    sec["tables"].append(_write_table(tables.table1_spec(df), rs.name, out))
    sec["figures"].append(_fig(figures.table1_figure(df, out, name=f"{rs.name}-sr.png"),
                               "Success rate per env, ours (bars, ± std across training seeds) "
                               "with the published values (ticks).", out))
    for s in figures.episode_strips(runs, df, out, prefix=f"{rs.name}-strip"):
        sec["strips"].append(_fig(s["path"], _strip_caption(s), out))
    return sec


def section_table3(rs: ResultSet, runs: Path, out: Path) -> dict:
    sec = _section_common(rs)
    df = rs.df
    sec["tables"].append(_write_table(tables.table3_spec(df), rs.name, out))
    sec["figures"].append(_fig(figures.table3_figure(df, out, name=f"{rs.name}-sr.png"),
                               "SR by loss set: ours (± std across training seeds) beside the "
                               "published values.", out))
    for s in figures.episode_strips(runs, df, out, prefix=f"{rs.name}-strip", by="tag"):
        sec["strips"].append(_fig(s["path"], _strip_caption(s, "loss set"), out))
    return sec


def section_closeloop(rs: ResultSet, runs: Path, out: Path) -> dict:
    sec = _section_common(rs)
    df = rs.df
    sec["tables"].append(_write_table(tables.closeloop_spec(df), rs.name, out))
    sec["figures"].append(_fig(figures.closeloop_figure(df, out, name=f"{rs.name}.png"),
                               "SR against h per env and macro (bands: ± std across training "
                               "seeds); stars: the paper's macro SR at h=5 and h=25.", out))
    for s in figures.episode_strips(runs, df, out, prefix=f"{rs.name}-strip", by="h"):
        sec["strips"].append(_fig(s["path"], _strip_caption(s, "h"), out))
    return sec


def section_probes(rs: ResultSet, runs: Path, out: Path) -> dict:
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
    for env, method, p in figures.decode_strips(rs.path, out / f"{rs.name}-decode"):
        sec["strips"].append(_fig(p, f"{tables.env_label(env)}, {tables.method_label(method)}: "
                                     "states decoded by the state probe and rendered in the "
                                     "simulator along one validation segment. Rows: the "
                                     "dataset frames (grey border); decoded from the encoded z "
                                     "of every point (black); decoded along the constructed "
                                     "path (black: z at the endpoints, green: z~ between).",
                                 out))
    return sec


BUILDERS = {"table1": section_table1, "table3": section_table3, "closeloop": section_closeloop,
            "probes": section_probes}
HOW_TO = {"table1": "harness run table1 --preset quick",
          "table3": "harness run table3 --preset quick",
          "closeloop": "harness run closeloop --preset quick",
          "probes": "harness run probes --preset quick"}


# --- the report ----------------------------------------------------------------------------------
def build(runs: Path, out: Path | None = None) -> Report:
    """Build the report of ``runs`` into ``out`` (default ``runs/report``)."""
    runs = Path(runs)
    out = Path(out) if out is not None else runs / "report"
    out.mkdir(parents=True, exist_ok=True)
    found = find_results(runs)
    report = Report(out / "index.html")
    parts = []
    for exp in EXPERIMENTS:
        sections = []
        for rs in found[exp]:
            if rs.error and rs.df is None:
                report.errors.append(f"{rs.name}: {rs.error}")
                sections.append({**_section_common(rs), "empty": True})
                continue
            if not _usable(rs):
                sections.append({**_section_common(rs), "empty": True,
                                 "error": rs.error or "no result rows"})
                continue
            try:
                sec = BUILDERS[exp](rs, runs, out)
            except Exception as e:  # one broken result set must not sink the whole report
                report.errors.append(f"{rs.name}: {type(e).__name__}: {e}")
                sec = {**_section_common(rs), "empty": True,
                       "error": f"could not build: {type(e).__name__}: {e}"}
            sec["figures"] = [f for f in sec["figures"] if f]
            sec["strips"] = [f for f in sec["strips"] if f]
            sections.append(sec)
        ok = [s for s in sections if not s.get("empty")]
        (report.present if ok else report.missing).append(exp)
        parts.append({"id": exp, "label": PART_LABEL[exp], "sections": sections,
                      "missing": not ok, "how": HOW_TO[exp]})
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
        "present": [PART_LABEL[p] for p in report.present],
        "missing": [PART_LABEL[p] for p in report.missing],
        "errors": report.errors,
        "missing_figs": missing_figs,
        "has_strips": has_strips,
        "has_decode": has_decode,
        "n_sections": len(all_secs),
        "presets": presets_info(),
        "published": published_context(),
    }
    env = Environment(loader=FileSystemLoader(str(TEMPLATES)),
                      autoescape=select_autoescape(["html"]), trim_blocks=True,
                      lstrip_blocks=True)
    html = env.get_template("index.html").render(**ctx)
    tmp = report.index.with_name("index.html.tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(report.index)
    (out / "report.json").write_text(json.dumps(
        {"present": report.present, "missing": report.missing, "errors": report.errors,
         "generated": ctx["generated"]}, indent=2))
    return report


def build_report(runs: Path, out: Path) -> Path:
    """Build the self-contained report; return the path of ``index.html``."""
    return build(runs, out).index

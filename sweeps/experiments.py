"""The paper's ablations as experiments of stage jobs (``harness run table3|closeloop``).

- **Table 3** (component ablation): RWM trained with each of the five loss sets of
  :data:`sweeps.studies.LOSS_SETS`, on PushT, evaluated under the protocol. One config per loss
  set (``tag`` = loss set name); the dataset is shared.
- **Closed-loop interval**: the same trained RWM evaluated with h in 5, 10, 15, 20, 25
  (``tag`` = ``h5`` .. ``h25``). ``plan.h`` is not part of the model key, so each (env, seed)
  model is trained once and evaluated five times.

As in the paper, ablation models use training seed 3072; a user override of
``eval.train_seeds`` takes precedence. Both write ``<runs>/results/<name>-<preset>/`` with
``episodes.parquet`` (one row per episode, column ``tag``) and ``meta.json``, and print their
table. Jobs of different tags that build the same artifact (the dataset; the model of every h)
are merged, so no artifact is built twice, even by parallel workers.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import pandas as pd

from harness.config import Config, apply_overrides, make_config, to_dict
from harness.experiments import (
    Job,
    cell_jobs,
    collect_episodes,
    protocol_line,
    run_jobs,
    write_results,
)
from harness.progress import console
from harness.runs import dataset_dir, model_dir, read_json
from sweeps.studies import ABLATION_SEED, H_VALUES, LOSS_SETS

TABLE3_ENVS = ["pusht"]
"""Table 3 is PushT only; ``--env`` picks other envs."""
METHOD = "rwm"


def ablation_seeds(cfg: Config, overrides: list[str] | tuple[str, ...]) -> list[int]:
    """[3072] (the paper's ablation seed) unless the user overrides ``eval.train_seeds``."""
    if any(o.split("=", 1)[0].strip() == "eval.train_seeds" for o in overrides or ()):
        return list(cfg.eval.train_seeds)
    return [ABLATION_SEED]


def _envs(envs: list[str] | None, default: list[str] | None) -> list[str]:
    """The given envs, or the experiment's default when none are given."""
    from envs import ENVS, env_name

    if not envs:
        return list(default or ENVS)
    return [env_name(e) for e in envs]


def merge_shared(jobs: list[Job], cfgs: dict[tuple, Config], runs: Path) -> list[Job]:
    """Keep one collect / train job per artifact folder; point the others' dependants at it."""
    canon: dict[tuple, Job] = {}
    remap: dict[tuple, tuple] = {}
    out = []
    for j in jobs:
        if j.kind in ("collect", "train"):
            cfg = cfgs[(j.env, j.tag)]
            folder = dataset_dir(cfg, runs) if j.kind == "collect" else \
                model_dir(cfg, j.method, j.seed, runs)
            first = canon.setdefault((j.kind, folder), j)
            if first is not j:
                remap[j.key] = first.key
                continue
        out.append(replace(j, deps=tuple(remap.get(d, d) for d in j.deps)))
    return out


def _plan(preset: str, envs: list[str], overrides, tags: dict[str, list[str]], runs: Path):
    """cfgs[(env, tag)], the seeds and the merged job list of an ablation."""
    cfgs = {}
    for e in envs:
        base = apply_overrides(make_config(preset, e), list(overrides or []))
        for tag, extra in tags.items():
            cfgs[(e, tag)] = apply_overrides(base, extra)
    seeds = ablation_seeds(cfgs[(envs[0], next(iter(tags)))], overrides)
    jobs: list[Job] = []
    for e in envs:
        for tag in tags:
            jobs += cell_jobs(e, [METHOD], seeds, tag=tag)
    return cfgs, seeds, merge_shared(jobs, cfgs, runs)


def table3_plan(preset: str, envs: list[str] | None, overrides, runs: Path):
    tags = {name: [f"model.loss_int={li}", f"model.loss_enc={le}", f"model.loss_consist={lc}"]
            for name, (li, le, lc) in LOSS_SETS.items()}
    envs = _envs(envs, TABLE3_ENVS)
    return (envs, *_plan(preset, envs, overrides, tags, runs))


def closeloop_plan(preset: str, envs: list[str] | None, overrides, runs: Path):
    envs = _envs(envs, None)
    tags = {f"h{h}": [f"plan.h={h}"] for h in H_VALUES}
    return (envs, *_plan(preset, envs, overrides, tags, runs))


def _meta(name, preset, envs, seeds, cfg, failures, t0, **extra) -> dict:
    return {"experiment": name, "preset": preset, "envs": envs, "methods": [METHOD],
            "train_seeds": seeds, "protocol": protocol_line(cfg, seeds),
            "eval": to_dict(cfg.eval), "plan": to_dict(cfg.plan),
            "failures": {" ".join(map(str, k)): v for k, v in failures.items()},
            "wall_s": round(time.perf_counter() - t0, 1), **extra}


def _report_tail(out: Path) -> None:
    meta = read_json(out / "meta.json", {})
    for k, v in meta.get("failures", {}).items():
        console.print(f"[red]failed cell[/red] {k}: {v}")
    console.print(f"results: {out / 'episodes.parquet'} ({meta.get('wall_s')} s)",
                  highlight=False)


def _published(name: str) -> dict:
    """The paper's numbers from reports.published (shown in their own column)."""
    try:
        from reports import published
    except ModuleNotFoundError as e:
        if e.name != "reports.published":
            raise
        return {}
    return getattr(published, name, {})


# --- Table 3 ------------------------------------------------------------------------------------
def run_table3(*, preset: str, envs: list[str] | None, runs: Path, overrides=None,
               workers: int = 2) -> Path:
    """Table 3: RWM with each loss set; prints loss set x SR (all / hard goals)."""
    t0 = time.perf_counter()
    runs = Path(runs)
    envs, cfgs, seeds, jobs = table3_plan(preset, envs, overrides, runs)
    failures = run_jobs(jobs, cfgs, runs, workers, f"table3 ({preset})")
    df = collect_episodes(jobs, cfgs, runs)
    if len(df):
        flags = df["tag"].map(LOSS_SETS)
        for i, col in enumerate(("loss_int", "loss_enc", "loss_consist")):
            df[col] = flags.map(lambda f, i=i: bool(f[i]))
    cfg = cfgs[(envs[0], "all")]
    meta = _meta("table3", preset, envs, seeds, cfg, failures, t0,
                 loss_sets={k: list(v) for k, v in LOSS_SETS.items()})
    out = write_results(f"table3-{preset}", df, runs, meta)
    console.print(meta["protocol"], highlight=False)
    if len(df):
        print_table3(df, envs, seeds)
    _report_tail(out)
    return out


def print_table3(df: pd.DataFrame, envs: list[str], seeds: list[int]) -> None:
    from rich.table import Table

    from reports.aggregate import fmt, sr_table

    paper = _published("TABLE3")
    cells = {}
    for hard in (False, True):
        for r in sr_table(df, keys=("env", "tag"), hard_only=hard).itertuples():
            cells[(r.env, r.tag, hard)] = fmt(r.mean, r.std)
    t = Table(title=f"Table 3: RWM component ablation, SR % (training seeds {seeds})")
    t.add_column("loss set", no_wrap=True)
    for c in ("L_int", "L_enc", "L_consist"):
        t.add_column(c, justify="center")
    for e in envs:
        t.add_column(f"{e} all", justify="right")
        t.add_column(f"{e} hard", justify="right")
    if paper and "pusht" in envs:
        t.add_column("paper PushT", justify="right")
    for name, on in LOSS_SETS.items():
        row = [name, *("x" if f else "" for f in on)]
        for e in envs:
            row += [cells.get((e, name, False), "-"), cells.get((e, name, True), "-")]
        if paper and "pusht" in envs:
            row.append(str(paper.get(name, "-")))
        t.add_row(*row)
    console.print(t)


# --- closed-loop interval ------------------------------------------------------------------------
def run_closeloop(*, preset: str, envs: list[str] | None, runs: Path, overrides=None,
                  workers: int = 2) -> Path:
    """SR for h in 5..25 from one trained RWM per (env, seed); prints env x h with macro."""
    t0 = time.perf_counter()
    runs = Path(runs)
    envs, cfgs, seeds, jobs = closeloop_plan(preset, envs, overrides, runs)
    failures = run_jobs(jobs, cfgs, runs, workers, f"closeloop ({preset})")
    df = collect_episodes(jobs, cfgs, runs)
    cfg = cfgs[(envs[0], f"h{H_VALUES[0]}")]
    meta = _meta("closeloop", preset, envs, seeds, cfg, failures, t0, h=list(H_VALUES))
    meta["protocol"] = meta["protocol"].replace(f"h={cfg.plan.h}", f"h={list(H_VALUES)}")
    out = write_results(f"closeloop-{preset}", df, runs, meta)
    console.print(meta["protocol"], highlight=False)
    if len(df):
        print_closeloop(df, envs, seeds)
    _report_tail(out)
    return out


def print_closeloop(df: pd.DataFrame, envs: list[str], seeds: list[int]) -> None:
    from rich.table import Table

    from reports.aggregate import ENV_ORDER, fmt, sr_table

    paper = _published("CLOSELOOP_MACRO")
    hs = sorted(df["h"].unique())
    rows = [e for e in ENV_ORDER if e in envs] + [e for e in envs if e not in ENV_ORDER]
    for label, hard in (("all goals", False), ("hard goals", True)):
        long = sr_table(df, keys=("env", "h"), hard_only=hard)
        cells = {(r.env, int(r.h)): fmt(r.mean, r.std) for r in long.itertuples()}
        t = Table(title=f"Closed-loop interval h: RWM SR % ({label}), training seeds {seeds}")
        t.add_column("env")
        for h in hs:
            t.add_column(f"h={h}", justify="right")
        for e in rows + ["macro"]:
            t.add_row(e, *[cells.get((e, int(h)), "-") for h in hs])
        if paper and not hard:
            t.add_row("paper macro", *[str(paper.get(int(h), "-")) for h in hs])
        console.print(t)

"""``harness sweep``: run or continue an Optuna study over the harness pipeline (sweeps/)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from harness.config import DEFAULT_PRESET, PRESETS


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def print_summary(res) -> None:
    """The best trial and a table of every trial of a sweep result."""
    import math

    from optuna.trial import TrialState
    from rich.console import Console
    from rich.table import Table

    from sweeps.storage import dashboard_command, redact

    con = Console()
    study, rec = res.study, res.recovery
    trials = study.get_trials(deepcopy=False)
    count = {s: sum(t.state == s for t in trials) for s in TrialState}
    for note in res.notes:
        con.print(f"note: {note}", highlight=False)
    if rec.stale:
        con.print(f"recovered: trials {rec.stale} of dead workers marked FAIL", highlight=False)
    if rec.retried:
        con.print(f"re-asked {len(rec.retried)} trial(s) that had failed or never ran",
                  highlight=False)
    for i, code in enumerate(res.exitcodes):
        if code:
            con.print(f"[red]worker {i} exited with code {code}[/red]")
    params = list(res.definition.space)
    con.print(f"study {res.key}: {count[TrialState.COMPLETE]} complete, "
              f"{count[TrialState.PRUNED]} pruned, {count[TrialState.FAIL]} failed, "
              f"{count[TrialState.RUNNING]} running, {count[TrialState.WAITING]} waiting "
              f"(target {res.n_target} complete or pruned)", highlight=False)
    t = Table(title=f"trials of {res.key}")
    for c in ["#", "state", "SR %", *params, "seeds", "time s"]:
        t.add_column(c, justify="left" if c in ("state", *params) else "right")
    for tr in trials:
        p = tr.params or tr.system_attrs.get("fixed_params", {})
        dur = (tr.datetime_complete - tr.datetime_start).total_seconds() \
            if tr.datetime_complete and tr.datetime_start else math.nan
        val = tr.value if tr.value is not None else (
            list(tr.intermediate_values.values())[-1] if tr.intermediate_values else None)
        t.add_row(str(tr.number), tr.state.name.lower(),
                  "-" if val is None else f"{val:.1f}", *[_fmt(p.get(k, "")) for k in params],
                  str(len(tr.intermediate_values)), "-" if math.isnan(dur) else f"{dur:.0f}")
    con.print(t)
    done = [tr for tr in trials if tr.state == TrialState.COMPLETE]
    if done:
        best = study.best_trial
        con.print(f"best trial {best.number}: SR {best.value:.1f}% with "
                  + ", ".join(f"{k}={_fmt(v)}" for k, v in best.params.items()), highlight=False)
    else:
        con.print("no complete trial yet", highlight=False)
    con.print(f"macro SR over {', '.join(res.definition.envs)} (method "
              f"{res.definition.method}); storage {redact(res.storage)}; trials table "
              f"{res.folder / 'trials.csv'}; {res.wall_s} s", highlight=False)
    con.print(f"watch: {dashboard_command(res.storage)}", highlight=False)


def register(app: typer.Typer, bench_app: typer.Typer, *, guarded, config, runs) -> None:
    @app.command("sweep")
    @guarded
    def sweep(
        study: Annotated[str, typer.Option("--study", help="Study name (see --list).")] = "default",
        preset: Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")]
        = DEFAULT_PRESET,
        n_trials: Annotated[int | None, typer.Option(
            "--n-trials", help="Total COMPLETE+PRUNED trials wanted (default: the grid size, "
                               "or 20 for a TPE study). Trials already in storage count.")] = None,
        storage: Annotated[str | None, typer.Option(
            "--storage", help="RDB URL (postgresql://, mysql://, sqlite:///) shared by workers "
                              "on many machines, or a journal file path (default: "
                              "<runs>/sweeps/<study>-<preset>/journal.log).")] = None,
        workers: Annotated[int, typer.Option(
            "--workers", help="Worker processes on this machine (one torch thread each).")] = 2,
        env: Annotated[list[str] | None, typer.Option(
            "--env", help="Envs of the objective (default: the study's).")] = None,
        set_: Annotated[list[str] | None, typer.Option(
            "--set", help="Config override for every trial (repeatable).")] = None,
        runs_dir: Annotated[Path | None, typer.Option(
            "--runs", help="Root of all artifacts (default $HARNESS_RUNS, else runs/).")] = None,
        list_: Annotated[bool, typer.Option("--list", help="List the studies and exit.")]
        = False,
    ):
        """Run an Optuna study over the pipeline; rerunning the same command continues it."""
        from harness.cli import UsageError
        from sweeps.studies import STUDIES, get_study
        from sweeps.worker import run_sweep

        if list_:
            for s in STUDIES.values():
                space = "; ".join(f"{k} in {v}" for k, v in s.space.items())
                kind = f"grid of {s.grid_size}" if s.is_grid else "TPE"
                typer.echo(f"{s.name}: {s.description} [{kind}; envs {', '.join(s.envs)}; "
                           f"{space}]")
            return
        if preset not in PRESETS:
            raise UsageError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        get_study(study)  # unknown or bad study: one line, exit 2
        res = run_sweep(study, preset=preset, n_trials=n_trials, storage=storage,
                        workers=workers, runs=runs(runs_dir), envs=env,
                        overrides=list(set_ or []))
        print_summary(res)

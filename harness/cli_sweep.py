"""What ``harness sweep`` prints (part of the CLI): the best trial and a table of every trial."""

from __future__ import annotations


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

"""What ``harness sweep`` shows (part of the CLI): live progress while the workers run, then the
best trial, a table of every trial and, when the study did not reach its target, why.

Progress is drawn with rich in the style of ``harness run`` (a bar for the sweep, a line per
running trial with its stage and ETA); when stderr is not a terminal it is one line per update
(a trial started, finished or changed stage, or the best value changed) and one a minute while
nothing changes.
"""

from __future__ import annotations

import time

from harness.progress import console


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _params(p: dict) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in p.items())


def _dur(s: float | None, at_least: bool = False) -> str:
    """``m:ss`` or ``h:mm:ss``; ``?`` when unknown; a ``+`` when it is a lower bound."""
    if s is None:
        return "?"
    s = int(round(s))
    out = f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else \
        f"{s // 60}:{s % 60:02d}"
    return out + ("+" if at_least else "")


class SweepView:
    """``progress`` callback of :func:`sweeps.run.run_sweep`: ``with SweepView() as view:
    run_sweep(..., progress=view)``."""

    HEARTBEAT_S = 60.0

    def __init__(self, live: bool | None = None):
        self.live = console.is_terminal if live is None else live
        self._progress = None
        self._tasks: dict[int | str, int] = {}
        self._last: tuple | None = None
        self._last_t = 0.0

    def __enter__(self):
        if self.live:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("[bold]{task.description}"), BarColumn(bar_width=24),
                TextColumn("{task.fields[count]}"), TimeElapsedColumn(),
                TextColumn("eta {task.fields[eta]}"), TextColumn("{task.fields[info]}"),
                console=console, transient=False)
            self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)
        return False

    @staticmethod
    def summary(st) -> str:
        best = "none yet" if st.best is None else \
            f"{st.best[1]:.1f} (#{st.best[0]}: {_params(st.best[2])})"
        return (f"{st.done}/{st.n_target} done ({st.complete} complete, {st.pruned} pruned, "
                f"{st.failed} failed), {len(st.running)} running, {st.waiting} waiting; "
                f"best {best}")

    @staticmethod
    def trial_line(r) -> str:
        frac = "" if r.fraction is None else f" {100 * r.fraction:.0f}%"
        return (f"#{r.number} {r.stage} [{r.index + 1}/{r.stages}]{frac} eta "
                f"{_dur(r.eta_s, r.eta_partial)} ({_params(r.params)})")

    def __call__(self, st) -> None:
        if self._progress is not None:
            self._draw(st)
            return
        sig = (st.done, st.failed, st.waiting, st.best and st.best[0],
               tuple((r.number, r.stage) for r in st.running))
        now = time.monotonic()
        if sig == self._last and now - self._last_t < self.HEARTBEAT_S:
            return
        self._last, self._last_t = sig, now
        parts = [f"sweep {st.key}: {self.summary(st)}; eta {_dur(st.eta_s, st.eta_partial)}"]
        parts += [self.trial_line(r) for r in st.running]
        console.print(" | ".join(parts), highlight=False, soft_wrap=True)

    def _draw(self, st) -> None:
        p = self._progress
        best = self.summary(st).split("; ", 1)[1]
        if "sweep" not in self._tasks:
            self._tasks["sweep"] = p.add_task(f"sweep {st.key}", total=st.n_target,
                                              count="", eta="", info="")
        p.update(self._tasks["sweep"], completed=st.done, count=f"{st.done}/{st.n_target}",
                 eta=_dur(st.eta_s, st.eta_partial),
                 info=f"{best}; {len(st.running)} running, {st.waiting} waiting, "
                      f"{st.failed} failed")
        running = {r.number: r for r in st.running}
        for n in [n for n in self._tasks if n != "sweep" and n not in running]:
            p.remove_task(self._tasks.pop(n))
        for n, r in running.items():
            if n not in self._tasks:
                self._tasks[n] = p.add_task(f"  trial #{n}", total=1.0, count="", eta="",
                                            info="")
            p.update(self._tasks[n], completed=r.fraction or 0.0,
                     eta=_dur(r.eta_s, r.eta_partial),
                     count=f"stage {r.index + 1}/{r.stages}",
                     info=f"{r.stage} ({_params(r.params)})")


def print_summary(res) -> None:
    """The best trial and a table of every trial of a sweep result; why the target was not
    reached, when it was not."""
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
        con.print(f"recovered: trials {rec.stale} of dead workers marked FAIL and queued again",
                  highlight=False)
    if rec.retried:
        con.print(f"re-asked {len(rec.retried)} trial(s) that had failed or were lost",
                  highlight=False)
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
    if res.logs:
        con.print(f"worker logs: {res.logs[0].parent}", highlight=False)
    con.print(f"watch: {dashboard_command(res.storage)}", highlight=False)


def exit_code(res) -> int:
    """0 when the study reached its target; 128 + the signal when one stopped the run; else 1.
    What stopped short is printed, on stderr."""
    import signal

    if res.interrupted:
        name = signal.Signals(res.interrupted).name
        console.print(f"interrupted by {name}: finished trials are kept, interrupted ones are "
                      f"queued again; rerun the same command to continue", highlight=False)
        return 128 + res.interrupted
    if res.complete:
        return 0
    console.print(f"[red]study {res.key} did not reach its target:[/red]")
    for why in res.reasons:
        console.print(f"  {why}", highlight=False)
    console.print("rerun the same command to retry failed and lost trials"
                  + (f" (worker logs: {res.logs[0].parent})" if res.logs else ""),
                  highlight=False)
    return 1


def run(**kwargs) -> int:
    """``harness sweep``: run the study with a live view, print the summary; the exit code."""
    from sweeps.run import run_sweep

    with SweepView() as view:
        res = run_sweep(**kwargs, progress=view)
    print_summary(res)
    return exit_code(res)

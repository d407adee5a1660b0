"""``harness bench plan``: planning latency of RWM, LeWM CEM and GC-IDM (``harness.bench_plan``).

Registered by ``harness.cli._register_plugins``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app, bench_app, *, guarded, config, runs) -> None:
    """Add ``bench plan`` to ``bench_app`` (``config(env, preset, overrides)`` resolves and
    validates a config; ``runs(path)`` resolves the runs root)."""

    @bench_app.command("plan")
    @guarded
    def bench_plan_cmd(
        env: Annotated[str, typer.Option("--env", help="pusht, tworoom, cube or reacher.")]
        = "tworoom",
        preset: Annotated[str, typer.Option("--preset", help="smoke, quick or paper (the "
                                            "encoder size and CEM budget).")] = "quick",
        batch: Annotated[int, typer.Option("--batch", help="Episodes per planner call for the "
                                           "batched measurement (also measured: 1).")] = 10,
        repeats: Annotated[int, typer.Option("--repeats", help="Timed calls per cell (median "
                                             "reported, after one warm-up).")] = 5,
        set_: Annotated[list[str] | None, typer.Option("--set", help="Config override, e.g. "
                                                       "--set plan.cem_samples=100.")] = None,
        device: Annotated[str, typer.Option("--device", help="torch device.")] = "cpu",
        threads: Annotated[int, typer.Option("--threads", help="torch threads (0: torch's "
                                             "default).")] = 0,
        runs_dir: Annotated[Path | None, typer.Option("--runs", help="If given, also write the "
                                                      "rows to RUNS/bench/.")] = None,
    ):
        """Latency per replan and per executed env step of RWM, LeWM CEM and GC-IDM, with ratios
        against RWM (untrained modules of the preset's size; no dataset needed)."""
        from harness.bench_plan import bench_plan

        if batch < 1 or repeats < 1:
            raise typer.BadParameter("--batch and --repeats must be >= 1")
        cfg = config(env, preset, set_)
        bench_plan(cfg.env, preset, episodes_batch=batch, repeats=repeats,
                   runs=runs(runs_dir) if runs_dir is not None else None, cfg=cfg,
                   device=device, threads=threads)

"""``harness report``: build the HTML report (tables, figures, provenance) from a runs folder.

Registered by ``harness.cli`` through its plugin hook. The report reads result files only; it
imports neither torch nor the models.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app, bench_app, *, guarded, config, runs) -> None:
    """Add the ``report`` command to ``app``."""

    @app.command("report")
    @guarded
    def report_cmd(
        runs_dir: Annotated[Path | None, typer.Option(
            "--runs", help="Root of all artifacts (default $HARNESS_RUNS, else runs/).")] = None,
        out: Annotated[Path | None, typer.Option(
            "--out", help="Report folder (default <runs>/report).")] = None,
    ):
        """Build index.html (self-contained) plus the .md/.tex tables and PNG figures."""
        from reports.html import PART_LABEL, build

        root = runs(runs_dir)
        rep = build(root, out if out is not None else root / "report")
        typer.echo(f"report: {rep.index}")
        if rep.present:
            typer.echo("present: " + ", ".join(PART_LABEL[p] for p in rep.present))
        if rep.missing:
            typer.echo("missing (no results yet): " + ", ".join(PART_LABEL[p]
                                                                for p in rep.missing))
        for e in rep.errors:
            typer.echo(f"could not read {e}", err=True)

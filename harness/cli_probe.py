"""``harness probe``: probe one trained encoder (training what is missing), print the R^2 table,
write the parquet and the decoding strip. Registered by ``harness.cli._register_plugins``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from harness.config import DEFAULT_PRESET, PRESETS


def register(app, bench_app, *, guarded, config, runs) -> None:
    @app.command("probe")
    @guarded
    def probe_cmd(
        env: Annotated[str, typer.Option("--env", help="pusht, tworoom, cube or reacher.")],
        method: Annotated[str, typer.Option("--method", help="Encoder to probe: rwm or "
                                            "lewm.")] = "rwm",
        preset: Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")]
        = DEFAULT_PRESET,
        seed: Annotated[int, typer.Option("--seed", help="Training seed of the model.")] = 0,
        set_: Annotated[list[str] | None, typer.Option("--set", help="Override, e.g. --set "
                                                       "probe.epochs=3 (repeatable).")] = None,
        runs_dir: Annotated[Path | None, typer.Option("--runs", help="Root of all artifacts "
                                                      "(default $HARNESS_RUNS, else runs/).")]
        = None,
    ):
        """Frozen-encoder state and action probes (R^2 on an episode-split validation set),
        on z and on the constructed z~, and the physical-state decoding strip."""
        from harness.config import ConfigError
        from harness.logs import quiet_libraries
        from models.train import TrainingFailed
        from probes.run import PROBE_METHODS, _check_method, print_table, probe

        if method not in PROBE_METHODS:
            raise ConfigError(f"unknown probe method {method!r}; choose from "
                              f"{', '.join(PROBE_METHODS)}")
        cfg = config(env, preset, set_)
        _check_method(method)
        root = runs(runs_dir)
        quiet_libraries()
        try:
            df = probe(cfg, method, seed, root)
        except TrainingFailed as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from None
        print_table(df, f"probe R^2: {cfg.env} {method} seed {seed} ({cfg.preset})")
        folder = root / "probes" / f"{cfg.env}-{method}-s{seed}-{df['config_hash'].iloc[0]}"
        typer.echo(f"results: {folder / 'probes.parquet'}")
        typer.echo(f"decoding strip: {folder / 'decode.png'}")

"""The ``harness`` command. It parses arguments and calls plain functions of the library.

Bad input (unknown env, preset, method, override key, bad value) is one line on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Annotated

os.environ.setdefault("MUJOCO_GL", "egl")

import typer  # noqa: E402

from harness.config import (  # noqa: E402
    DEFAULT_PRESET,
    PRESETS,
    ConfigError,
    apply_overrides,
    make_config,
)

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Reproduce the Representation World Model paper: collect, train, "
                       "evaluate, probe, sweep, report.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print their figures.")
app.add_typer(bench_app, name="bench")


class UsageError(ValueError):
    """Bad command-line input that is not a config error."""


def fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def guarded(fn):
    """Turn bad-input exceptions into one line and exit code 2."""
    from envs.dataset import DatasetError

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ConfigError, UsageError) as e:
            fail(str(e))
        except DatasetError as e:
            fail(f"dataset: {e}")
        except KeyboardInterrupt:
            typer.echo("interrupted: completed artifacts are kept; rerun the same command to "
                       "resume", err=True)
            raise typer.Exit(130) from None

    return wrapper


RunsOpt = Annotated[Path | None, typer.Option("--runs", help="Root of all artifacts "
                                              "(default $HARNESS_RUNS, else runs/).")]
PresetOpt = Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override, e.g. "
                                                  "--set train.lr=1e-3 (repeatable).")]
EnvOpt = Annotated[str, typer.Option("--env", help="pusht, tworoom, cube or reacher.")]


def _config(env: str, preset: str, overrides: list[str] | None):
    from envs import ENVS

    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if env not in ENVS and env not in ENVS.values():
        raise ConfigError(f"unknown env {env!r}; choose from {', '.join(ENVS)}")
    return apply_overrides(make_config(preset, env), overrides or [])


def _runs(runs: Path | None) -> Path:
    from harness.runs import runs_root

    return runs_root(runs)


@app.command()
@guarded
def collect(env: EnvOpt, preset: PresetOpt = DEFAULT_PRESET, set_: SetOpt = None,
            runs: RunsOpt = None):
    """Collect the offline dataset of one env (skipped when a complete one exists)."""
    from envs.dataset import TrajectoryDataset
    from harness.pipeline import ensure_dataset

    cfg = _config(env, preset, set_)
    out = ensure_dataset(cfg, _runs(runs))
    ds = TrajectoryDataset(out, verify=False)
    m = ds.manifest
    typer.echo(f"{cfg.env}: {m['episodes']} episodes, {m['env_steps']} env steps, "
               f"{m['bytes'] / 1e6:.1f} MB, collected in {m['collect_wall_s']} s -> {out}")
    if cfg.env == "pusht":
        from envs.pusht import block_motion_stats

        st = block_motion_stats(ds.state, ds.episode)
        typer.echo("pusht block motion: " + ", ".join(f"{k}={v:.3f}" for k, v in st.items()))


@app.command("config")
@guarded
def show_config(env: EnvOpt = "pusht", preset: PresetOpt = DEFAULT_PRESET, set_: SetOpt = None):
    """Print the resolved config of an env and preset, with the meaning of every field."""
    from rich.console import Console
    from rich.table import Table

    from harness.config import SECTIONS, describe

    cfg = _config(env, preset, set_)
    con = Console()
    for section in SECTIONS:
        t = Table(title=f"{section} ({cfg.env}, {cfg.preset})", show_lines=False)
        t.add_column("field")
        t.add_column("value")
        t.add_column("meaning", overflow="fold")
        sub = getattr(cfg, section)
        for name, _default, doc in describe(section):
            t.add_row(f"{section}.{name}", repr(getattr(sub, name)), doc)
        con.print(t)


@bench_app.command("collect")
@guarded
def bench_collect(env: Annotated[list[str] | None, typer.Option("--env")] = None,
                  steps: int = 400, resolution: int = 64, workers: int = 2):
    """Env steps/s with rendering, per env, with one process and with several."""
    from harness.bench import bench_collect as run

    run(envs=env, steps=steps, resolution=resolution, workers=workers)


def main():  # console-script entry point
    try:
        app()
    except SystemExit as e:
        sys.exit(e.code)


if __name__ == "__main__":
    main()

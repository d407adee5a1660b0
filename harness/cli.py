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
from harness.logs import quiet_libraries  # noqa: E402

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
    from envs.provenance import format_provenance

    for line in format_provenance(m.get("provenance", {"policy": m.get("policy")})):
        typer.echo(f"  {line}")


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


MethodOpt = Annotated[str, typer.Option("--method", help="rwm, lewm or gcidm (eval also: "
                                        "random, noop).")]


@app.command("train")
@guarded
def train_cmd(env: EnvOpt, method: MethodOpt = "rwm", preset: PresetOpt = DEFAULT_PRESET,
              seed: Annotated[int, typer.Option("--seed", help="Training seed.")] = 0,
              set_: SetOpt = None, runs: RunsOpt = None):
    """Train a model (resumes an interrupted run; a finished run is not retrained)."""
    from harness.config import METHODS
    from harness.pipeline import ensure_model
    from harness.runs import read_json
    from models.train import TrainingFailed

    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    cfg = _config(env, preset, set_)
    quiet_libraries()
    try:
        out = ensure_model(cfg, method, seed, _runs(runs))
    except TrainingFailed as e:
        fail(str(e), code=1)
    summ = read_json(out / "summary.json", {})
    keys = [k for k in summ if k.startswith("val/")]
    typer.echo(f"{cfg.env} {method} seed {seed}: {summ.get('steps')} steps in "
               f"{summ.get('wall_s')} s; " + ", ".join(f"{k}={summ[k]:.4f}" for k in keys))
    typer.echo(f"run folder: {out}")


@app.command("eval")
@guarded
def eval_cmd(env: EnvOpt, method: MethodOpt = "rwm", preset: PresetOpt = DEFAULT_PRESET,
             seed: Annotated[int | None, typer.Option("--seed", help="Training seed (default: "
                                                      "every eval.train_seeds).")] = None,
             set_: SetOpt = None, runs: RunsOpt = None):
    """Evaluate a method under the protocol (trains what is missing) and print its SR."""
    import pandas as pd

    from harness.config import METHODS, REFERENCE_METHODS
    from harness.experiments import protocol_line
    from harness.pipeline import evaluate
    from models.train import TrainingFailed
    from reports.aggregate import sr_table, wide

    if method not in METHODS + REFERENCE_METHODS:
        raise UsageError(f"unknown method {method!r}; choose from "
                         f"{', '.join(METHODS + REFERENCE_METHODS)}")
    cfg = _config(env, preset, set_)
    seeds = [seed] if seed is not None else list(cfg.eval.train_seeds)
    root = _runs(runs)
    quiet_libraries()
    try:
        dirs = [evaluate(cfg, method, s, root) for s in seeds]
    except TrainingFailed as e:
        fail(str(e), code=1)
    df = pd.concat([pd.read_parquet(d / "episodes.parquet") for d in dirs])
    typer.echo(protocol_line(cfg, seeds))
    for label, hard in (("all goals", False), ("hard goals", True)):
        typer.echo(f"SR % ({label}):")
        typer.echo(wide(sr_table(df, hard_only=hard)).to_string())
    for d in dirs:
        typer.echo(f"results: {d / 'episodes.parquet'}")


EXPERIMENTS = ("table1", "table3", "closeloop", "probes")


@app.command("run")
@guarded
def run_cmd(experiment: Annotated[str, typer.Argument(help=", ".join(EXPERIMENTS))],
            preset: PresetOpt = DEFAULT_PRESET,
            env: Annotated[list[str] | None, typer.Option("--env", help="Restrict to these "
                                                          "envs (repeatable).")] = None,
            method: Annotated[list[str] | None, typer.Option("--method", help="Restrict to "
                                                             "these methods.")] = None,
            set_: SetOpt = None, runs: RunsOpt = None,
            workers: Annotated[int, typer.Option(help="Parallel stage processes.")] = 2):
    """Run an experiment end to end (collect, train, evaluate), skipping completed stages."""
    from envs import ENVS, env_name
    from harness.config import METHODS

    if experiment not in EXPERIMENTS:
        raise UsageError(f"unknown experiment {experiment!r}; choose from {', '.join(EXPERIMENTS)}")
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    try:
        envs = [env_name(e) for e in (env or list(ENVS))]
    except ValueError as e:
        raise UsageError(str(e)) from None
    for m in method or []:
        if m not in METHODS:
            raise UsageError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    for e in envs:  # validate overrides before any work starts
        _config(e, preset, set_)
    from harness.experiments import run_experiment

    out = run_experiment(experiment, preset=preset, envs=envs if env else None,
                         methods=list(method or METHODS),
                         runs=_runs(runs), overrides=list(set_ or []), workers=workers)
    from harness.runs import read_json

    failed = read_json(Path(out) / "meta.json", {}).get("failures") or {}
    if failed:
        fail(f"{len(failed)} cell(s) failed (listed above); completed cells are kept", code=1)


@bench_app.command("collect")
@guarded
def bench_collect(env: Annotated[list[str] | None, typer.Option("--env")] = None,
                  steps: int = 400, resolution: int = 64, workers: int = 2):
    """Env steps/s with rendering, per env, with one process and with several."""
    from harness.bench import bench_collect as run

    run(envs=env, steps=steps, resolution=resolution, workers=workers)


@bench_app.command("train")
@guarded
def bench_train_cmd(env: EnvOpt = "pusht", preset: PresetOpt = DEFAULT_PRESET,
                    steps: int = 20, threads: int = 1, set_: SetOpt = None,
                    runs: RunsOpt = None):
    """Training samples/s through Lightning vs a plain torch loop (same model), peak memory."""
    from harness.bench import bench_train

    _config(env, preset, set_)
    bench_train(env=env, preset=preset, steps=steps, threads=threads, runs=runs,
                overrides=list(set_ or []))


def _register_plugins() -> None:
    """Commands that live in their own modules (probe, sweep, report) register themselves."""
    import importlib

    for mod in ("harness.cli_bench", "harness.cli_probe", "harness.cli_sweep",
                "harness.cli_report"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise
            continue
        m.register(app, bench_app, guarded=guarded, config=_config, runs=_runs)


_register_plugins()


def main():  # console-script entry point
    try:
        app()
    except SystemExit as e:
        sys.exit(e.code)


if __name__ == "__main__":
    main()

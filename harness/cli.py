"""The ``harness`` command. It parses arguments and calls plain functions of the library; it is
the only code that imports ``sweeps`` and ``reports``.

Bad input (unknown env, preset, method, experiment, override key, bad value, a bad option, a runs
folder that is a file or not writable) and anything the user must fix before the same command
can go on (a damaged dataset or checkpoint, a full disk) is one line on stderr and exit code 2,
never a traceback; a failed cell is exit code 1 (completed cells kept). Ctrl-C and SIGTERM stop
the command and its workers promptly, keeping what is complete (exit code 130 or 143).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from envs import BUILTIN_ENVS
from harness.config import (
    DEFAULT_PRESET,
    LIBERO_ENV,
    PRESETS,
    ConfigError,
    apply_overrides,
    describe,
    make_config,
)
from harness.logs import quiet_libraries
from models.methods import BUILTIN_METHODS, LIBERO_METHODS, LIBERO_REFERENCES, REFERENCES


class OneLineErrors(TyperGroup):
    """Usage errors of the command line (a bad option value, an unknown option) as one line
    and exit code 2 as well, instead of the usage box."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except typer.Abort:
            typer.echo("aborted", err=True)
            rv = 1
        except Exception as e:  # click's UsageError family (typer vendors click)
            if not (hasattr(e, "format_message") and hasattr(e, "exit_code")):
                raise
            if type(e).__name__ == "NoArgsIsHelpError":
                typer.echo(e.format_message())
            else:
                typer.echo(f"error: {' '.join(e.format_message().split())}", err=True)
            rv = e.exit_code
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  cls=OneLineErrors,
                  help="Reproduce the Representation World Model paper: collect, train, "
                       "evaluate, probe, sweep, report.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that print their figures.")
app.add_typer(bench_app, name="bench")
from harness.cli_libero import libero_app  # noqa: E402

app.add_typer(libero_app, name="libero")


class UsageError(ValueError):
    """Bad command-line input that is not a config error."""


def fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def guarded(fn):
    """Turn bad input, damaged inputs and a full disk into one line and exit code 2; Ctrl-C and
    SIGTERM into one line and 130 or 143."""
    from envs.dataset import DatasetError
    from envs.files import ArtifactError, DiskFull, disk_full, is_disk_full
    from envs.procs import last_signal
    from harness.runs import RunsFolderError
    from harness.scheduler import Fatal

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from envs.plugins import ERRORS

        for line in ERRORS if fn.__name__ not in ("methods_cmd", "envs_cmd") else ():
            typer.echo(f"warning: {line}", err=True)  # the built-in rows still run
        try:
            return fn(*args, **kwargs)
        except DatasetError as e:
            fail(f"dataset: {_one_line(e)}")
        except (ConfigError, UsageError, RunsFolderError, Fatal, DiskFull, ArtifactError) as e:
            fail(_one_line(e))
        except KeyboardInterrupt:
            typer.echo("interrupted: completed artifacts are kept; rerun the same command to "
                       "resume", err=True)
            raise typer.Exit(128 + last_signal()) from None
        except OSError as e:
            if is_disk_full(e):
                fail(_one_line(disk_full(e.filename or "the runs folder")))
            raise

    return wrapper


RunsOpt = Annotated[Path | None, typer.Option("--runs", help="Root of all artifacts "
                                              "(default $HARNESS_RUNS, else runs/).")]
PresetOpt = Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Override, e.g. "
                                                  "--set train.lr=1e-3 (repeatable).")]
EnvOpt = Annotated[str, typer.Option("--env", help=f"{', '.join(BUILTIN_ENVS)} or {LIBERO_ENV} "
                                      "(Table 2).")]
MethodOpt = Annotated[str, typer.Option(
    "--method", help=f"{', '.join(BUILTIN_METHODS)} (eval also: {', '.join(REFERENCES)}); "
                     f"on {LIBERO_ENV}: {', '.join(LIBERO_METHODS)} (eval also: "
                     f"{', '.join(LIBERO_REFERENCES)}).")]
EnvsOpt = Annotated[list[str] | None, typer.Option("--env", help="Restrict to these envs "
                                                   "(repeatable).")]


def _config(env: str, preset: str, overrides: list[str] | None):
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    return apply_overrides(make_config(preset, env), overrides or [])


def _runs(runs: Path | None, create: bool = True) -> Path:
    from harness.runs import runs_root

    return runs_root(runs, create=create)


def _seed_override(seed: int | None) -> list[str]:
    if seed is not None and seed < 0:
        raise UsageError(f"--seed must be >= 0, got {seed}")
    return [] if seed is None else [f"eval.train_seeds={seed}"]


def _positive(**values: int) -> None:
    for name, v in values.items():
        if v < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {v}")


def _build(jobs, root: Path) -> Path:
    """Run a cell's jobs in this process; a failure is exit code 1 with its reason."""
    from harness.scheduler import run_jobs

    failures = run_jobs(jobs, root)
    if failures:
        fail("; ".join(f"{k}: {v}" for k, v in failures.items()), code=1)
    return jobs[-1].folder


def _run_experiment(name: str, root: Path, workers: int, cluster=None, **kw) -> Path:
    """Plan and run an experiment, print its tables (``reports.tables``); exit code 1 when a
    cell failed."""
    from harness.experiments import plan, run
    from harness.runs import artifact_lock
    from reports import results, tables
    from reports.render import to_text

    p = plan(name, runs=root, **kw)
    quiet_libraries()
    # one command at a time builds a results folder: a second identical command waits (and says
    # so), then finds every artifact built and writes the same rows and meta.json
    with artifact_lock(p.out):
        out = run(p, root, workers=workers, cluster=cluster)
    rs = results.read(out)
    typer.echo(tables.protocol_line(rs.meta))
    if rs.usable:
        for t in tables.experiment_tables(rs.df, rs.meta, published=False):
            typer.echo(to_text(t))
    failures = rs.meta["failures"]
    for k, v in failures.items():
        typer.echo(f"failed cell {k}: {v}", err=True)
    typer.echo(f"results: {out / rs.meta['rows']} ({rs.meta['wall_s']} s)")
    if failures:
        fail(f"{len(failures)} job(s) failed (listed above); completed cells are kept", code=1)
    return out


# --- the stages ----------------------------------------------------------------------------------
@app.command()
@guarded
def collect(env: EnvOpt, preset: PresetOpt = DEFAULT_PRESET, set_: SetOpt = None,
            runs: RunsOpt = None):
    """Collect the offline dataset of one env (skipped when a complete one exists)."""
    from envs.dataset import TrajectoryDataset
    from harness.scheduler import cell_jobs

    cfg = _config(env, preset, set_)
    root = _runs(runs)
    out = _build(cell_jobs(cfg, "", 0, root, "collect"), root)
    ds = TrajectoryDataset(out)  # its shards checked (a damaged one is one line, exit 2)
    m = ds.manifest
    typer.echo(f"{cfg.env}: {m['episodes']} episodes, {m['env_steps']} env steps, "
               f"{m['bytes'] / 1e6:.1f} MB, policy {m['policy']}, collected in "
               f"{m['collect_wall_s']} s -> {out}")
    from envs.provenance import format_provenance

    for line in format_provenance(m.get("provenance", {"policy": m.get("policy")})):
        typer.echo(f"  {line}")


@app.command("config")
@guarded
def show_config(env: EnvOpt = "pusht", preset: PresetOpt = DEFAULT_PRESET, set_: SetOpt = None):
    """Print the resolved config of an env and preset, with the meaning of every field."""
    from rich.console import Console
    from rich.table import Table

    cfg = _config(env, preset, set_)
    con = Console()
    for section in (k for k in type(cfg).model_fields if k not in ("env", "preset")):
        t = Table(title=f"{section} ({cfg.env}, {cfg.preset})", show_lines=False)
        t.add_column("field")
        t.add_column("value")
        t.add_column("meaning", overflow="fold")
        sub = getattr(cfg, section)
        for name, doc in describe(section, type(cfg)):
            t.add_row(f"{section}.{name}", repr(getattr(sub, name)), doc)
        con.print(t)


@app.command("train")
@guarded
def train_cmd(env: EnvOpt, method: MethodOpt = "rwm", preset: PresetOpt = DEFAULT_PRESET,
              seed: Annotated[int, typer.Option("--seed", help="Training seed.")] = 0,
              set_: SetOpt = None, runs: RunsOpt = None):
    """Train a model (collecting its dataset first; resumes an interrupted run; a finished run is
    not retrained)."""
    from envs.files import read_json
    from harness.scheduler import cell_jobs
    from models.methods import LIBERO_METHODS, METHODS

    valid = LIBERO_METHODS if env == LIBERO_ENV else METHODS
    if method not in valid:
        raise UsageError(f"unknown method {method!r} for {env}; choose from {', '.join(valid)}")
    _seed_override(seed)
    cfg = _config(env, preset, set_)
    root = _runs(runs)
    quiet_libraries()
    out = _build(cell_jobs(cfg, method, seed, root, "train"), root)
    summ = read_json(out / "summary.json", {})
    summ = summ if isinstance(summ, dict) else {}
    keys = [k for k in summ if k.startswith("val/")]
    typer.echo(f"{cfg.env} {method} seed {seed}: {summ.get('steps')} steps in "
               f"{summ.get('wall_s')} s on {summ.get('device')}; "
               + ", ".join(f"{k}={summ[k]:.4f}" for k in keys))
    typer.echo(f"run folder: {out}")


@app.command("eval")
@guarded
def eval_cmd(env: EnvOpt, method: MethodOpt = "rwm", preset: PresetOpt = DEFAULT_PRESET,
             seed: Annotated[int | None, typer.Option("--seed", help="Training seed (default: "
                                                      "every eval.train_seeds).")] = None,
             policy: Annotated[str | None, typer.Option(
                 "--policy", help="Evaluate an outside goal-conditioned policy instead, "
                 "untrained here: package.module:factory, factory(env, *, seed, frame_skip) -> "
                 "planner (docs/plugins.md); its row is marked external.")] = None,
             set_: SetOpt = None, runs: RunsOpt = None):
    """Evaluate a method (or, with --policy, an outside policy) under the protocol, collecting
    and training what is missing, and print its SR; the rows go to a results folder that
    ``harness report`` shows."""
    overrides = list(set_ or []) + _seed_override(seed)
    if policy is not None:
        if method != "rwm":
            raise UsageError("give --policy or --method, not both")
        if any(o.split("=", 1)[0].strip() == "eval.policy" for o in overrides):
            raise UsageError("give the policy with --policy, not --set eval.policy")
        method, overrides = "external", overrides + [f"eval.policy={policy}"]
    _run_experiment("table2" if env == LIBERO_ENV else "table1", _runs(runs), 0, preset=preset,
                    envs=[env], methods=[method], references=False, overrides=overrides)


@app.command("methods")
@guarded
def methods_cmd():
    """List the methods: the built-in ones, Table 2's and the plug-ins' (with their package);
    exit code 2 when a plug-in failed to load (its line says why)."""
    from envs.plugins import ERRORS
    from models.methods import METHODS

    for m in METHODS.values():
        where = f"plug-in {m.package}" if m.package else "built-in"
        typer.echo(f"{m.name:<12} {where:<24} section {m.section}, module {m.module}")
    for m in LIBERO_METHODS.values():
        typer.echo(f"{m.name:<12} {'built-in (table2)':<24} module {m.module}")
    typer.echo(f"{'references':<12} {'built-in':<24} {', '.join(REFERENCES)} (table2: "
               f"{', '.join(LIBERO_REFERENCES)}); external (harness eval --policy)")
    _plugin_errors(ERRORS)


@app.command("envs")
@guarded
def envs_cmd():
    """List the envs: the built-in ones, LIBERO-Goal and the plug-ins' (with their package);
    exit code 2 when a plug-in failed to load (its line says why)."""
    from envs import BUILTIN_ENVS, DEFAULT_POLICY, ENV_PACKAGES, ENVS, POLICIES, TASK_ENVS
    from envs.plugins import ERRORS

    for name, gid in ENVS.items():
        where = f"plug-in {ENV_PACKAGES[name]}" if name not in BUILTIN_ENVS else "built-in"
        typer.echo(f"{name:<12} {where:<24} {gid}, policies {', '.join(POLICIES[name])} "
                   f"(default {DEFAULT_POLICY[name]})")
    for name, gid in TASK_ENVS.items():
        typer.echo(f"{name:<12} {'built-in (table2)':<24} {gid}")
    _plugin_errors(ERRORS)


def _plugin_errors(errors: list[str]) -> None:
    if errors:
        for line in errors:
            typer.echo(f"error: {line}", err=True)
        raise typer.Exit(2)


@app.command("probe")
@guarded
def probe_cmd(env: EnvOpt, method: Annotated[str, typer.Option(
                  "--method", help="Encoder to probe: rwm or lewm.")] = "rwm",
              preset: PresetOpt = DEFAULT_PRESET,
              seed: Annotated[int | None, typer.Option("--seed", help="Training seed of the "
                                                       "model (default: the probes' own).")]
              = None,
              set_: SetOpt = None, runs: RunsOpt = None):
    """Frozen-encoder state and action probes of one model (R^2 on an episode-split validation
    set, on z and on the constructed z~) and its physical-state decoding strip; the rows go to
    a results folder that ``harness report`` shows."""
    out = _run_experiment("probes", _runs(runs), 0, preset=preset, envs=[env],
                          methods=[method], overrides=list(set_ or []) + _seed_override(seed))
    typer.echo(f"decoding strips: {out / 'strips'}")


@app.command("run")
@guarded
def run_cmd(experiment: Annotated[str, typer.Argument(help="table1, table3, closeloop, "
                                                      "probes, scaling, scaling_data (the "
                                                      "state track) or table2.")],
            preset: PresetOpt = DEFAULT_PRESET, env: EnvsOpt = None,
            method: Annotated[list[str] | None, typer.Option("--method", help="Restrict to "
                                                             "these methods.")] = None,
            set_: SetOpt = None, runs: RunsOpt = None,
            workers: Annotated[int, typer.Option(help="Parallel stage processes (with "
                                                 "--launcher submitit-local: jobs at once).")
                               ] = 2,
            launcher: Annotated[str, typer.Option(
                "--launcher", help="local (a process pool here), slurm (each stage job "
                "submitted through submitit) or submitit-local (the same, as processes "
                "here).")] = "local",
            partition: Annotated[str | None, typer.Option(
                "--partition", help="Slurm partition of the jobs.")] = None,
            gpus_per_job: Annotated[int | None, typer.Option(
                "--gpus-per-job", help="GPUs of each job (default 1 on Slurm; set it to "
                "train.devices for data-parallel trainings).")] = None,
            cpus_per_job: Annotated[int | None, typer.Option(
                "--cpus-per-job", help="CPU cores (and torch threads) of each job (default 8 "
                "on Slurm, 1 with submitit-local).")] = None,
            mem_gb: Annotated[float | None, typer.Option(
                "--mem-gb", help="Memory of each job in GB.")] = None,
            timeout_min: Annotated[int, typer.Option(
                "--timeout-min", help="Wall-time limit of each job, minutes (a training it "
                "stops resumes on the next run).")] = 240,
            max_jobs: Annotated[int, typer.Option(
                "--max-jobs", help="Most Slurm jobs in the queue at once.")] = 64,
            rehearse: Annotated[bool, typer.Option(
                "--rehearse", help="Run every stage at the preset's real sizes with cut "
                "counts (minutes on a CPU, into <runs>/rehearsal/), then print the measured "
                "unit costs and the predicted wall time, memory and disk of the full run "
                "(meant for --preset paper).")] = False):
    """Run an experiment end to end (collect, train, evaluate or probe), skipping completed
    stages; here or on a Slurm cluster (--launcher slurm)."""
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    if rehearse:
        if launcher != "local":
            raise UsageError("--rehearse runs here (--launcher local): it measures this "
                             "machine")
        if experiment == "table2":
            raise UsageError("table2 has no rehearsal (LIBERO runs in its own virtualenv)")
        from harness.rehearse import RehearsalFailed
        from harness.rehearse import rehearse as run_rehearsal

        _cluster_options(launcher, partition, gpus_per_job, cpus_per_job, mem_gb,
                         timeout_min, max_jobs, workers)  # a Slurm option: one line, exit 2
        try:
            run_rehearsal(experiment, preset=preset, runs=_runs(runs),
                          envs=list(dict.fromkeys(env)) if env else None,
                          methods=list(dict.fromkeys(method)) if method else None,
                          overrides=list(set_ or []), workers=workers)
        except RehearsalFailed as e:  # the full run would fail there too
            fail(f"rehearsal failed: {_one_line(e)}", code=1)
        return
    cluster = _cluster_options(launcher, partition, gpus_per_job, cpus_per_job, mem_gb,
                               timeout_min, max_jobs, workers)
    env = list(dict.fromkeys(env)) if env else env  # a repeated --env or --method counts once
    method = list(dict.fromkeys(method)) if method else method
    _run_experiment(experiment, _runs(runs), workers, cluster=cluster, preset=preset, envs=env,
                    methods=method, overrides=list(set_ or []))


def _cluster_options(launcher: str, partition, gpus_per_job, cpus_per_job, mem_gb,
                     timeout_min: int, max_jobs: int, workers: int):
    """The submitit options of ``--launcher`` (None for local); bad ones are a UsageError."""
    from harness.cluster import LAUNCHERS, ClusterOptions, check

    if launcher not in LAUNCHERS:
        raise UsageError(f"unknown --launcher {launcher!r}; choose from {', '.join(LAUNCHERS)}")
    if launcher == "local":
        given = [n for n, v in (("--partition", partition), ("--gpus-per-job", gpus_per_job),
                                ("--cpus-per-job", cpus_per_job), ("--mem-gb", mem_gb))
                 if v is not None]
        given += [n for n, v, default in (("--timeout-min", timeout_min, 240),
                                          ("--max-jobs", max_jobs, 64)) if v != default]
        if given:
            where = "slurm" if given[0] in ("--partition", "--max-jobs") else \
                "slurm or submitit-local"
            raise UsageError(f"{given[0]} applies to --launcher {where}")
        return None
    if partition is not None and launcher != "slurm":
        raise UsageError("--partition applies to --launcher slurm")
    opts = ClusterOptions(launcher, partition=partition, gpus_per_job=gpus_per_job,
                          cpus_per_job=cpus_per_job, mem_gb=mem_gb, timeout_min=timeout_min,
                          max_jobs=max_jobs if launcher == "slurm" else workers)
    try:
        check(opts)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return opts


# --- sweeps and the report -----------------------------------------------------------------------
@app.command("sweep")
@guarded
def sweep_cmd(
    study: Annotated[str, typer.Option("--study", help="Study name (see --list).")] = "default",
    preset: PresetOpt = DEFAULT_PRESET,
    n_trials: Annotated[int | None, typer.Option(
        "--n-trials", help="Total COMPLETE+PRUNED trials wanted (default: the grid size, or 20 "
                           "for a TPE study). Trials already in storage count.")] = None,
    storage: Annotated[str | None, typer.Option(
        "--storage", help="RDB URL (postgresql://, mysql://, sqlite:///) shared by workers on "
                          "many machines, or a journal file path (default: "
                          "<runs>/sweeps/<study>-<preset>/journal.log).")] = None,
    workers: Annotated[int, typer.Option(
        "--workers", help="Worker processes on this machine (one torch thread each).")] = 2,
    env: Annotated[list[str] | None, typer.Option(
        "--env", help="Envs of the objective (default: the study's).")] = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Config override for every trial (repeatable).")] = None,
    method: Annotated[str | None, typer.Option(
        "--method", help="The method whose SR is the objective (default: the study's, rwm); "
                         "a plug-in's method too.")] = None,
    runs: RunsOpt = None,
    list_: Annotated[bool, typer.Option("--list", help="List the studies and exit.")] = False,
):
    """Run an Optuna study over the pipeline; rerunning the same command continues it. Exit
    code 1 when the study did not reach its target (the reasons are printed), 130 / 143 when
    Ctrl-C / SIGTERM stopped it."""
    from harness.cli_sweep import run as run_study
    from sweeps.studies import STUDIES, get_study

    if list_:
        for s in STUDIES.values():
            space = "; ".join(f"{k} in {v}" for k, v in s.space.items())
            kind = f"grid of {s.grid_size}" if s.is_grid else "TPE"
            typer.echo(f"{s.name}: {s.description} [{kind}; envs {', '.join(s.envs)}; "
                       f"{space}]")
        return
    if preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    get_study(study)  # unknown or bad study: one line, exit 2
    code = run_study(study=study, preset=preset, n_trials=n_trials, storage=storage,
                     workers=workers, runs=_runs(runs), envs=env, overrides=list(set_ or []),
                     method=method)
    if code:
        raise typer.Exit(code)


@app.command("report")
@guarded
def report_cmd(runs: RunsOpt = None, out: Annotated[Path | None, typer.Option(
                   "--out", help="Report folder (default <runs>/report).")] = None):
    """Build index.html (self-contained) plus the .md/.tex tables and PNG figures from the
    result folders (``<runs>/results/*``)."""
    from harness.experiments import EXPERIMENTS
    from harness.runs import writable_folder
    from reports import results
    from reports.html import PART_LABEL, build

    root = _runs(runs, create=False)
    out = writable_folder(out if out is not None else root / "report", "report folder", "--out")
    res = root / "results"
    if res.exists() and not res.is_dir():
        raise UsageError(f"{res} is not a folder (the results folders live in it); move it away")
    for p in sorted(res.iterdir()) if res.is_dir() else ():
        if not p.name.startswith(".") and not p.is_dir():  # .<name>.lock files are the locks
            raise UsageError(f"{p} is a file where a results folder belongs; rerun its "
                             "experiment or move the file away")
    for rs in results.find(root):  # a damaged results folder stops the report before it is built
        if rs.error and rs.error != "no meta.json":
            raise UsageError(f"{rs.path}: {rs.error}; rerun its experiment or delete the folder")
        if not rs.error and rs.experiment not in EXPERIMENTS:
            raise UsageError(f"{rs.path / 'meta.json'} names an unknown experiment "
                             f"{rs.experiment!r} (known: {', '.join(EXPERIMENTS)}); rerun its "
                             "experiment or delete the folder")
    rep = build(root, out)
    typer.echo(f"report: {rep.index}")
    if rep.present:
        typer.echo("present: " + ", ".join(PART_LABEL.get(p, p) for p in rep.present))
    if rep.missing:
        typer.echo("missing (no results yet): " + ", ".join(PART_LABEL.get(p, p)
                                                            for p in rep.missing))
    for e in rep.errors:
        typer.echo(f"could not read {e}", err=True)


# --- benchmarks ----------------------------------------------------------------------------------
@bench_app.command("collect")
@guarded
def bench_collect(env: Annotated[list[str] | None, typer.Option("--env")] = None,
                  steps: int = 400, resolution: int = 64, workers: int = 2,
                  render: Annotated[str, typer.Option(
                      "--render", help="both, on (rendered at --resolution) or off "
                      "(render-free: physics and policy only)")] = "both"):
    """Env steps/s of the data policy, per env, with one process and with several, rendered
    and render-free."""
    from envs import env_name
    from harness.bench import bench_collect as run

    _positive(steps=steps, workers=workers)
    try:
        env = [env_name(e) for e in env] if env else None
    except ValueError as e:
        raise UsageError(str(e)) from None
    if resolution < 16:
        raise UsageError(f"--resolution must be >= 16, got {resolution}")
    if render not in ("both", "on", "off"):
        raise UsageError(f"--render must be both, on or off, got {render!r}")
    run(envs=env, steps=steps, resolution=resolution, workers=workers, render=render)


@bench_app.command("train")
@guarded
def bench_train_cmd(env: EnvOpt = "pusht", preset: PresetOpt = DEFAULT_PRESET,
                    method: Annotated[str, typer.Option(
                        "--method", help="A method trained from scratch (rwm, lewm, oracle, "
                        "...; not one that trains on another's run, such as gcidm).")] = "rwm",
                    steps: int = 20, threads: int = 1, set_: SetOpt = None,
                    runs: RunsOpt = None):
    """Training samples/s through Lightning vs a plain torch loop (same model), peak memory."""
    from harness.bench import bench_train
    from models.methods import METHODS

    _positive(steps=steps)
    if threads < 0:
        raise UsageError(f"--threads must be >= 0, got {threads}")
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    spec = METHODS[method]
    if spec.trains_on:
        raise UsageError(f"bench train measures methods trained from scratch; {method} trains "
                         f"on a finished {spec.trains_on} run (its cost: `harness train` and "
                         f"its summary.json)")
    bench_train(_config(env, preset, set_), steps=steps, threads=threads, runs=_runs(runs),
                method=method)


def _torch_device(device: str, no_cuda: str):
    """``--device`` as a torch device; a UsageError for a bad name, or ``no_cuda`` for a CUDA
    device on a machine without one."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise UsageError(f"unknown --device {device!r}; e.g. cpu, cuda or cuda:1") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(no_cuda)
    return dev


@bench_app.command("plan")
@guarded
def bench_plan_cmd(
    env: EnvOpt = "tworoom",
    preset: Annotated[str, typer.Option("--preset", help="smoke, quick, state or paper (the encoder "
                                        "size and CEM budget).")] = "quick",
    batch: Annotated[int, typer.Option("--batch", help="Episodes per planner call for the "
                                       "batched measurement (also measured: 1).")] = 10,
    repeats: Annotated[int, typer.Option("--repeats", help="Timed calls per cell (median "
                                         "reported, after one warm-up).")] = 5,
    set_: SetOpt = None,
    device: Annotated[str, typer.Option("--device", help="torch device.")] = "cpu",
    threads: Annotated[int, typer.Option("--threads", help="torch threads (0: torch's "
                                         "default).")] = 0,
    runs: Annotated[Path | None, typer.Option("--runs", help="If given, also write the rows to "
                                              "RUNS/bench/.")] = None,
):
    """Latency per replan and per executed env step of RWM, LeWM CEM and GC-IDM, with ratios
    against RWM (untrained modules of the preset's size; no dataset needed)."""
    from harness.bench_plan import bench_plan

    if batch < 1 or repeats < 1:
        raise UsageError("--batch and --repeats must be >= 1")
    if threads < 0:
        raise UsageError(f"--threads must be >= 0, got {threads}")
    _torch_device(device, f"--device {device}: no CUDA device on this machine")
    bench_plan(_config(env, preset, set_), episodes_batch=batch, repeats=repeats,
               runs=_runs(runs) if runs is not None else None, device=device, threads=threads)


@bench_app.command("gpu")
@guarded
def bench_gpu_cmd(
    env: EnvOpt = "pusht",
    preset: Annotated[str, typer.Option("--preset", help="Sizes to measure (default paper: "
                                        "ViT-Tiny/14, 224 px, batch 128).")] = "paper",
    method: Annotated[str, typer.Option("--method", help="rwm, lewm or oracle.")] = "rwm",
    steps: Annotated[int, typer.Option("--steps", help="Timed training steps (after "
                                       "3 warm-up steps).")] = 20,
    episodes: Annotated[int, typer.Option("--episodes", help="Evaluation episodes (0: "
                                          "eval.num_envs of the preset, one batch).")] = 0,
    data_episodes: Annotated[int, typer.Option("--data-episodes", help="Episodes of the small "
                                               "dataset it trains on (collected once).")] = 8,
    device: Annotated[str, typer.Option("--device", help="cuda (default) or cpu (with "
                                        "--preset smoke: the same measurement at a tiny "
                                        "size).")] = "cuda",
    set_: SetOpt = None, runs: RunsOpt = None,
):
    """Training images/s, peak GPU memory and evaluation episodes/s of the paper preset on one
    GPU (the first command to run on a GPU machine)."""
    from harness.bench_gpu import bench_gpu

    if method not in ("rwm", "lewm", "oracle"):
        raise UsageError(f"unknown --method {method!r} for bench gpu; choose from rwm, lewm, "
                         "oracle")
    _positive(steps=steps, data_episodes=data_episodes)
    if episodes < 0:
        raise UsageError(f"--episodes must be >= 0, got {episodes}")
    dev = _torch_device(device, "no CUDA GPU on this machine: bench gpu measures a GPU "
                        "(--device cpu --preset smoke runs the same measurement here at a tiny "
                        "size)")
    if dev.type not in ("cuda", "cpu"):
        raise UsageError(f"--device {device}: bench gpu runs on cuda or cpu")
    acc = "cpu" if dev.type == "cpu" else "gpu"
    cfg = _config(env, preset, list(set_ or []) + [f"train.accelerator={acc}"])
    bench_gpu(cfg, runs=_runs(runs), device=device, method=method, steps=steps,
              episodes=episodes, data_episodes=data_episodes)


def main():  # console-script entry point
    from envs.procs import interrupt_on_sigterm

    interrupt_on_sigterm()  # SIGTERM (timeout, Slurm, containers) stops like Ctrl-C
    try:
        app()
    except SystemExit as e:
        sys.exit(e.code)


if __name__ == "__main__":
    main()

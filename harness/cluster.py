"""Cells on a cluster: each stage job of an experiment as a submitit job (Slurm, or submitit's
local executor, which runs the same code path as subprocesses of this machine).

:class:`Submitit` is an executor of ``harness.scheduler.run_jobs``: the same jobs (merged,
checked by ``preflight``), the same dependency order (a job is submitted once its
inputs are complete: collect, then train, then evaluate or probe), and each job calls the same
stage function (``harness.stages.run_stage``) that a local worker calls. The runs folder is the
same content-addressed folder, on a filesystem shared by the submitting machine and the nodes,
so a rerun (on any machine) skips what any machine finished, and an interrupted training
resumes from its last checkpoint. Submitit's logs of each job go to ``<runs>/submitit/<job>/``.

This command stays in the foreground and polls its jobs; Ctrl-C or SIGTERM cancels the jobs it
submitted (a training stops at the end of its step with a checkpoint) and the same command
resumes.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from envs.procs import interrupt_on_sigterm
from harness.config import from_dict, to_dict
from harness.logs import quiet_libraries
from harness.progress import console
from harness.scheduler import Executor, Fatal, Job, Outcome, _error, fatal, visible_gpus
from harness.stages import run_stage

LAUNCHERS = ("local", "slurm", "submitit-local")
"""``harness run --launcher``: the local process pool (default), Slurm through submitit, or
submitit's local executor (the cluster code path on this machine, as the tests use it)."""


@dataclass(frozen=True)
class ClusterOptions:
    """What each submitted job asks for."""

    launcher: str
    """``slurm`` or ``submitit-local``."""
    partition: str | None = None
    """Slurm partition (``--partition``; default: the cluster's)."""
    gpus_per_job: int | None = None
    """GPUs of each job (default: 1 on Slurm; on submitit-local 1 when a GPU is visible, else
    0). A training with ``train.devices=k`` needs k."""
    cpus_per_job: int | None = None
    """CPU cores of each job, also the torch threads of its collection, evaluation and probes
    (default: 8 on Slurm, 1 on submitit-local, as the local pool's one thread per worker); a
    training uses ``train.threads``, so its weights are those of any other launcher."""
    mem_gb: float | None = None
    """Memory of each job in GB (default: the cluster's)."""
    timeout_min: int = 240
    """Wall-time limit of each job in minutes; a training it stops resumes when the same
    command runs again."""
    max_jobs: int = 64
    """Most jobs submitted and not finished at once (submitit-local: ``--workers``)."""
    poll_s: float = 2.0
    """Seconds between two looks at the jobs' states."""


def _submitit():
    """The submitit module, imported without its logging setup: at import it calls
    ``logging.config.dictConfig``, which closes every handler configured before (absl's, which
    MuJoCo's dm_control installs, then closes the process's stderr). Its warnings reach the
    root logger instead. Raises ImportError when it is not installed."""
    old = os.environ.get("SUBMITIT_LOG_LEVEL")
    os.environ["SUBMITIT_LOG_LEVEL"] = "NOCONFIG"
    try:
        import submitit
    finally:
        if old is None:
            os.environ.pop("SUBMITIT_LOG_LEVEL", None)
        else:
            os.environ["SUBMITIT_LOG_LEVEL"] = old
    return submitit


def check(opts: ClusterOptions) -> None:
    """A :class:`UsageError`-like ValueError (one line) when ``opts`` cannot run here: submitit
    missing, or no ``sbatch`` for Slurm."""
    if opts.launcher not in LAUNCHERS[1:]:
        raise ValueError(f"unknown --launcher {opts.launcher!r}; choose from "
                         f"{', '.join(LAUNCHERS)}")
    # the options first (bad input is bad on every machine), then what this machine lacks
    for name in ("gpus_per_job", "cpus_per_job", "max_jobs"):
        v = getattr(opts, name)
        if v is not None and v < (0 if name == "gpus_per_job" else 1):
            raise ValueError(f"--{name.replace('_', '-')} must be >= "
                             f"{0 if name == 'gpus_per_job' else 1}, got {v}")
    if opts.timeout_min < 1:
        raise ValueError(f"--timeout-min must be >= 1, got {opts.timeout_min}")
    try:
        _submitit()
    except ImportError as e:
        raise ValueError(f"--launcher {opts.launcher} needs the submitit package ({e}): pip "
                         "install -e '.[cluster]'") from None
    if opts.launcher == "slurm" and shutil.which("sbatch") is None:
        raise ValueError("--launcher slurm: no sbatch command on this machine; run it on a "
                         "Slurm login node (or use --launcher submitit-local to try it here)")


def stage_job(kind: str, cfg_dict: dict, method: str, seed: int, runs: str,
              threads: int) -> dict:
    """One submitted job: the stage ``kind`` of one cell, through ``harness.stages.run_stage``
    (what a local worker runs). Returns its outcome as plain values (an exception's type does
    not survive submitit's pickled traceback): ``{"ok", "wall_s"}`` or ``{"ok": False,
    "fatal", "error"}``."""
    import torch

    interrupt_on_sigterm()  # scancel's SIGTERM stops the stage (submitit bypasses it)
    torch.set_num_threads(max(1, threads))
    quiet_libraries()
    t0 = time.perf_counter()
    try:
        run_stage(kind, from_dict(cfg_dict), method, seed, Path(runs))
    except Exception as e:
        f = fatal(e)
        return {"ok": False, "fatal": f is not None, "error": str(f) if f else _error(e)}
    return {"ok": True, "wall_s": round(time.perf_counter() - t0, 1)}


def executor(opts: ClusterOptions, runs: Path):
    """The submitit executor of ``opts``, logging to ``<runs>/submitit/``."""
    submitit = _submitit()

    folder = str(runs / "submitit" / "%j")
    if opts.launcher == "submitit-local":  # its own class: it takes visible_gpus per job
        ex = submitit.LocalExecutor(folder=folder)
        ex.update_parameters(timeout_min=opts.timeout_min, gpus_per_node=_gpus(opts),
                             tasks_per_node=1, nodes=1)
        return ex
    ex = submitit.AutoExecutor(folder=folder, cluster="slurm")
    params = dict(name="rwm", timeout_min=opts.timeout_min, mem_gb=opts.mem_gb,
                  cpus_per_task=_cpus(opts), gpus_per_node=_gpus(opts), tasks_per_node=1,
                  nodes=1)
    if opts.partition:
        params["slurm_partition"] = opts.partition
    ex.update_parameters(**params)
    return ex


def job_gpus(gpus: list[str], per: int, k: int) -> tuple[int, ...] | None:
    """The GPUs of the ``k``-th job of submitit's local executor when several are visible
    (``gpus``, ``per`` per job, round-robin over the groups, as the local pool's workers); None
    (submitit's default: the first ``per``) with fewer than two groups or ids that are not
    numbers (UUIDs)."""
    groups = [gpus[i:i + per] for i in range(0, len(gpus) - per + 1, per)] if per else []
    if len(groups) < 2 or not all(g.isdigit() for g in gpus):
        return None
    return tuple(int(g) for g in groups[k % len(groups)])


def _cpus(opts: ClusterOptions) -> int:
    if opts.cpus_per_job is not None:
        return opts.cpus_per_job
    return 8 if opts.launcher == "slurm" else 1


def _gpus(opts: ClusterOptions) -> int:
    if opts.gpus_per_job is not None:
        return opts.gpus_per_job
    if opts.launcher == "slurm":
        return 1
    return 1 if visible_gpus() else 0


class Submitit(Executor):
    """Each job as a submitit job (:func:`stage_job`), at most ``opts.max_jobs`` at once, for
    the one loop of ``harness.scheduler.run_jobs``. Stopping the run cancels the jobs it
    submitted."""

    def __init__(self, opts: ClusterOptions):
        self.opts = opts
        self.slots = opts.max_jobs
        self.checks_devices = opts.launcher != "slurm"  # the nodes have the GPUs, not this host
        self.jobs: dict = {}  # submitit job -> Job
        self.submitted = 0

    def open(self, todo: list[Job], runs: Path) -> None:
        self.runs = Path(runs)
        self.ex = executor(self.opts, self.runs)
        self.gpus, self.per = visible_gpus(), _gpus(self.opts)
        console.print(f"{len(todo)} job(s) to run through {self.opts.launcher} "
                      f"(logs: {self.runs / 'submitit'})")

    def start(self, job: Job) -> None:
        own = job_gpus(self.gpus, self.per, self.submitted) \
            if self.opts.launcher != "slurm" else None
        if own is not None:  # several GPUs here: each job its own (Slurm: its node's)
            self.ex.update_parameters(visible_gpus=own)
        sj = self.ex.submit(stage_job, job.kind, to_dict(job.cfg), job.method, job.seed,
                            str(self.runs), _cpus(self.opts))
        self.submitted += 1
        self.jobs[sj] = job
        console.print(f"submitted {job.label()} (job {sj.job_id})")

    def running(self) -> list[Job]:
        return list(self.jobs.values())

    def wait(self) -> list[tuple[Job, Outcome]]:
        time.sleep(self.opts.poll_s)
        ended = []
        for sj in [sj for sj in self.jobs if sj.done()]:
            j = self.jobs.pop(sj)
            res = _outcome(sj)
            if res.get("ok"):
                console.print(f"done {j.label()} in {res.get('wall_s')} s")
                ended.append((j, Outcome(True, wall_s=res.get("wall_s"))))
            else:
                ended.append((j, Outcome(False, error=res["error"],
                                         fatal=Fatal(res["error"]) if res.get("fatal") else None)))
        return ended

    def stop(self) -> None:
        for sj in self.jobs:
            try:
                sj.cancel(check=False)
            except Exception as e:  # noqa: BLE001 - best effort on the way out
                print(f"could not cancel job {sj.job_id}: {e}", file=sys.stderr)


def _outcome(sj) -> dict:
    """A finished job's outcome; a job that crashed, was killed or timed out is a failure whose
    reason names its log."""
    try:
        res = sj.result()
    except Exception as e:  # submitit's UncompletedJobError / FailedJobError
        lines = [ln for ln in str(e).splitlines() if ln.strip()]
        last = next((ln for ln in reversed(lines) if "Error" in ln or "error" in ln),
                    lines[-1] if lines else type(e).__name__)
        return {"ok": False, "fatal": False,
                "error": f"job {sj.job_id}: {last.strip()} (log: {sj.paths.stderr})"}
    return res if isinstance(res, dict) else {"ok": True}

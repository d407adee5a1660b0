"""Stage jobs with dependencies, run in dependency order (collect -> train -> eval or probe).

A job is one stage building one artifact folder; jobs that build the same folder (the dataset of
several tags, the model that five closed-loop intervals evaluate) are merged, so no artifact is
built twice. :func:`run_jobs` starts a job only when its inputs are complete, skips complete
artifacts, and records a failed job (and the jobs that depend on it) instead of stopping the
others. With ``workers >= 1`` jobs run in ``workers`` spawned stage processes with one torch
thread each (two 1-thread processes share a 2-core machine better than one 2-thread process),
each running one job at a time; with ``workers=0`` they run here, one after the other (the
single-cell commands and the sweeps). A stage process that dies (the OOM killer, kill -9, a
segfault) fails its job only, with one line naming the signal and, for SIGKILL, the peak memory
that the process and its children held (sampled while it ran); a fresh process takes its place
for the jobs still to run.
When several GPUs are visible, each pool worker gets its own (``CUDA_VISIBLE_DEVICES``; a
training with ``train.devices=k`` gets k), so concurrent cells train and evaluate on different
GPUs.

Before any job starts, :func:`preflight` checks the inputs that already exist (datasets against
their checksums, model checkpoints). A damaged input, a full disk or an invalid config is
:class:`Fatal` rather than a failed cell: the run stops (its workers are stopped promptly and save
what they can) and the error names the file and what to do. Ctrl-C or SIGTERM stops the workers
the same way.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import time
from dataclasses import dataclass
from multiprocessing import connection, get_context
from pathlib import Path

from envs.config import ConfigError
from envs.dataset import DatasetError, TrajectoryDataset
from envs.files import ArtifactError, DiskFull, disk_full, is_disk_full
from envs.procs import stop_processes, stop_with_parent, task, tree_rss, worker_init
from harness.config import AnyConfig, Config, LiberoConfig, check_cell, from_dict, to_dict
from harness.logs import quiet_libraries
from harness.progress import Bar, console
from harness.runs import dataset_dir, eval_dir, model_dir, probe_dir
from harness.stages import env_id, is_done, run_stage
from models.methods import learned
from models.methods import method as spec_of


@dataclass(frozen=True)
class Job:
    kind: str  # collect | train | eval | probe
    cfg: AnyConfig
    folder: Path
    """The artifact it builds (its identity)."""
    method: str = ""
    seed: int = 0
    deps: tuple[Path, ...] = ()
    """The artifact folders it reads."""

    def label(self) -> str:
        if self.kind == "collect":
            return f"collect {self.cfg.env}"
        return f"{self.kind} {self.cfg.env} {self.method} s{self.seed}"


STEP_S = {  # seconds per env step of collection, per process (harness bench collect, 64 px)
    ("pusht", True): 1 / 400, ("pusht", False): 1 / 730,
    ("tworoom", True): 1 / 2000, ("tworoom", False): 1 / 8000,
    ("cube", True): 1 / 17, ("cube", False): 1 / 236,
    ("reacher", True): 1 / 300, ("reacher", False): 1 / 4300,
}
"""Rough costs, used only to order the ready jobs (the longest chain first): not a promise."""


def estimated_s(job: Job) -> float:
    """A rough estimate of a job's seconds on one core, from its config (for ordering only)."""
    c = job.cfg
    if isinstance(c, LiberoConfig):  # LIBERO's simulator: about 30 env steps/s with images
        if job.kind == "collect":
            return len(c.data.tasks) * c.data.attempts_per_task * c.data.max_steps / 30
        if job.kind == "eval":
            return len(c.eval.tasks) * c.eval.episodes * c.eval.max_steps / 30
        return (c.train.max_steps or 100 * c.train.epochs) * 0.4
    step = STEP_S.get((c.env, c.data.render), 1 / 1000)
    if job.kind == "collect":
        rendered = 1 / c.data.render_every if c.data.render else 0.0
        cost = STEP_S.get((c.env, False), 1 / 1000) + rendered * (step - STEP_S.get(
            (c.env, False), 0))
        return c.data.episodes * c.data.episode_steps * cost / max(1, c.data.workers)
    if job.kind == "train":
        per = 0.04 if c.model.encoder == "mlp" or job.method.startswith("oracle") else 0.4
        steps = c.train.max_steps if c.train.epochs == 0 else 100 * c.train.epochs
        return steps * per * c.train.batch_size / 128
    if job.kind == "eval":
        return len(c.eval.eval_seeds) * c.eval.episodes * c.eval.budget * step
    return 60.0


def chain_first(jobs: list[Job]) -> list[Job]:
    """``jobs`` ordered by the estimated length of the chain each one starts (itself and the
    longest path of jobs after it), longest first: Cube's long collection starts before the
    short chains, so it does not end the run alone."""
    after: dict[Path, list[Job]] = {}
    for j in jobs:
        for d in j.deps:
            after.setdefault(d, []).append(j)
    memo: dict[Path, float] = {}

    def chain(j: Job) -> float:
        if j.folder not in memo:
            memo[j.folder] = estimated_s(j) + max((chain(k) for k in after.get(j.folder, ())),
                                                  default=0.0)
        return memo[j.folder]

    return sorted(jobs, key=lambda j: -chain(j))


def cell_jobs(cfg: AnyConfig, method: str, seed: int, runs: Path, final: str) -> list[Job]:
    """The jobs that build one cell's ``final`` artifact (collect, train, eval or probe) and its
    inputs, in dependency order. A reference row (random, noop) needs only the dataset."""
    check_cell(cfg, method, final)
    data = Job("collect", cfg, dataset_dir(cfg, runs))
    if final == "collect":
        return [data]
    if not learned(method):  # a reference row: evaluated, never trained
        if final != "eval":
            raise ValueError(f"{method} has no {final} stage (it is not trained)")
        return [data, Job("eval", cfg, eval_dir(cfg, method, seed, runs), method, seed,
                          (data.folder,))]
    jobs = [data]
    deps = [data.folder]
    trains_on = spec_of(method).trains_on
    if trains_on:
        jobs += cell_jobs(cfg, trains_on, seed, runs, "train")[1:]
        deps.append(jobs[-1].folder)
    train = Job("train", cfg, model_dir(cfg, method, seed, runs), method, seed, tuple(deps))
    jobs.append(train)
    if final == "train":
        return jobs
    folder = {"eval": eval_dir, "probe": probe_dir}[final](cfg, method, seed, runs)
    return jobs + [Job(final, cfg, folder, method, seed, (data.folder, train.folder))]


def merge(jobs: list[Job]) -> list[Job]:
    """One job per artifact folder (the first), order kept."""
    seen: dict[Path, Job] = {}
    for j in jobs:
        seen.setdefault(j.folder, j)
    return list(seen.values())


def _run_job(kind: str, cfg_dict: dict, method: str, seed: int, runs: str) -> float:
    """One job in a stage process (spawned, one torch thread)."""
    import torch

    torch.set_num_threads(1)

    quiet_libraries()
    t0 = time.perf_counter()
    with task():  # SIGTERM from the parent: stop this job, saving what it can
        run_stage(kind, from_dict(cfg_dict), method, seed, Path(runs))
    return time.perf_counter() - t0


_job_fn = _run_job
"""What a stage process runs for a job, called as ``_run_job`` (tests put a fake stage here)."""

_SAMPLE_S = 0.5
"""How often the parent samples the memory of each busy stage process (seconds)."""


def _worker_main(conn, gpus: str | None, parent: int) -> None:
    """A stage process (spawned): :func:`envs.procs.worker_init`, its GPUs (set before CUDA is
    initialised in it), SIGTERM when the parent dies, then the jobs the parent sends, one at a
    time, each answered ``("ok", wall_s)`` or ``("error", exception)``, until None."""
    worker_init()
    stop_with_parent(parent)
    if gpus is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpus
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg is None:
            return
        fn, args = msg
        try:
            out = ("ok", fn(*args))
        except (Exception, KeyboardInterrupt) as e:  # KeyboardInterrupt: SIGTERM during a job
            out = ("error", _portable(e))
        try:
            conn.send(out)
        except OSError:
            return
        if isinstance(out[1], KeyboardInterrupt):  # asked to stop: it saved what it could
            return


def _portable(e: BaseException) -> BaseException:
    """``e`` if it survives pickling (its type decides :func:`fatal`), else its text."""
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return RuntimeError(_error(e))


class _Worker:
    """The parent's handle on one stage process: the job it runs and the peak memory seen."""

    def __init__(self, ctx, gpus: str | None):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, gpus, os.getpid()),
                                name="stage")
        self.proc.start()
        child.close()
        self.job: Job | None = None
        self.peak = 0

    def submit(self, job: Job, runs: Path) -> None:
        self.job, self.peak = job, 0
        try:
            self.conn.send((_job_fn, (job.kind, to_dict(job.cfg), job.method, job.seed,
                                      str(runs))))
        except OSError:  # it died while idle: the wait below finds it dead
            pass

    def sample(self) -> None:
        self.peak = max(self.peak, tree_rss(self.proc.pid))

    def result(self) -> tuple[str, object]:
        """Once its pipe or process is ready: ``("ok", wall_s)``, ``("error", exception)`` or
        ``("died", exit code)``."""
        try:
            if self.conn.poll():
                return self.conn.recv()
        except (EOFError, OSError):
            pass
        except Exception as e:  # an answer that does not unpickle
            return "error", RuntimeError(f"unreadable answer of the stage process: {_error(e)}")
        self.proc.join(5)
        if self.proc.is_alive():  # its pipe closed, the process not gone: end it
            self.proc.kill()
            self.proc.join(5)
        return "died", self.proc.exitcode


def _size(n: int) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB"


def died(exitcode: int | None, peak: int = 0) -> str:
    """The one-line reason of a job whose stage process ended without an answer: the signal
    that killed it (for SIGKILL, likely the OOM killer: the ``peak`` RSS seen, in bytes) or its
    exit code, and that the same command resumes it."""
    if exitcode is not None and exitcode < 0:
        sig = -exitcode
        try:
            name = signal.Signals(sig).name
        except ValueError:
            name = "an unknown signal"
        what = f"the stage process was killed by {name} (signal {sig})"
        if sig == signal.SIGKILL:
            what += " - likely out of memory"
            if peak:
                what += f" (peak RSS {_size(peak)} of the process and its children)"
    else:
        what = f"the stage process exited with code {exitcode} before finishing its job"
    return f"{what}; run the same command again to resume it"


def visible_gpus() -> list[str]:
    """The GPUs this process may use: the entries of ``CUDA_VISIBLE_DEVICES`` when it is set
    (ids or UUIDs; CUDA stops at the first invalid one, such as ``-1``), else torch's count."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        out = []
        for d in (d.strip() for d in env.split(",")):
            if not d or d.startswith("-"):
                break
            out.append(d)
        return out
    import torch

    return [str(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []


def worker_gpus(gpus: list[str], workers: int, per_worker: int = 1) -> list[str | None]:
    """The ``CUDA_VISIBLE_DEVICES`` of each of ``workers`` pool workers when ``gpus`` are
    visible: with several, each worker gets its own ``per_worker`` of them (a training's
    ``train.devices``), round-robin when there are more workers than GPU groups (then two
    workers share a GPU); None (leave what the parent sees) with none or one GPU, or fewer than
    ``per_worker``."""
    per = max(1, per_worker)
    groups = [gpus[i:i + per] for i in range(0, len(gpus) - per + 1, per)]
    if len(gpus) < 2 or not groups:
        return [None] * workers
    return [",".join(groups[i % len(groups)]) for i in range(workers)]


def _init_worker(slots: list[str | None], counter) -> None:
    """Pool initializer: :func:`envs.procs.worker_init`, then this worker's GPUs (the next free
    slot of :func:`worker_gpus`), set before CUDA is initialised in it."""
    worker_init()
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    gpus = slots[i % len(slots)] if slots else None
    if gpus is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpus


def _gpu_slots(todo: list[Job], workers: int) -> list[str | None]:
    """Each pool worker's GPUs for the jobs ``todo`` (none when every training is on the CPU)."""
    trains = [j.cfg.train for j in todo if j.kind in ("train", "eval", "probe")]
    if not trains or all(t.accelerator == "cpu" for t in trains):
        return [None] * workers
    per = max((t.devices for t in trains if t.accelerator != "cpu"), default=1)
    return worker_gpus(visible_gpus(), workers, per)


def _error(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


class Fatal(RuntimeError):
    """A job error that stops the whole run: a damaged input (dataset, checkpoint), a full disk,
    an invalid config. The message names the file and what to do."""


def fatal(e: BaseException) -> Fatal | None:
    """The :class:`Fatal` error ``e`` stands for, or None for an ordinary job failure."""
    if isinstance(e, Fatal):
        return e
    if isinstance(e, DiskFull):
        return Fatal(str(e))
    if is_disk_full(e):
        return Fatal(str(disk_full(getattr(e, "filename", None) or "an artifact")))
    if isinstance(e, DatasetError):
        return Fatal(f"dataset: {e}")
    if isinstance(e, (ArtifactError, ConfigError)):  # a checkpoint or run folder; a config
        return Fatal(str(e))
    return None


def preflight(jobs: list[Job], devices: bool = True) -> None:
    """Check the inputs of the jobs still to do that exist already, before any work starts: each
    dataset against its checksums (once per dataset, see ``envs.dataset``) and each finished
    model's run folder and checkpoint; with ``devices``, that this machine has the devices of
    the trainings still to do (not where other machines train them, as on a cluster). Raises
    :class:`Fatal` naming the damaged file or the missing device."""
    from models.checkpoints import CheckpointError, read_checkpoint
    from models.devices import check_devices

    if devices:
        for j in jobs:
            if j.kind == "train" and not is_done("train", j.folder):
                try:
                    check_devices(j.cfg.train)
                except ConfigError as e:
                    raise Fatal(str(e)) from None
    kinds = {j.folder: j.kind for j in jobs}
    needed = {d for j in jobs if not is_done(j.kind, j.folder) for d in j.deps}
    for folder in sorted(needed, key=str):
        kind = kinds.get(folder)
        try:
            if kind == "collect" and is_done("collect", folder):
                env = next(j.cfg.env for j in jobs if j.folder == folder)
                TrajectoryDataset(folder, env_id=env_id(env), verify=True)
            elif kind == "train" and is_done("train", folder):
                read_checkpoint(folder / "model.ckpt")
        except DatasetError as e:
            raise Fatal(f"dataset: {e}") from None
        except CheckpointError as e:
            raise Fatal(f"{e}; delete {folder} and run the same command again to train it "
                        "anew") from None


@dataclass(frozen=True)
class Outcome:
    """How a job ended: ``ok`` (with its wall time), or failed with ``error`` (one line); a
    ``fatal`` error stops the run; ``interrupt`` is the KeyboardInterrupt of a stage that was
    asked to stop (SIGTERM)."""

    ok: bool
    wall_s: float | None = None
    error: str = ""
    fatal: Fatal | None = None
    interrupt: KeyboardInterrupt | None = None


def _outcome_of(e: BaseException) -> Outcome:
    if isinstance(e, KeyboardInterrupt):
        return Outcome(False, error="interrupted", interrupt=e)
    return Outcome(False, error=_error(e), fatal=fatal(e))


class Executor:
    """Where jobs run, behind the one loop of :func:`run_jobs` (which decides what runs when,
    records failures and stops on a fatal error): :class:`InProcess` here, one job at a time;
    :class:`StagePool`, spawned stage processes; ``harness.cluster.Submitit``, submitit jobs on
    Slurm or local processes. ``slots`` jobs run at once; ``verbose`` executors print each
    failure as it happens (the in-process callers report the failures themselves)."""

    slots = 1
    verbose = True
    checks_devices = True
    """Whether :func:`preflight` checks this machine's devices (not where jobs run elsewhere)."""

    def open(self, todo: list[Job], runs: Path) -> None:
        """Before the first job (``todo``: every job still to run)."""

    def start(self, job: Job) -> None:
        raise NotImplementedError

    def running(self) -> list[Job]:
        raise NotImplementedError

    def wait(self) -> list[tuple[Job, Outcome]]:
        """The jobs that ended since the last call (waits a little when none has)."""
        raise NotImplementedError

    def stop(self) -> None:
        """The run stops (interrupted, or a fatal error): stop what is running, promptly."""

    def close(self) -> None:
        """The run is over: release the workers."""


class InProcess(Executor):
    """Each job in this process when it starts (the single-cell commands, the sweeps' trials).
    ``on_start(job)`` and ``on_end(job, outcome)``, if given, see each job begin and end."""

    verbose = False

    def __init__(self, on_start=None, on_end=None):
        self.on_start, self.on_end = on_start, on_end
        self.runs: Path | None = None
        self._ended: list[tuple[Job, Outcome]] = []

    def open(self, todo: list[Job], runs: Path) -> None:
        self.runs = Path(runs)

    def start(self, job: Job) -> None:
        if self.on_start is not None:
            self.on_start(job)
        t0 = time.perf_counter()
        try:
            run_stage(job.kind, job.cfg, job.method, job.seed, self.runs)
            out = Outcome(True, wall_s=round(time.perf_counter() - t0, 1))
        except Exception as e:  # recorded per job by the loop
            out = _outcome_of(e)
        if self.on_end is not None:
            self.on_end(job, out)
        self._ended.append((job, out))

    def running(self) -> list[Job]:
        return [j for j, _ in self._ended]

    def wait(self) -> list[tuple[Job, Outcome]]:
        ended, self._ended = self._ended, []
        return ended


class StagePool(Executor):
    """``workers`` spawned stage processes, one job each at a time (one torch thread), each with
    its own GPUs when several are visible; a process that dies fails its job only (one line:
    the signal, and for SIGKILL the peak memory seen) and a fresh one takes its place."""

    def __init__(self, workers: int):
        self.slots = workers
        self.procs: list[_Worker | None] = [None] * workers
        self.gpus: list[str | None] = [None] * workers
        self.ctx = get_context("spawn")
        self.runs: Path | None = None

    def open(self, todo: list[Job], runs: Path) -> None:
        self.runs = Path(runs)
        self.gpus = _gpu_slots(todo, self.slots)  # several GPUs: one (or train.devices) each

    def _busy(self) -> list[_Worker]:
        return [w for w in self.procs if w is not None and w.job is not None]

    def start(self, job: Job) -> None:
        i = next(i for i, w in enumerate(self.procs) if w is None or w.job is None)
        w = self.procs[i]
        if w is None or not w.proc.is_alive():
            if w is not None:
                w.proc.join(1)
            self.procs[i] = w = _Worker(self.ctx, self.gpus[i])
        w.submit(job, self.runs)

    def running(self) -> list[Job]:
        return [w.job for w in self._busy()]

    def wait(self) -> list[tuple[Job, Outcome]]:
        busy = self._busy()
        ready = set(connection.wait([w.conn for w in busy] + [w.proc.sentinel for w in busy],
                                    timeout=_SAMPLE_S))
        ended = []
        for w in busy:
            if w.conn not in ready and w.proc.sentinel not in ready:
                w.sample()
                continue
            j, w.job = w.job, None
            what, value = w.result()
            if what == "ok":
                ended.append((j, Outcome(True, wall_s=value)))
            elif what == "died":  # the OOM killer, kill -9, a segfault: this job only
                ended.append((j, Outcome(False, error=died(value, w.peak))))
                w.conn.close()
                self.procs[self.procs.index(w)] = None  # a fresh process for the next job
            else:
                ended.append((j, _outcome_of(value)))
        return ended

    def stop(self) -> None:
        stop_processes([w.proc for w in self.procs if w is not None])

    def close(self) -> None:
        _close(self.procs)


def run_jobs(jobs: list[Job], runs: Path, workers: int = 0, title: str = "jobs", *,
             executor: Executor | None = None) -> dict[str, str]:
    """Run ``jobs`` (merged) in dependency order, the longest chain first, each once its inputs
    are done, on ``executor`` (default: :class:`StagePool` of ``workers`` processes, or
    :class:`InProcess` with ``workers=0``); return the failures, job label -> reason (a job
    whose input failed: "dependency failed"). Before any job starts, :func:`preflight` checks
    the inputs that exist. Raises :class:`Fatal` (the run stops, its executor stopped) for a
    damaged input, a full disk or a bad config; Ctrl-C or SIGTERM stop it the same way."""
    ex = executor or (StagePool(workers) if workers > 0 else InProcess())
    jobs = merge(jobs)
    preflight(jobs, devices=ex.checks_devices)
    todo = chain_first([j for j in jobs if not is_done(j.kind, j.folder)])
    done = {j.folder for j in jobs} - {j.folder for j in todo}
    failed: dict[Path, str] = {}
    labels = {j.folder: j.label() for j in jobs}
    if not todo:
        return {}
    ex.open(list(todo), Path(runs))
    bar = Bar(title, len(todo)) if ex.verbose else contextlib.nullcontext()
    finished = 0

    def show():
        if ex.verbose:
            bar.update(finished, info=", ".join(j.label() for j in ex.running()))

    with bar:
        try:
            while todo or ex.running():
                for j in [j for j in todo if any(d in failed for d in j.deps)]:
                    failed[j.folder] = "dependency failed"
                    todo.remove(j)
                    finished += 1
                for j in [j for j in todo if all(d in done for d in j.deps)]:
                    if len(ex.running()) >= ex.slots:
                        break
                    todo.remove(j)
                    ex.start(j)
                if not ex.running():
                    for j in todo:  # nothing runnable: a dependency outside the job list
                        failed[j.folder] = "unmet dependency"
                    break
                show()
                for j, out in ex.wait():
                    finished += 1
                    if out.ok:
                        done.add(j.folder)
                        continue
                    if out.interrupt is not None:  # SIGTERM to the stage: the run stops
                        raise out.interrupt
                    if out.fatal is not None:
                        raise out.fatal from None
                    failed[j.folder] = out.error
                    if ex.verbose:
                        console.print(f"[red]failed[/red] {j.label()}: {out.error}",
                                      soft_wrap=True)
                show()
        except BaseException:  # interrupted, or a fatal error: stop the workers now
            ex.stop()
            raise
        ex.close()
    return {labels[f]: msg for f, msg in failed.items()}


def _close(procs: list) -> None:
    """End the idle stage processes: None to each, then SIGKILL (by pid) any still alive."""
    for w in procs:
        if w is not None and w.proc.is_alive():
            try:
                w.conn.send(None)
            except OSError:
                pass
    for w in procs:
        if w is not None:
            w.proc.join(10)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(5)
            w.conn.close()


class StageFailed(RuntimeError):
    """A cell run in-process could not be built; the message lists the failed jobs."""


def build(cfg: Config, method: str, seed: int, runs: Path, final: str, *, on_start=None,
          on_end=None) -> Path:
    """Build one cell's ``final`` artifact and its inputs in this process (:class:`InProcess`,
    whose ``on_start``/``on_end`` see each stage); return its folder. Raises
    :class:`StageFailed` naming what failed."""
    jobs = cell_jobs(cfg, method, seed, runs, final)
    failures = run_jobs(jobs, runs, executor=InProcess(on_start, on_end))
    if failures:
        raise StageFailed("; ".join(f"{k}: {v}" for k, v in failures.items()))
    return jobs[-1].folder

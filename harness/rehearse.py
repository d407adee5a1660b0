"""A rehearsal of an experiment at its real sizes with cut counts (``harness run EXPERIMENT
--preset paper --rehearse``): what the full run will cost, measured on this machine in minutes.

Every cell of the experiment is run once (one training seed, one eval seed) at the preset's
resolution, model sizes, loader workers and planner sizes, with only the counts cut (a few
episodes of data, a few optimiser steps at a small batch, a few evaluation episodes), through
the normal scheduler (:func:`harness.scheduler.run_jobs`, one stage process), into its own runs
folder (``<runs>/rehearsal/<experiment>-<preset>/``, emptied first: a rehearsal measures). Each
stage process measures its job: wall time, the peak resident memory of the process and its
children (sampled), and, for a training, the time of each optimiser step and validation batch.
Training is rehearsed at two batch sizes, so that the cost and memory of a step are fitted as
``fixed + per sample x batch`` rather than assumed proportional.

From the measurements come the unit costs (collection seconds and bytes per env step, training
seconds per step at the preset's batch, validation seconds per sample, evaluation seconds per
episode with its planning share) and, scaled to the full run's counts (episodes, epochs x
samples / batch, episodes x eval seeds x training seeds, cells), the predicted wall time, peak
memory and disk of every stage job: for this machine (its CPU cores, the scheduler's workers)
and for a GPU machine, from ``harness bench gpu`` figures where a row of the method is found
(``<runs>/bench/gpu*.json``) or else from the stated assumptions of :data:`GPU_ASSUMPTIONS`.
The job durations are then scheduled over the workers in dependency order (longest chain
first, as the scheduler does) for the predicted wall time of the whole run.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from envs.files import read_json, write_json
from envs.procs import tree_rss
from harness.config import ConfigError, apply_overrides, from_dict
from harness.rows import read_rows
from harness.runs import dataset_dir, eval_dir, model_dir, probe_dir

MEASURE_DIR = "measure"
"""Per-job measurements, ``<rehearsal folder>/measure/<artifact folder name>.json``."""

GPU_ASSUMPTIONS: dict[str, float] = {
    "train_images_s": 6000.0,
    "state_train_speedup": 5.0,
    "plan_speedup": 30.0,
    "cpu_cores": 16.0,
}
"""What the GPU prediction assumes where no ``harness bench gpu`` row of the method exists:
an H100 trains a pixel method (ViT-Tiny/14 at 224 px, bf16, batch 128) at ``train_images_s``
frames through the encoder per second, validation costing a third of a training sample; a
method that reads no frames (the state oracles) trains ``state_train_speedup`` times faster
than one core here; planning is ``plan_speedup`` times faster per episode than on one core here
(20 episodes batched), the simulation and rendering staying on the CPU at this machine's speed;
the GPU machine has ``cpu_cores`` cores at this machine's speed for collection. All
ASSUMPTIONS, not measurements: ``harness bench gpu`` replaces the first three."""

ASSUMPTION_TEXT = (
    "GPU figures without a `harness bench gpu` row are ASSUMPTIONS: an H100 trains ViT-Tiny/14 "
    "at 224 px (bf16) at {train_images_s:.0f} images/s (frames through the encoder), validation "
    "a third of that cost per sample; state-only training {state_train_speedup:.0f}x faster than "
    "one core here; planning {plan_speedup:.0f}x faster per episode than one core here, the "
    "simulation and rendering on the CPU at this machine's speed; {cpu_cores:.0f} CPU cores at "
    "this machine's speed for collection; one job at a time on the GPU.")


@dataclass(frozen=True)
class Cuts:
    """The counts a rehearsal cuts (everything else is the preset's)."""

    episodes: int = 2
    """Episodes of data per env."""
    steps: int = 3
    """Optimiser steps of each training (``train.epochs=0``); at least 2 (one timed interval)."""
    batches: tuple[int, ...] = (4, 8)
    """Batch sizes each training is rehearsed at (two: a fitted step cost and memory)."""
    eval_episodes: int = 2
    """Evaluation episodes, for the first eval seed only."""

    def check(self) -> None:
        if self.episodes < 2:
            raise ConfigError(f"a rehearsal needs at least 2 episodes of data, got "
                              f"{self.episodes}")
        if self.steps < 2:
            raise ConfigError(f"a rehearsal needs at least 2 training steps (one timed "
                              f"interval), got {self.steps}")
        if not self.batches or min(self.batches) < 2 or len(set(self.batches)) != len(
                self.batches):
            raise ConfigError(f"rehearsal batch sizes must be distinct and >= 2, got "
                              f"{self.batches}")
        if self.eval_episodes < 1:
            raise ConfigError(f"a rehearsal needs at least 1 evaluation episode, got "
                              f"{self.eval_episodes}")


STATE_CUTS = Cuts(episodes=50, steps=30, batches=(64, 128), eval_episodes=10)
"""The cuts of a state-track experiment (``model.encoder=mlp``). Its units are cheap (an env
step 0.1-4 ms render-free, an MLP step 30-100 ms), so the default cuts measure start-up, not
the units: 2 TwoRoom episodes made its collection look 40x dearer than it is, and a step at
batch 4 and 8 extrapolated to 128 twice its cost. 50 episodes (Cube: about 45 s), 30 steps at
the preset's batch and half of it, and 10 evaluation episodes keep a rehearsal of every env
within a few minutes."""


def default_cuts(cfg) -> Cuts:
    """The cuts of a rehearsal whose cells have config ``cfg``: :data:`STATE_CUTS` on the
    state track; for the CNN (the quick and smoke presets) the default counts at the preset's
    batch and a quarter of it, since its step is cheap (about 1 s at batch 64 on one core) and
    a fit from batch 4 and 8 put the quick preset's RWM step anywhere from 0.37 to 0.78 s on
    four envs, against 0.60 s measured at batch 64; else ``Cuts()``
    (the paper preset's ViT: a step at batch 8 already costs seconds)."""
    if cfg.model.encoder == "mlp":
        return STATE_CUTS
    if cfg.model.encoder == "cnn" and cfg.train.batch_size >= 16:
        return Cuts(batches=(cfg.train.batch_size // 4, cfg.train.batch_size))
    return Cuts()


def cut_overrides(cfg, cuts: Cuts, batch: int) -> list[str]:
    """The overrides that cut a full cell's config ``cfg`` to its rehearsal (applied after the
    experiment's tags, so a tag's own count, such as scaling's ``train.max_steps``, is cut
    too)."""
    return [f"data.episodes={cuts.episodes}", "train.epochs=0",
            f"train.max_steps={cuts.steps}", f"train.batch_size={batch}",
            f"train.val_every={cuts.steps}", "train.val_batches=1", "train.val_frac=0.02",
            f"eval.episodes={cuts.eval_episodes}", f"eval.eval_seeds={cfg.eval.eval_seeds[0]}"]


# --- in the stage process ------------------------------------------------------------------------
def _rss(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class _StepTimer:
    """A Lightning callback (made a subclass on first use) recording the end of each training
    step and the duration and size of each validation batch, in wall time and in the CPU time
    of the training thread (which does not grow when other work shares the cores)."""

    def __init__(self):
        self.train_start = None
        self.step_ends: list[tuple[float, float]] = []  # (wall, thread CPU)
        self.batch = 0
        self.frames = 0
        self.val: list[tuple[float, float, int]] = []  # (wall, thread CPU, samples)
        self.in_val: set[int] = set()
        self._vt = (0.0, 0.0)

    def on_train_start(self, trainer, pl_module):
        self.train_start = time.perf_counter()
        # frames embedded once before the first step (GC-IDM's frozen encoder), and their CPU
        self.embedded = getattr(pl_module, "embedded", None)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.step_ends.append((time.perf_counter(), time.thread_time()))
        self.batch = int(len(batch["actions"]))
        self.frames = int(batch["frames"].shape[1]) if "frames" in batch else 0

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx,
                                  dataloader_idx=0):
        self._vt = (time.perf_counter(), time.thread_time())

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx,
                                dataloader_idx=0):
        self.val.append((time.perf_counter() - self._vt[0], time.thread_time() - self._vt[1],
                         int(len(batch["actions"]))))
        self.in_val.add(len(self.step_ends))  # validation ran after this many steps


def _timed_trainer():
    """Install a ``lightning.Trainer`` that adds a :class:`_StepTimer` to its callbacks (the
    training stage calls ``lightning.Trainer``); return the timer and the function that
    restores the original."""
    import lightning
    from lightning.pytorch.callbacks import Callback

    cb = type("StepTimer", (_StepTimer, Callback), {})()
    original = lightning.Trainer

    class Timed(original):
        def __init__(self, *args, callbacks=None, **kwargs):
            super().__init__(*args, callbacks=[*(callbacks or []), cb], **kwargs)

    lightning.Trainer = Timed

    def restore():
        lightning.Trainer = original

    return cb, restore


def measured_job(kind: str, cfg_dict: dict, method: str, seed: int, runs: str) -> float:
    """What a rehearsal's stage process runs for a job (``harness.scheduler._job_fn``): the
    normal job, measured; the measurement is written to ``<runs>/measure/<folder>.json``."""
    import torch  # noqa: F401  (in the base memory, as in every stage process)

    from harness.scheduler import _run_job

    pid = os.getpid()
    base = _rss(pid)
    peak = {"tree": base, "self": base}
    stop = threading.Event()

    def sample():
        while not stop.wait(0.2):
            peak["tree"] = max(peak["tree"], tree_rss(pid))
            peak["self"] = max(peak["self"], _rss(pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    cb, restore = _timed_trainer() if kind == "train" else (None, lambda: None)
    t0, c0 = time.perf_counter(), time.process_time()
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        wall = _run_job(kind, cfg_dict, method, seed, runs)
    finally:
        stop.set()
        sampler.join()
        restore()
    cfg = from_dict(cfg_dict)
    folder = {"collect": lambda: dataset_dir(cfg, Path(runs)),
              "train": lambda: model_dir(cfg, method, seed, Path(runs)),
              "eval": lambda: eval_dir(cfg, method, seed, Path(runs)),
              "probe": lambda: probe_dir(cfg, method, seed, Path(runs))}[kind]()
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = {"kind": kind, "env": cfg.env, "method": method, "wall_s": wall,
           "cpu_s": time.process_time() - c0,
           "children_cpu_s": children.ru_utime + children.ru_stime - children0.ru_utime
           - children0.ru_stime, "base_rss": base, "peak_rss": max(peak["tree"], _rss(pid)),
           "peak_self": max(peak["self"], _rss(pid))}
    if kind == "train":
        ends = cb.step_ends
        clean = [i for i in range(1, len(ends)) if i not in cb.in_val]  # no validation inside
        out.update(setup_s=(cb.train_start or t0) - t0,
                   step_intervals=[ends[i][0] - ends[i - 1][0] for i in clean],
                   step_cpu=[ends[i][1] - ends[i - 1][1] for i in clean],
                   steps=len(ends), batch=cb.batch, frames=cb.frames,
                   val_s=sum(v[0] for v in cb.val), val_cpu=sum(v[1] for v in cb.val),
                   val_samples=sum(v[2] for v in cb.val))
        if getattr(cb, "embedded", None):
            out.update(embed_rows=cb.embedded["rows"], embed_cpu=cb.embedded["cpu_s"])
    write_json(Path(runs) / MEASURE_DIR / f"{folder.name}.json", out)
    return wall


# --- in the command's process --------------------------------------------------------------------
def du(path: Path) -> int:
    """Bytes of the files under ``path`` (or of the file)."""
    path = Path(path)
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _facts(kind: str, folder: Path) -> dict:
    """What the artifact itself says about its cost (manifest, summary, episode rows)."""
    out = {"disk": du(folder)}
    if kind == "collect":
        m = read_json(folder / "manifest.json", {}) or {}
        out.update(env_steps=int(m.get("env_steps", 0)), episodes=int(m.get("episodes", 0)),
                   collect_s=float(m.get("collect_wall_s", 0.0)))
    elif kind == "train":
        s = read_json(folder / "summary.json", {}) or {}
        out.update(train_samples=int(s.get("train_samples", 0)),
                   val_samples_split=int(s.get("val_samples", 0)),
                   ckpt=du(folder / "checkpoints" / "last.ckpt")
                   if (folder / "checkpoints" / "last.ckpt").exists() else 0)
    elif kind == "eval":
        df = read_rows("eval", folder)
        out.update(episodes=len(df), episode_s=float(df.wall_s.mean()),
                   plan_s=float(df.plan_s.mean()), episode_sum_s=float(df.wall_s.sum()))
    return out


def _full_jobs(p, full_runs: Path, runs: Path, cuts: Cuts):
    """Each job of the full plan ``p`` with the rehearsal jobs that stand for it: a list of
    (full job, {batch: rehearsal job}); and the rehearsal jobs to run, merged, the first batch's
    first (evaluations and probes only at the first batch)."""
    from harness.scheduler import cell_jobs, merge

    pairs: dict[Path, tuple] = {}
    todo = []
    seen_cells: dict[tuple, dict] = {}
    for c in p.cells:
        full = cell_jobs(c.cfg, c.method, c.seed, full_runs, p.spec.stage)
        key = (c.env, c.method, c.tag)
        if key not in seen_cells:  # one training seed stands for all
            seen_cells[key] = {}
            for i, b in enumerate(cuts.batches):
                cfg = apply_overrides(c.cfg, cut_overrides(c.cfg, cuts, b))
                jobs = cell_jobs(cfg, c.method, c.seed, runs, p.spec.stage)
                seen_cells[key][b] = jobs
                todo += jobs if i == 0 else [j for j in jobs if j.kind == "train"]
        reh = seen_cells[key]
        for pos, j in enumerate(full):
            if j.folder not in pairs:
                pairs[j.folder] = (j, {b: reh[b][pos] for b in cuts.batches})
    return list(pairs.values()), merge(todo)


def _bench_rows(runs: Path) -> list[dict]:
    """The ``harness bench gpu`` rows saved under ``<runs>/bench/gpu*.json`` (a row or a list)."""
    rows = []
    for f in sorted((Path(runs) / "bench").glob("gpu*.json")):
        try:
            data = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        for r in data if isinstance(data, list) else [data]:
            if isinstance(r, dict) and "samples_s" in r:
                rows.append({**r, "file": str(f)})
    return rows


def _bench_for(rows: list[dict], method: str, env: str) -> dict | None:
    """The bench row of ``method`` on ``env`` (else of ``method`` on any env)."""
    mine = [r for r in rows if r.get("method") == method]
    same = [r for r in mine if r.get("env") == env]
    return (same or mine or [None])[0]


def _fit(points: list[tuple[float, float]]) -> tuple[float, float]:
    """Least-squares (intercept, slope) of y = a + b x, slope >= 0; one point: through 0."""
    if len(points) == 1:
        x, y = points[0]
        return 0.0, y / x
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    b = max(0.0, sum((x - mx) * (y - my) for x, y in points) / sxx)
    return my - b * mx, b


def predict_job(full, meas: dict[int, dict], *, cpu_cores: int, bench: dict | None = None,
                assume: dict[str, float] | None = None) -> dict:
    """The predicted cost of one full-run job from the measurements of its rehearsal (batch
    size -> measurement of the job at that batch; one entry except for trainings): the unit
    cost, the full count, the wall time on this machine (``cpu_cores``) and on a GPU machine,
    the peak memory and the disk. Pure arithmetic (tests feed it made-up measurements)."""
    a = {**GPU_ASSUMPTIONS, **(assume or {})}
    c = full.cfg
    m = meas[min(meas)]
    out = {"kind": full.kind, "env": c.env, "method": full.method, "label": full.label(),
           "source": "assumption"}
    if full.kind == "collect":
        d = c.data
        steps = d.episodes * d.episode_steps
        busy = _busy(m)  # the rehearsal's wall, as it would be on an idle core
        s_step = m["collect_s"] * busy / max(1, m["env_steps"])
        b_step = m["disk"] / max(1, m["env_steps"])
        fixed = max(0.0, m["wall_s"] - m["collect_s"]) * busy
        shards = -(-d.episodes // d.episodes_per_shard)
        par_cpu = max(1, min(d.workers, shards, cpu_cores))
        par_gpu = max(1, min(d.workers, shards, int(a["cpu_cores"])))
        procs = min(d.workers, shards)
        extra = max(0, m["peak_rss"] - m["base_rss"])
        out.update(unit=f"{s_step * 1e3:.2f} ms, {b_step / 1e3:.0f} kB / env step",
                   count=f"{steps:,} env steps", units=steps,
                   cpu_s=fixed + steps * s_step / par_cpu,
                   gpu_s=fixed + steps * s_step / par_gpu,
                   # each collection process holds what the measured one held above the base
                   fixed_s=fixed, peak=m["base_rss"] + (procs if procs > 1 else 1) * extra,
                   disk=steps * b_step, source="cpu")
        return out
    if full.kind == "train":
        t = c.train
        ms = [meas[b] for b in sorted(meas)]
        per_ep = (m["train_samples"] + m["val_samples_split"]) / max(1, meas_episodes(m))
        n = per_ep * c.data.episodes * (1 - t.heldout_frac)
        n_val = max(1, round(n * t.val_frac))
        n_train = n - n_val
        bs = max(1, min(t.batch_size, int(n_train)))
        steps = t.epochs * int(n_train // bs) if t.epochs > 0 else t.max_steps
        steps = max(1, steps // max(1, t.devices))
        # CPU time of the training thread: an idle core's wall time (the loader workers run
        # beside it), whatever else shared the cores during the rehearsal
        step_pts = [(x["batch"], statistics.median(x["step_cpu"])) for x in ms
                    if x["step_cpu"]]
        a0, a1 = _fit(step_pts)
        step_s = a0 + a1 * bs
        val_rate = sum(x["val_cpu"] for x in ms) / max(1, sum(x["val_samples"] for x in ms))
        val_every = max(1, min(t.val_every, steps))
        final_n = min(t.final_val_batches * bs, n_val) if t.final_val_batches else n_val
        val_n = (steps // val_every) * min(t.val_batches * bs, n_val) + final_n
        # setup, the first step (loader start-up, warm-up), checkpoints: once per training
        fixed = statistics.median(max(0.0, x["cpu_s"] - sum(x["step_cpu"]) - x["val_cpu"]
                                      - x.get("embed_cpu", 0.0))
                                  + x["children_cpu_s"] / max(1, cpu_cores) for x in ms)
        # frames embedded once before the first step (GC-IDM): per frame, over the full data
        embed_rows = m.get("embed_rows", 0) / meas_episodes(m) * c.data.episodes * (
            1 - t.heldout_frac)
        embed_cpu = m.get("embed_cpu", 0.0) / max(1, m.get("embed_rows", 0)) * embed_rows
        mem_pts = [(x["batch"], x["peak_rss"]) for x in ms]
        if len(mem_pts) > 1:
            m0, m1 = _fit(mem_pts)
            peak = m0 + m1 * bs
        else:
            m1, peak = 0.0, mem_pts[0][1]
        frames = m.get("frames", 0)
        if bench is not None:
            gpu_step = 1.0 / bench["samples_s"] * bs
            src = f"bench ({bench.get('device', 'gpu')})"
            gpu_mem = bench.get("peak_gib", 0.0) * 2**30
        elif frames:
            gpu_step = bs * frames / a["train_images_s"]
            src = "assumption"
            gpu_mem = m1 * bs + m.get("ckpt", 0)
        else:
            gpu_step = step_s / a["state_train_speedup"]
            src = "assumption"
            gpu_mem = m1 * bs + m.get("ckpt", 0)
        gpu_val = gpu_step / bs / 3 if (bench is not None or frames) else val_rate / a[
            "state_train_speedup"]
        # embedding frames is a forward pass: a third of a training image's cost (validation's)
        gpu_embed = embed_rows / a["train_images_s"] / 3
        out.update(unit=f"{step_s:.2f} s / step of {bs} ({step_s / bs * 1e3:.0f} ms/sample)",
                   count=f"{steps:,} steps x {bs}", units=steps,
                   cpu_s=fixed + steps * step_s + val_n * val_rate + embed_cpu,
                   gpu_s=fixed + steps * gpu_step + val_n * gpu_val + gpu_embed,
                   embed_s=embed_cpu,
                   fixed_s=fixed, peak=peak, gpu_mem=gpu_mem, disk=m["disk"], source=src,
                   samples=int(n_train))
        return out
    if full.kind == "eval":
        ev = c.eval
        n = ev.episodes * len(ev.eval_seeds)
        busy = _busy(m)
        fixed = max(0.0, m["wall_s"] - m["episode_sum_s"]) * busy
        ep_s, plan_s = m["episode_s"] * busy, m["plan_s"] * busy
        sim = max(0.0, ep_s - plan_s)
        if bench is not None and full.method == bench.get("method"):
            gpu_ep, src = 1.0 / bench["episodes_s"], f"bench ({bench.get('device', 'gpu')})"
        else:
            gpu_ep, src = sim + plan_s / a["plan_speedup"], "assumption"
        out.update(unit=f"{ep_s:.2f} s / episode ({plan_s:.2f} s planning)",
                   count=f"{n:,} episodes", units=n,
                   cpu_s=fixed + n * ep_s, gpu_s=fixed + n * gpu_ep, fixed_s=fixed,
                   peak=m["peak_rss"], disk=m["disk"] * n / max(1, m["episodes"]), source=src)
        return out
    # probes: encoding every frame of the dataset; linear in the dataset's episodes
    ratio = c.data.episodes / max(1, meas_episodes(m))
    idle = m["wall_s"] * _busy(m)
    out.update(unit=f"{idle / max(1, meas_episodes(m)):.1f} s / data episode",
               count=f"{c.data.episodes:,} data episodes", units=c.data.episodes,
               cpu_s=idle * ratio, gpu_s=idle * ratio / a["plan_speedup"], fixed_s=0.0,
               peak=m["peak_rss"], disk=m["disk"] * ratio, source="cpu")
    return out


def _busy(m: dict) -> float:
    """The share of a measured job's wall time its stage process had a core (1 on an idle
    machine): its CPU time over its wall time, at most 1."""
    return min(1.0, max(1e-3, m.get("cpu_s", m["wall_s"]) / max(1e-9, m["wall_s"])))


def meas_episodes(m: dict) -> int:
    """The data episodes a measured job's dataset had."""
    return max(1, int(m.get("data_episodes", 1)))


def schedule(jobs: list[tuple[Path, tuple[Path, ...], float]], workers: int) -> float:
    """The wall time of running jobs (folder, deps, seconds) on ``workers`` slots, each job once
    its deps are done, the ready ones longest chain first (as ``harness.scheduler``)."""
    dur = {f: s for f, _, s in jobs}
    deps = {f: [d for d in ds if d in dur] for f, ds, _ in jobs}
    after: dict[Path, list[Path]] = {}
    for f, ds in deps.items():
        for d in ds:
            after.setdefault(d, []).append(f)
    memo: dict[Path, float] = {}

    def chain(f):
        if f not in memo:
            memo[f] = dur[f] + max((chain(k) for k in after.get(f, ())), default=0.0)
        return memo[f]

    done: dict[Path, float] = {}
    running: list[tuple[float, Path]] = []
    todo = sorted(dur, key=lambda f: -chain(f))
    now = 0.0
    while todo or running:
        ready = [f for f in todo if all(d in done for d in deps[f])]
        while ready and len(running) < max(1, workers):
            f = ready.pop(0)
            todo.remove(f)
            running.append((now + dur[f], f))
        if not running:
            break  # unmet dependencies (not in the list): nothing more can run
        running.sort()
        now, f = running.pop(0)
        done[f] = now
    return now


def predict(pairs: list[tuple], measurements: dict[Path, dict], *, workers: int,
            cpu_cores: int, bench_rows: list[dict] | None = None,
            assume: dict[str, float] | None = None) -> dict:
    """Every full job's prediction (:func:`predict_job`), the stage rows (jobs of one kind,
    env and method together) and the totals: the sum of the job times, the scheduled wall time
    on this machine (``workers``) and on one GPU (one job at a time), the peak memory of
    ``workers`` concurrent jobs and the disk."""
    jobs = []
    for full, reh in pairs:
        meas = {b: measurements[j.folder] for b, j in reh.items() if j.folder in measurements}
        if full.kind != "train":
            meas = {min(meas): meas[min(meas)]} if meas else {}
        if not meas:
            raise ConfigError(f"no rehearsal measurement of {full.label()}")
        bench = _bench_for(bench_rows or [], full.method, full.cfg.env) \
            if full.kind in ("train", "eval") else None
        p = predict_job(full, meas, cpu_cores=cpu_cores, bench=bench, assume=assume)
        p.update(folder=full.folder, deps=full.deps)
        jobs.append(p)
    stages: dict[tuple, dict] = {}
    for p in jobs:
        k = (p["kind"], p["env"], p["method"])
        s = stages.setdefault(k, {"kind": p["kind"], "env": p["env"], "method": p["method"],
                                  "jobs": 0, "unit": p["unit"], "count": p["count"],
                                  "cpu_s": 0.0, "gpu_s": 0.0, "peak": 0, "gpu_mem": 0,
                                  "disk": 0.0, "source": p["source"]})
        s["jobs"] += 1
        s["cpu_s"] += p["cpu_s"]
        s["gpu_s"] += p["gpu_s"]
        s["peak"] = max(s["peak"], p["peak"])
        s["gpu_mem"] = max(s["gpu_mem"], p.get("gpu_mem", 0))
        s["disk"] += p["disk"]
    peaks = sorted((p["peak"] for p in jobs), reverse=True)
    totals = {
        "jobs": len(jobs),
        "cpu_s_sum": sum(p["cpu_s"] for p in jobs),
        "gpu_s_sum": sum(p["gpu_s"] for p in jobs),
        "cpu_wall_s": schedule([(p["folder"], p["deps"], p["cpu_s"]) for p in jobs], workers),
        "gpu_wall_s": schedule([(p["folder"], p["deps"], p["gpu_s"]) for p in jobs], 1),
        "peak": sum(peaks[:max(1, workers)]),
        "disk": sum(p["disk"] for p in jobs),
        "workers": workers, "cpu_cores": cpu_cores,
    }
    for p in jobs:
        p["folder"], p["deps"] = str(p["folder"]), [str(d) for d in p["deps"]]
    return {"jobs": jobs, "stages": list(stages.values()), "totals": totals}


# --- the whole rehearsal -------------------------------------------------------------------------
def rehearsal_folder(runs: Path, name: str, preset: str) -> Path:
    return Path(runs) / "rehearsal" / f"{name}-{preset}"


def rehearse(name: str, *, preset: str, runs: Path, envs: list[str] | None = None,
             methods: list[str] | None = None, overrides: list[str] | tuple[str, ...] = (),
             workers: int = 2, cuts: Cuts | None = None, cpu_cores: int | None = None,
             assume: dict[str, float] | None = None, show: bool = True,
             reuse: bool = False) -> dict:
    """Rehearse experiment ``name`` (see the module docstring); print the table (``show``) and
    return the report, also written to ``<rehearsal folder>/rehearsal.json``. ``workers``: the
    stage processes the full run would use on this machine. ``reuse``: run nothing, predict
    from the measurements of the last rehearsal (for other full-run counts: ``overrides``).
    ``cuts``: :func:`default_cuts` of the experiment's cells if None."""
    from harness import scheduler
    from harness.experiments import plan

    runs = Path(runs)
    p = plan(name, preset=preset, runs=runs, envs=envs, methods=methods, overrides=overrides)
    if cuts is None:
        cuts = default_cuts(p.cells[0].cfg) if p.cells else Cuts()
    cuts.check()
    if p.spec.stage not in ("eval", "probe"):
        raise ConfigError(f"{name} has no rehearsal")
    folder = rehearsal_folder(runs, name, preset)
    pairs, todo = _full_jobs(p, runs, folder, cuts)
    if reuse:
        last = read_json(folder / "rehearsal.json", None)
        if not isinstance(last, dict):
            raise ConfigError(f"no rehearsal of {name} ({preset}) in {folder}; run it first")
        wall = float(last.get("rehearsal_wall_s", 0.0))
    else:
        if folder.exists():  # a rehearsal measures: nothing of an earlier one is reused
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        t0 = time.perf_counter()
        saved = scheduler._job_fn
        scheduler._job_fn = measured_job
        try:
            failures = scheduler.run_jobs(todo, folder, workers=1,
                                          title=f"rehearse {name} ({preset})")
        finally:
            scheduler._job_fn = saved
        wall = time.perf_counter() - t0
        if failures:
            raise RehearsalFailed("; ".join(f"{k}: {v}" for k, v in failures.items()))

    measurements = {}
    for j in todo:
        m = read_json(folder / MEASURE_DIR / f"{j.folder.name}.json", None)
        if m is None:
            raise (ConfigError(f"the rehearsal in {folder} did not measure {j.label()}; run "
                               "it again without reuse") if reuse else
                   RehearsalFailed(f"{j.label()}: no measurement written"))
        m.update(_facts(j.kind, j.folder))
        manifest = read_json(dataset_dir(j.cfg, folder) / "manifest.json", {}) or {}
        m["data_episodes"] = int(manifest.get("episodes", 0)) or cuts.episodes
        measurements[j.folder] = m
    cores = cpu_cores or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                          else os.cpu_count() or 1)
    bench = _bench_rows(runs)
    pred = predict(pairs, measurements, workers=workers, cpu_cores=cores, bench_rows=bench,
                   assume=assume)
    a = {**GPU_ASSUMPTIONS, **(assume or {})}
    share = sum(m["cpu_s"] for m in measurements.values()) / max(
        1e-9, sum(m["wall_s"] for m in measurements.values()))
    report = {
        "experiment": name, "busy_share": round(min(1.0, share), 3), "preset": preset, "envs": p.envs, "methods": p.methods,
        "seeds": p.seeds, "overrides": list(overrides), "cuts": {
            "episodes": cuts.episodes, "steps": cuts.steps, "batches": list(cuts.batches),
            "eval_episodes": cuts.eval_episodes},
        "rehearsal_wall_s": round(wall, 1), "folder": str(folder),
        "measurements": {str(k): v for k, v in measurements.items()},
        "bench_gpu": bench, "assumptions": a if any(
            s["source"] == "assumption" for s in pred["stages"]) else {},
        "assumption_text": ASSUMPTION_TEXT.format(**a), **pred,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json(folder / "rehearsal.json", report)
    if show:
        print_report(report)
    return report


class RehearsalFailed(RuntimeError):
    """A rehearsal job failed: the full run would fail there too."""


def _dur(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} d"


def _bytes(n: float) -> str:
    for unit, k in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n:.0f} B"


def print_report(r: dict) -> None:
    """The rehearsal's table: one row per stage (kind, env, method), then the totals."""
    from rich.console import Console
    from rich.table import Table

    from harness.progress import console

    if not console.is_terminal:  # a log file: wide enough for one line per stage
        console = Console(width=200)

    t = r["totals"]
    tab = Table(title=f"Rehearsal of {r['experiment']} ({r['preset']}): predicted cost of the "
                      f"full run ({t['jobs']} jobs; this machine: {t['cpu_cores']} cores, "
                      f"{t['workers']} workers; GPU: one job at a time)")
    for col in ("stage", "jobs", "measured unit cost", "full count per job", "wall CPU",
                "wall GPU", "peak RSS", "GPU mem", "disk", "GPU from"):
        tab.add_column(col, overflow="fold")
    for s in r["stages"]:
        what = f"{s['kind']} {s['env']}" + (f" {s['method']}" if s["method"] else "")
        tab.add_row(what, str(s["jobs"]), s["unit"], s["count"], _dur(s["cpu_s"]),
                    _dur(s["gpu_s"]), _bytes(s["peak"]),
                    _bytes(s["gpu_mem"]) if s["gpu_mem"] else "-", _bytes(s["disk"]),
                    s["source"])
    tab.add_section()
    tab.add_row("total (sum of jobs)", str(t["jobs"]), "", "", _dur(t["cpu_s_sum"]),
                _dur(t["gpu_s_sum"]), "", "", _bytes(t["disk"]), "")
    tab.add_row("total (scheduled)", "", "", "", _dur(t["cpu_wall_s"]), _dur(t["gpu_wall_s"]),
                _bytes(t["peak"]), "", "", "")
    console.print(tab)
    console.print(f"rehearsal: {r['rehearsal_wall_s']} s, {r['cuts']['episodes']} episodes, "
                  f"{r['cuts']['steps']} steps at batch {r['cuts']['batches']}, "
                  f"{r['cuts']['eval_episodes']} eval episodes per cell; "
                  f"{Path(r['folder']) / 'rehearsal.json'}", soft_wrap=True)
    console.print(f"the rehearsal's stage process ran {r['busy_share']:.0%} of its wall time "
                  "(the rest: other work on the cores); the predictions are for idle cores "
                  "(CPU time of the measured work)", soft_wrap=True)
    if r["assumptions"]:
        console.print(r["assumption_text"], soft_wrap=True)
    if r["bench_gpu"]:
        console.print("GPU figures from " + ", ".join(sorted({b["file"]
                                                             for b in r["bench_gpu"]})),
                      soft_wrap=True)
    peak_note = ("peak RSS: of the stage process and its children (loader workers, collection "
                 "processes), memory-mapped dataset pages included; scheduled total: "
                 f"{t['workers']} jobs at once")
    console.print(peak_note, soft_wrap=True)

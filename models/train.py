"""Training of any method with Lightning: resumable exactly, seeded, NaN-safe, atomic.

A run folder holds ``config.json`` (the method, seed, the config sections the module is built
from, the dataset and its hash), ``checkpoints/last.ckpt`` (written every ``val_every`` steps and
at the end), ``checkpoints/interrupted.ckpt`` (written when Ctrl-C or SIGTERM stops the run at the end
of a step), ``metrics.csv`` (every logged row, across resumes), ``status.json`` (running / done /
failed) and, when done, ``model.ckpt`` (the final weights, at exactly the step count of
``summary.json``, verified before it is put in place) and ``summary.json`` (with the device that
trained it and the wall time of all training segments).

Running the same command again resumes from the newest checkpoint that loads (an unreadable one,
such as a file truncated by a full disk, is set aside as ``*.corrupt`` and the previous one
used, with a message); a done run is not retrained; a failed (diverged) run is reported again
rather than silently retried. A checkpoint holds the loader's position (epoch and batches of it
trained), the random states after the last trained step and the wall time so far, so a resumed
run is bit-identical to an uninterrupted one on the CPU. Checkpoints are written atomically in
their own folder (a unique temporary name, then a rename), never through the system temp folder.
Ctrl-C or SIGTERM during training stops at the end of the current step and saves a checkpoint (a
second Ctrl-C stops at once).

The checkpoint is self-contained: its hyperparameters are the module's config sections as plain
dicts, validated by ``models.config`` when ``models.checkpoints.load_module`` rebuilds it.

The pieces live beside this module: ``models.checkpoints`` (reading, resuming, promoting),
``models.devices`` (provenance, device checks) and ``models.callbacks`` (the Lightning
callbacks and loggers).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
import warnings
from pathlib import Path

import torch

from envs.config import Section
from envs.files import read_json, remove_temporaries, write_json
from models.checkpoints import promote, resume_point
from models.config import ModelConfig, TrainConfig, check_logger
from models.devices import check_devices, ddp_rank, device_label
from models.methods import encoder_inputs, load, module_class, reads_frames
from models.methods import method as method_spec


class TrainingFailed(RuntimeError):
    """A run that diverged or crashed; the message says why and where it is recorded."""


def train(method: str, ds, out: Path, *, model: ModelConfig, section: Section,
          train: TrainConfig, seed: int, trains_on: str | Path | None = None,
          ddp_process: bool = False) -> Path:
    """Train ``method`` on dataset ``ds`` into run folder ``out``; return ``out``.

    ``section`` is the method's own config section (``models.methods.Method.section``);
    ``trains_on`` the finished run folder of the model it trains on, if it has one (GC-IDM on
    the frozen LeWM).

    With ``train.devices > 1`` the training runs data-parallel (Lightning's DDPStrategy) in its
    own command, ``python -m models.ddp`` (whose processes of rank > 0 Lightning starts as that
    same command); this process waits for it, and Ctrl-C or SIGTERM stops it at the end of a
    step as usual. ``ddp_process`` is true in those processes; only rank 0 writes the run
    folder.
    """
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.plugins.environments import LightningEnvironment

    from models.callbacks import (
        AtomicCheckpointIO,
        MetricsCSV,
        ResumeState,
        SafeExceptionCheckpoint,
        extra_loggers,
        stop_at_step_end,
    )

    spec = method_spec(method)
    out = Path(out)
    status = read_json(out / "status.json", {})
    status = status if isinstance(status, dict) else {}
    if status.get("state") == "done" and (out / "model.ckpt").exists():
        return out
    if status.get("state") == "failed":
        raise TrainingFailed(f"{method} on {ds.env} (seed {seed}) failed before: "
                             f"{status.get('error')}; see {out} (delete it to retry)")
    check_logger(train.logger)
    check_devices(train)
    world = train.devices
    rank = ddp_rank() if ddp_process else 0
    ckdir = out / "checkpoints"
    sections = {"model": model.model_dump(mode="json"),
                spec.section: section.model_dump(mode="json"),
                "train": train.model_dump(mode="json")}
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        ckdir.mkdir(exist_ok=True)
        for folder in (out, ckdir):  # temporary files of a killed run (the caller holds the lock)
            remove_temporaries(folder)
        write_json(out / "config.json", {"method": method, "seed": seed, **sections,
                                         "dataset": str(ds.root), "dataset_hash": ds.content_hash,
                                         "trains_on": str(trains_on) if trains_on else None})
    if world > 1 and not ddp_process:
        return _launch_ddp(method, ds, out, section, seed, trains_on, sections)
    torch.set_num_threads(max(1, train.threads))  # every entry point alike: weights follow keys
    L.seed_everything(seed, workers=True, verbose=False)
    t = train
    dm = data_module(method, ds, model=model, section=section, train=t, seed=seed, rank=rank,
                     world=world)
    steps_per_epoch = dm.train_batches
    total = t.epochs * steps_per_epoch if t.epochs > 0 else t.max_steps
    kwargs = dict(**sections, resolution=ds.resolution, action_dim=ds.action_dim,
                  total_steps=total, **encoder_inputs(method, model, ds.env))
    module = module_class(method).for_training(kwargs, trains_on, dm)
    module.set_action_stats(dm.mean, dm.std)
    val_every = max(1, min(t.val_every, total))
    ckpt = ModelCheckpoint(dirpath=ckdir, filename="step{step}", save_last=True, save_top_k=0,
                           every_n_train_steps=val_every, enable_version_counter=False)
    resume, resume_step, notes = resume_point(ckdir, set_aside=rank == 0)
    for note in notes:
        print(f"{out.name}: {note}", file=sys.stderr, flush=True)
    logger = MetricsCSV(out / "metrics.csv")
    logger.keep_before(resume_step)
    state = ResumeState(dm, logger, val_every)
    interrupt = SafeExceptionCheckpoint(state, dirpath=ckdir, filename="interrupted")
    strategy = "ddp" if world > 1 else t.strategy
    if strategy == "ddp" and world == 1:
        strategy = "auto"  # one device: nothing to synchronise (and no process group)
    trainer = L.Trainer(
        max_steps=total, max_epochs=-1, precision=t.precision, gradient_clip_val=t.grad_clip,
        accelerator=t.accelerator, devices=world, strategy=strategy,
        logger=[logger, *extra_loggers(t.logger, out, method, seed)] if rank == 0 else logger,
        # the data module shards each batch itself (resumable); LightningEnvironment: the
        # processes are started here, whatever cluster the job runs on (Slurm's task
        # variables describe the job, not this training)
        use_distributed_sampler=False,
        plugins=[AtomicCheckpointIO(), LightningEnvironment()],
        callbacks=[state, ckpt, interrupt], val_check_interval=val_every,
        check_val_every_n_epoch=None, num_sanity_val_steps=0,
        log_every_n_steps=max(1, min(10, total // 20)),
        enable_progress_bar=sys.stderr.isatty() and rank == 0, enable_model_summary=False,
        default_root_dir=out,
    )
    if rank == 0:
        write_json(out / "status.json", {"state": "running", "resumed_from": str(resume or ""),
                                         "pid": os.getpid()})
    try:
        with stop_at_step_end(state), warnings.catch_warnings():
            # the loader's position is restored by ResumeState, not by Lightning
            warnings.filterwarnings("ignore", message=".*dataloader is not resumable.*")
            warnings.filterwarnings("ignore", message=".*sync_dist=True.*")
            trainer.fit(module, datamodule=dm, ckpt_path=str(resume) if resume else None)
    except SystemExit:  # Lightning turns Ctrl-C into sys.exit(1) after its checkpoint callback
        if trainer.interrupted:
            raise KeyboardInterrupt from None
        raise
    except FloatingPointError as e:
        if rank == 0:
            write_json(out / "status.json", {"state": "failed", "error": str(e)})
        raise TrainingFailed(f"{method} on {ds.env} (seed {seed}) diverged: {e}; "
                             f"recorded as failed in {out}") from None
    if trainer.interrupted:
        raise KeyboardInterrupt
    wall = state.wall()
    final = ckdir / "last.ckpt"
    trainer.save_checkpoint(final)  # the final weights (a step count val_every may not divide)
    if state.stop:  # asked to stop during the last step: the rerun promotes this checkpoint
        raise KeyboardInterrupt
    # final validation (the whole split, or final_val_batches of it), so the summary reflects
    # the final weights
    dm.full_validation()
    t_val = time.perf_counter()
    trainer.validate(module, datamodule=dm, verbose=False)
    final_val_s = time.perf_counter() - t_val
    if rank != 0:
        return out
    metrics = {k: v for k, v in trainer.callback_metrics.items()}
    metrics = {k: float(v) for k, v in metrics.items() if k.startswith("val/")}
    if any(not math.isfinite(v) for k, v in metrics.items() if "r2" not in k):
        write_json(out / "status.json", {"state": "failed", "error": "non-finite validation"})
        raise TrainingFailed(f"{method} on {ds.env}: non-finite validation metrics {metrics}")
    logger.save()
    device = trainer.strategy.root_device
    summary = {"method": method, "env": ds.env, "seed": seed, "device_type": device.type,
               "device": device_label(device), "devices": world,
               "steps": int(trainer.global_step),
               "wall_s": round(wall, 1), "segments": len(state.segments),
               # validation during training (its fixed subset, inside wall_s), the final one
               # on the whole split (after wall_s), and their share of the whole
               "val_s": round(state.val_s, 3), "final_val_s": round(final_val_s, 3),
               "val_share": round((state.val_s + final_val_s) / max(wall + final_val_s, 1e-9),
                                  4),
               "resumed_at_steps": state.segments[1:], "train_samples": len(dm.train_set),
               "val_samples": len(dm.val_set), "final_val_samples": len(dm.final_val_set),
               **metrics}
    write_json(out / "summary.json", summary)
    promote(final, out / "model.ckpt", module, total)
    write_json(out / "status.json", {"state": "done", "wall_s": wall})
    return out


def data_module(method: str, ds, *, model: ModelConfig, section: Section, train: TrainConfig,
                seed: int, rank: int = 0, world: int = 1, **kw):
    """The data module a training of ``method`` reads (its seeded split, loaders and action
    statistics); the same call rebuilds a finished run's validation segments offline
    (``harness.libero.action_errors``). ``kw`` overrides its arguments (``batch_size``)."""
    t = train
    args = dict(frame_skip=model.frame_skip, segment=section.segment, history=model.history,
                batch_size=t.batch_size, val_frac=t.val_frac, seed=seed,
                num_workers=t.num_workers, heldout_frac=t.heldout_frac, rank=rank, world=world,
                frames=reads_frames(method, model)
                and not getattr(module_class(method), "embeds_once", False),
                val_batches=t.val_batches,
                final_val_batches=t.final_val_batches)
    return load(method_spec(method).data)(ds, **{**args, **kw})


def _launch_ddp(method: str, ds, out: Path, section: Section, seed: int,
                trains_on: str | Path | None, sections: dict) -> Path:
    """Run the data-parallel training of ``out`` as ``python -m models.ddp`` and wait for it.
    Ctrl-C or SIGTERM here asks it to stop at the end of a step (it saves a checkpoint), and
    this process raises KeyboardInterrupt once it has."""
    import subprocess

    args = {"method": method, "dataset": str(ds.root), "env_id": ds.env, "out": str(out),
            "section_class": f"{type(section).__module__}:{type(section).__qualname__}",
            "seed": seed, "trains_on": str(trains_on) if trains_on else None, **sections}
    write_json(out / "ddp.json", args)
    env = {k: v for k, v in os.environ.items()
           if k not in ("LOCAL_RANK", "NODE_RANK", "WORLD_SIZE", "MASTER_PORT")}
    proc = subprocess.Popen([sys.executable, "-m", "models.ddp", str(out / "ddp.json")], env=env)
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGTERM)  # rank 0 stops every rank at the end of a step
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise
    if rc in (128 + signal.SIGINT, 128 + signal.SIGTERM, -signal.SIGINT, -signal.SIGTERM):
        raise KeyboardInterrupt
    status = read_json(out / "status.json", {})
    status = status if isinstance(status, dict) else {}
    if rc != 0 or status.get("state") != "done":
        if status.get("state") == "failed":
            raise TrainingFailed(f"{method} on {ds.env} (seed {seed}) failed: "
                                 f"{status.get('error')}; recorded as failed in {out}")
        raise TrainingFailed(f"the data-parallel training of {out} exited with code {rc} (its "
                             "output is above); run the same command again to resume it")
    return out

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
dicts, validated by ``models.config`` when ``load_module`` rebuilds it.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import random
import signal
import sys
import threading
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from envs.config import ConfigError, Section
from envs.files import (
    ArtifactError,
    DiskFull,
    atomic_write_bytes,
    atomic_write_text,
    read_json,
    remove_temporaries,
    tmp_path,
    write_json,
    writing,
)
from envs.procs import note_signal
from models.config import ModelConfig, TrainConfig, check_logger
from models.methods import encoder_inputs, module_class, reads_frames
from models.methods import method as method_spec


class TrainingFailed(RuntimeError):
    """A run that diverged or crashed; the message says why and where it is recorded."""


class CheckpointError(ArtifactError):
    """A model checkpoint or run folder that cannot be read; the message says what to do."""


def read_checkpoint(path: Path) -> dict:
    """The checkpoint at ``path`` (tensors memory-mapped), checked: a complete archive whose
    records pass their CRCs, with weights and a step count. CheckpointError says why not."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
        if bad is not None:
            raise CheckpointError(f"record {bad} fails its checksum")
        ck = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: corrupted checkpoint ({e})") from None
    except Exception as e:  # truncated, not a zip archive, not a checkpoint
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"{path}: unreadable checkpoint ({reason})") from None
    if not isinstance(ck, dict) or "state_dict" not in ck or "global_step" not in ck:
        raise CheckpointError(f"{path}: not a Lightning checkpoint (no weights or step count)")
    return ck


def load_module(run_dir: str | Path, device: str | torch.device = "cpu"):
    """The trained module of a finished run folder, in eval mode, on ``device``. An unreadable
    run folder or checkpoint is a CheckpointError naming the file and what to do."""
    run_dir = Path(run_dir)
    again = f"delete {run_dir} and run the same command again to train it anew"
    info = read_json(run_dir / "config.json")
    if not isinstance(info, dict) or "method" not in info:
        raise CheckpointError(f"{run_dir / 'config.json'}: missing or unreadable; {again}")
    path = run_dir / "model.ckpt"
    if not path.exists():
        raise CheckpointError(f"{run_dir}: no finished model (model.ckpt); {again}")
    try:
        read_checkpoint(path)
        cls = module_class(info["method"])
    except (CheckpointError, ValueError) as e:
        raise CheckpointError(f"{e}; {again}") from None
    try:
        mod = cls.load_from_checkpoint(path, map_location=torch.device(device),
                                       weights_only=False)
    except ConfigError as e:
        raise CheckpointError(f"{path}: its config is invalid ({e}); {again}") from None
    return mod.eval()


def device_label(device: str | torch.device) -> str:
    """A device as provenance: ``cuda:0 (NVIDIA H100 ...)`` or ``cpu (x86_64, 2 cores)``."""
    import os
    import platform

    device = torch.device(device)
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def run_device(run_dir: str | Path) -> torch.device:
    """The device a finished run trained on when this machine has it, else the CPU."""
    summary = read_json(Path(run_dir) / "summary.json", {})
    trained = str(summary.get("device_type", "cpu")) if isinstance(summary, dict) else "cpu"
    if trained == "cuda" and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


def read_metrics(run_dir: Path) -> dict[str, float]:
    """Last logged value of each metric in metrics.csv."""
    path = run_dir / "metrics.csv"
    out: dict[str, float] = {}
    if not path.exists():
        return out
    with open(path) as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                if v not in ("", None) and k not in ("epoch",):
                    try:
                        out[k] = float(v)
                    except ValueError:
                        pass
    return out


# --- the pieces of an exact, atomic, resumable run ---------------------------------------------
def _resume_point(ckdir: Path, set_aside: bool = True
                  ) -> tuple[Path | None, int | None, list[str]]:
    """The checkpoint to resume from: the one with the most steps among those that load. An
    unreadable one is renamed ``*.corrupt`` (kept for inspection; unless ``set_aside`` is false,
    as in the data-parallel processes of rank > 0). Returns the checkpoint, its step and what to
    tell the user."""
    best, best_step, notes = None, -1, []
    for p in sorted(ckdir.glob("*.ckpt"), key=lambda p: p.stat().st_mtime, reverse=True):
        try:
            step = int(read_checkpoint(p)["global_step"])
        except CheckpointError as e:
            bad = p.with_name(p.name + ".corrupt")
            if not set_aside:
                continue
            os.replace(p, bad)
            notes.append(f"{e}; set aside as {bad.name}")
            continue
        if step > best_step:
            best, best_step = p, step
    if notes and best is not None:
        notes.append(f"resuming from {best} (step {best_step})")
    elif notes:
        notes.append("no readable checkpoint left: training from the start")
    return best, (best_step if best is not None else None), notes


def _rng_state() -> dict:
    """The random states as tensors and plain values (a checkpoint that loads with
    ``weights_only=True``)."""
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"torch": torch.get_rng_state(),
             "numpy": [torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss),
                       float(gauss)],
             "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state(("MT19937", keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _callback_classes():
    """Lightning subclasses, defined on first use (importing this module imports no
    Lightning)."""
    from lightning.pytorch.callbacks import Callback, OnExceptionCheckpoint
    from lightning.pytorch.loggers.logger import Logger
    from lightning.pytorch.plugins.io import TorchCheckpointIO
    from lightning.pytorch.utilities import rank_zero_only

    class AtomicCheckpointIO(TorchCheckpointIO):
        """Checkpoints written atomically beside their final name (Lightning's own save goes
        through the system temp folder, a copy when that is another filesystem)."""

        def save_checkpoint(self, checkpoint, path, storage_options=None):
            buf = io.BytesIO()
            torch.save(checkpoint, buf)
            atomic_write_bytes(path, buf.getbuffer())

    class ResumeState(Callback):
        """In every checkpoint: the loader position (epoch, batches of it trained), the random
        states after the last trained step, the wall time so far and the segments; restored
        on resume. Also stops the run at the end of a step when asked (``stop``)."""

        def __init__(self, dm, logger, val_every: int):
            self.dm, self.logger, self.val_every = dm, logger, val_every
            self.epoch = self.batches = 0
            self.rng: dict | None = None
            self.wall_before, self.t0 = 0.0, time.perf_counter()
            self.segments: list[int] = []
            self.val_s, self._val_t0 = 0.0, None  # wall time of validation during training
            self.stop = self.at_step_end = False
            self.install_signals = None
            self._rng_to_restore: dict | None = None

        def wall(self) -> float:
            return self.wall_before + time.perf_counter() - self.t0

        def on_train_start(self, trainer, pl_module):
            if self.install_signals is not None:
                self.install_signals()
            self.segments.append(int(trainer.global_step))
            if self._rng_to_restore is not None:
                _set_rng_state(self._rng_to_restore)
                self._rng_to_restore = None

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.epoch, self.batches = int(trainer.current_epoch), int(batch_idx) + 1
            self.rng = _rng_state()
            step = int(trainer.global_step)
            if trainer.world_size > 1:  # data-parallel: every process stops at the same step
                self.stop = trainer.strategy.reduce_boolean_decision(self.stop, all=False)
            # stop at a step whose validation (if any) has run: the resumed run does not
            # validate again at the step it resumes from; the last step ends the run anyway
            if self.stop and step % self.val_every and step < trainer.max_steps:
                self.at_step_end = True
                # the step's metrics row is logged after this hook: log it now
                trainer._logger_connector.update_train_step_metrics()
                raise KeyboardInterrupt

        def on_validation_start(self, trainer, pl_module):
            if trainer.state.fn == "fit":  # not the final validation (timed on its own)
                self._val_t0 = time.perf_counter()

        def on_validation_end(self, trainer, pl_module):
            if self._val_t0 is not None:
                self.val_s += time.perf_counter() - self._val_t0
                self._val_t0 = None

        def on_save_checkpoint(self, trainer, pl_module, checkpoint):
            self.logger.save()  # the history up to this checkpoint is on disk with it

        def state_dict(self):
            return {"epoch": self.epoch, "batches": self.batches, "rng": self.rng,
                    "wall_s": self.wall(), "segments": list(self.segments),
                    "val_s": self.val_s}

        def load_state_dict(self, state):
            self.epoch, self.batches = int(state["epoch"]), int(state["batches"])
            self.dm.resume_at(self.epoch, self.batches)
            self.rng = self._rng_to_restore = state.get("rng")
            self.wall_before, self.t0 = float(state.get("wall_s", 0.0)), time.perf_counter()
            self.segments = list(state.get("segments", []))
            self.val_s = float(state.get("val_s", 0.0))

    class SafeExceptionCheckpoint(OnExceptionCheckpoint):
        """The interruption checkpoint, written only when the run stopped at the end of a step
        (``ResumeState.stop``): one saved inside a step would not resume exactly (the run
        resumes from ``last.ckpt`` then). A failure to save it is a warning, never a second
        exception hiding the first."""

        def __init__(self, state, **kwargs):
            super().__init__(**kwargs)
            self.state = state

        def on_exception(self, trainer, pl_module, exception):
            if not self.state.at_step_end:
                return
            try:
                super().on_exception(trainer, pl_module, exception)
            except (OSError, DiskFull, RuntimeError) as e:
                print(f"could not save the interruption checkpoint: {e}", file=sys.stderr)

    class MetricsCSV(Logger):
        """``metrics.csv`` with the whole history: on resume, the rows logged before the
        resumed step are kept; every save rewrites the file atomically."""

        def __init__(self, path: Path):
            super().__init__()
            self.path, self.rows = Path(path), []

        def keep_before(self, step: int | None) -> None:
            """Start from the rows of an earlier segment logged before ``step`` (None: none)."""
            self.rows = []
            if step is None or not self.path.exists():
                return
            with open(self.path, newline="") as f:
                for row in csv.DictReader(f):
                    try:
                        if int(row.get("step") or -1) < step:
                            self.rows.append(row)
                    except ValueError:  # a damaged row: dropped
                        continue

        @property
        def name(self):
            return ""

        @property
        def version(self):
            return ""

        @property
        def save_dir(self):
            return str(self.path.parent)

        def log_hyperparams(self, params, *args, **kwargs):
            pass  # config.json holds them

        @rank_zero_only
        def log_metrics(self, metrics, step=None):
            row = {k: (v.item() if isinstance(v, torch.Tensor) else v) for k, v in metrics.items()}
            row["step"] = len(self.rows) if step is None else step
            self.rows.append(row)

        @rank_zero_only
        def save(self):
            if not self.rows:
                return
            keys = sorted(set().union(*self.rows))
            out = io.StringIO()
            w = csv.DictWriter(out, fieldnames=keys, lineterminator="\n")
            w.writeheader()
            w.writerows(self.rows)
            atomic_write_text(self.path, out.getvalue())

        def finalize(self, status):
            if status == "success":
                self.save()
            else:  # best effort on the way out of an error (a full disk, say)
                with contextlib.suppress(OSError, DiskFull):
                    self.save()

    return AtomicCheckpointIO, ResumeState, SafeExceptionCheckpoint, MetricsCSV


@contextlib.contextmanager
def _stop_at_step_end(state):
    """While training: Ctrl-C or SIGTERM asks ``state`` to stop at the end of the current step
    (a consistent checkpoint); a second Ctrl-C stops at once. ``state.install_signals`` puts the
    handlers in place once Lightning has registered its own (its SIGTERM handler would stop the
    run at places that do not resume exactly); on exit the handlers from before are back. A
    signal the process ignores (SIGINT in a pool worker, whose parent stops it) stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        note_signal(signum)
        if state.stop and signum == signal.SIGINT:  # Ctrl-C twice; a repeated SIGTERM (the
            raise KeyboardInterrupt                 # group's and the parent's) is the same ask
        state.stop = True
        print("stopping at the end of this training step (saving a checkpoint); "
              "Ctrl-C again to stop at once", file=sys.stderr, flush=True)

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def install():
        for s, h in old.items():
            if h is not signal.SIG_IGN:
                signal.signal(s, handler)

    state.install_signals = install
    try:
        yield
    finally:
        state.install_signals = None
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def _promote(final: Path, target: Path, module, steps: int) -> None:
    """Put the final checkpoint in place as ``target`` after checking that it loads, holds
    ``steps`` steps and exactly the module's weights."""
    ck = read_checkpoint(final)
    if int(ck["global_step"]) != steps:
        raise CheckpointError(f"{final}: holds step {ck['global_step']}, not the final {steps}")
    mine = module.state_dict()
    theirs = ck["state_dict"]
    if set(mine) != set(theirs) or not all(torch.equal(mine[k].detach().cpu(), theirs[k])
                                           for k in mine):
        raise CheckpointError(f"{final}: its weights are not the final weights")
    del ck, theirs
    tmp = tmp_path(target)
    with writing(target, tmp):
        try:
            os.link(final, tmp)  # no second copy on disk
        except OSError:
            atomic_write_bytes(tmp, final.read_bytes())
        os.replace(tmp, target)


def check_devices(t: TrainConfig) -> None:
    """A ConfigError when this machine lacks the devices ``t`` asks for (a GPU accelerator
    without a visible GPU, more GPUs than are visible, MPS off a Mac)."""
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    acc = t.accelerator
    if acc in ("gpu", "cuda") and gpus == 0:
        raise ConfigError(f"train.accelerator={acc}: no CUDA GPU visible on this machine "
                          "(train.accelerator=cpu or auto trains on the CPU)")
    if acc == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("train.accelerator=mps: MPS is not available on this machine")
    if acc in ("gpu", "cuda", "auto") and gpus and t.devices > gpus:
        raise ConfigError(f"train.devices={t.devices}: only {gpus} GPU(s) visible here "
                          "(CUDA_VISIBLE_DEVICES)")


def _extra_loggers(name: str, out: Path, method: str, seed: int) -> list:
    """Lightning's own logger for ``train.logger`` (none for ``csv``), writing in ``out``."""
    check_logger(name)
    if name == "tensorboard":
        from lightning.pytorch.loggers import TensorBoardLogger

        return [TensorBoardLogger(save_dir=str(out), name="tensorboard", version="")]
    if name == "wandb":
        from lightning.pytorch.loggers import WandbLogger

        online = os.environ.get("WANDB_MODE", "offline") == "online"
        return [WandbLogger(save_dir=str(out), name=out.name, project="rwm",
                            offline=not online, tags=[method, f"seed{seed}"])]
    return []


def _rank() -> int:
    """This process's rank in a data-parallel training (0 outside one)."""
    return int(os.environ.get("LOCAL_RANK", "0") or 0)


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

    from models.data import SegmentDataModule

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
    rank = _rank() if ddp_process else 0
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
    if train.threads > 0:
        torch.set_num_threads(train.threads)
    L.seed_everything(seed, workers=True, verbose=False)
    m, t = model, train
    dm = SegmentDataModule(ds, frame_skip=m.frame_skip, segment=section.segment,
                           history=m.history, batch_size=t.batch_size, val_frac=t.val_frac,
                           seed=seed, num_workers=t.num_workers, heldout_frac=t.heldout_frac,
                           rank=rank, world=world, frames=reads_frames(method, model),
                           val_batches=t.val_batches, final_val_batches=t.final_val_batches)
    steps_per_epoch = dm.train_batches
    total = t.epochs * steps_per_epoch if t.epochs > 0 else t.max_steps
    kwargs = dict(**sections, resolution=ds.resolution, action_dim=ds.action_dim,
                  total_steps=total, **encoder_inputs(method, model, ds.env))
    module = module_class(method).for_training(kwargs, trains_on, dm)
    module.set_action_stats(dm.mean, dm.std)
    AtomicCheckpointIO, ResumeState, SafeExceptionCheckpoint, MetricsCSV = _callback_classes()
    val_every = max(1, min(t.val_every, total))
    ckpt = ModelCheckpoint(dirpath=ckdir, filename="step{step}", save_last=True, save_top_k=0,
                           every_n_train_steps=val_every, enable_version_counter=False)
    resume, resume_step, notes = _resume_point(ckdir, set_aside=rank == 0)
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
        logger=[logger, *_extra_loggers(t.logger, out, method, seed)] if rank == 0 else logger,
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
        with _stop_at_step_end(state), warnings.catch_warnings():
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
    _promote(final, out / "model.ckpt", module, total)
    write_json(out / "status.json", {"state": "done", "wall_s": wall})
    return out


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

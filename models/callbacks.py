"""The Lightning pieces of an exact, atomic, resumable training (``models.train.train``):
atomic checkpoint writes, the resume state every checkpoint carries, the interruption
checkpoint, the ``metrics.csv`` logger, the stop-at-the-end-of-a-step signal handlers and the
optional TensorBoard / W&B loggers.

This module imports Lightning; ``models.train`` imports it only inside ``train``, so that the
modules that read checkpoints and run folders (evaluation, probes, the report's helpers) start
without Lightning (measured with ``python -X importtime`` while two trainings ran: torch 4.5 s,
lightning.pytorch with torch 14.6 s)."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import sys
import threading
import time
from pathlib import Path

import torch
from lightning.pytorch.callbacks import Callback, OnExceptionCheckpoint
from lightning.pytorch.loggers.logger import Logger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_only

from envs.files import DiskFull, atomic_write_bytes, atomic_write_text
from envs.procs import note_signal
from models.checkpoints import rng_state, set_rng_state
from models.config import check_logger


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
            set_rng_state(self._rng_to_restore)
            self._rng_to_restore = None

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.epoch, self.batches = int(trainer.current_epoch), int(batch_idx) + 1
        self.rng = rng_state()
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


@contextlib.contextmanager
def stop_at_step_end(state):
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


def extra_loggers(name: str, out: Path, method: str, seed: int) -> list:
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

"""Training of any method with Lightning: resumable, seeded, NaN-safe.

A run folder holds ``config.json`` (the method, seed, the config sections the module is built
from, the dataset and its hash), ``checkpoints/last.ckpt`` (written every ``val_every`` steps and
on interruption), ``metrics.csv`` (Lightning's CSV logger), ``status.json`` (running / done /
failed) and, when done, ``model.ckpt`` and ``summary.json`` (with the device that trained it).
Running the same command again resumes from the newest checkpoint; a done run is not retrained;
a failed (diverged) run is reported again rather than silently retried.

The checkpoint is self-contained: its hyperparameters are the module's config sections as plain
dicts, validated by ``models.config`` when ``load_module`` rebuilds it.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import sys
import time
from pathlib import Path

import torch

from envs.config import Section
from envs.files import read_json, write_json
from models.config import ModelConfig, TrainConfig
from models.methods import method as method_spec
from models.methods import module_class


class TrainingFailed(RuntimeError):
    """A run that diverged or crashed; the message says why and where it is recorded."""


def load_module(run_dir: str | Path, device: str | torch.device = "cpu"):
    """The trained module of a finished run folder, in eval mode, on ``device``."""
    run_dir = Path(run_dir)
    info = read_json(run_dir / "config.json")
    if info is None or not (run_dir / "model.ckpt").exists():
        raise FileNotFoundError(f"{run_dir}: no finished model")
    cls = module_class(info["method"])
    mod = cls.load_from_checkpoint(run_dir / "model.ckpt", map_location=torch.device(device),
                                   weights_only=False)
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
    trained = str(read_json(Path(run_dir) / "summary.json", {}).get("device_type", "cpu"))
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


def _newest_checkpoint(ckdir: Path) -> Path | None:
    cands = [p for p in ckdir.glob("*.ckpt") if p.is_file()]
    return max(cands, key=lambda p: p.stat().st_mtime) if cands else None


def train(method: str, ds, out: Path, *, model: ModelConfig, section: Section,
          train: TrainConfig, seed: int, trains_on: str | Path | None = None) -> Path:
    """Train ``method`` on dataset ``ds`` into run folder ``out``; return ``out``.

    ``section`` is the method's own config section (``models.methods.Method.section``);
    ``trains_on`` the finished run folder of the model it trains on, if it has one (GC-IDM on
    the frozen LeWM).
    """
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint, OnExceptionCheckpoint
    from lightning.pytorch.loggers import CSVLogger

    from models.data import SegmentDataModule

    spec = method_spec(method)
    out = Path(out)
    status = read_json(out / "status.json", {})
    if status.get("state") == "done" and (out / "model.ckpt").exists():
        return out
    if status.get("state") == "failed":
        raise TrainingFailed(f"{method} on {ds.env} (seed {seed}) failed before: "
                             f"{status.get('error')}; see {out} (delete it to retry)")
    out.mkdir(parents=True, exist_ok=True)
    sections = {"model": model.model_dump(mode="json"),
                spec.section: section.model_dump(mode="json"),
                "train": train.model_dump(mode="json")}
    write_json(out / "config.json", {"method": method, "seed": seed, **sections,
                                     "dataset": str(ds.root), "dataset_hash": ds.content_hash,
                                     "trains_on": str(trains_on) if trains_on else None})
    if train.threads > 0:
        torch.set_num_threads(train.threads)
    L.seed_everything(seed, workers=True, verbose=False)
    m, t = model, train
    dm = SegmentDataModule(ds, frame_skip=m.frame_skip, segment=section.segment,
                           history=m.history, batch_size=t.batch_size, val_frac=t.val_frac,
                           seed=seed, num_workers=t.num_workers, heldout_frac=t.heldout_frac)
    steps_per_epoch = max(1, len(dm.train_set) // min(t.batch_size, len(dm.train_set)))
    total = t.epochs * steps_per_epoch if t.epochs > 0 else t.max_steps
    kwargs = dict(**sections, resolution=ds.resolution, action_dim=ds.action_dim,
                  total_steps=total)
    module = module_class(method).for_training(kwargs, trains_on, dm)
    module.set_action_stats(dm.mean, dm.std)
    ckdir = out / "checkpoints"
    ckpt = ModelCheckpoint(dirpath=ckdir, filename="step{step}", save_last=True, save_top_k=0,
                           every_n_train_steps=max(1, min(t.val_every, total)))
    interrupt = OnExceptionCheckpoint(dirpath=ckdir, filename="interrupted")
    val_every = max(1, min(t.val_every, total))
    trainer = L.Trainer(
        max_steps=total, max_epochs=-1, precision=t.precision, gradient_clip_val=t.grad_clip,
        accelerator="auto", devices=1, logger=CSVLogger(out, name="", version=""),
        callbacks=[ckpt, interrupt], val_check_interval=val_every,
        check_val_every_n_epoch=None, num_sanity_val_steps=0,
        log_every_n_steps=max(1, min(10, total // 20)),
        enable_progress_bar=sys.stderr.isatty(), enable_model_summary=False,
        default_root_dir=out,
    )
    resume = _newest_checkpoint(ckdir)
    write_json(out / "status.json", {"state": "running", "resumed_from": str(resume or "")})
    t0 = time.perf_counter()
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=str(resume) if resume else None)
    except SystemExit:  # Lightning turns Ctrl-C into sys.exit(1) after its checkpoint callback
        if trainer.interrupted:
            raise KeyboardInterrupt from None
        raise
    except FloatingPointError as e:
        write_json(out / "status.json", {"state": "failed", "error": str(e)})
        raise TrainingFailed(f"{method} on {ds.env} (seed {seed}) diverged: {e}; "
                             f"recorded as failed in {out}") from None
    if trainer.interrupted:
        raise KeyboardInterrupt
    wall = time.perf_counter() - t0 + float(status.get("wall_s", 0.0))
    # final validation, so the summary reflects the final weights
    trainer.validate(module, datamodule=dm, verbose=False)
    metrics = {k: v for k, v in trainer.callback_metrics.items()}
    metrics = {k: float(v) for k, v in metrics.items() if k.startswith("val/")}
    if any(not math.isfinite(v) for k, v in metrics.items() if "r2" not in k):
        write_json(out / "status.json", {"state": "failed", "error": "non-finite validation"})
        raise TrainingFailed(f"{method} on {ds.env}: non-finite validation metrics {metrics}")
    final = ckdir / "last.ckpt"
    if not final.exists():
        trainer.save_checkpoint(final)
    tmp = out / "model.ckpt.tmp"
    shutil.copyfile(final, tmp)
    os.replace(tmp, out / "model.ckpt")
    device = trainer.strategy.root_device
    write_json(out / "summary.json", {"method": method, "env": ds.env, "seed": seed,
                                      "device_type": device.type, "device": device_label(device),
                                      "steps": int(trainer.global_step), "wall_s": round(wall, 1),
                                      "train_samples": len(dm.train_set),
                                      "val_samples": len(dm.val_set), **metrics})
    write_json(out / "status.json", {"state": "done", "wall_s": wall})
    return out

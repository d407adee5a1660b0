"""What one GPU does with the paper preset, in one short command (``harness bench gpu``):
training images/s and samples/s through Lightning, the peak GPU memory of training, and
evaluation episodes/s under the protocol.

The model is the preset's (paper: ViT-Tiny/14 at 224 px, batch 128, bf16), trained for
``steps`` timed steps after a warm-up on a small dataset of the preset's resolution (``data
episodes`` episodes, collected once into the runs folder, content-addressed like any dataset).
Images are frames through the encoder: batch x frames per segment. The evaluation runs
``episodes`` episodes of the protocol (``eval.num_envs`` at a time, the planner batched across
them) with the briefly trained model; a model that rarely reaches its goals uses the whole
budget, so episodes/s is the rate of full-budget episodes, the protocol's worst case.
"""

from __future__ import annotations

import resource
import time
import warnings
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from envs.files import write_json
from harness.config import Config, apply_overrides
from harness.evaluate import run_episodes, sample_starts
from harness.logs import quiet_libraries
from harness.stages import collect, open_dataset
from models.devices import device_label
from models.methods import METHODS, load, module_class

console = Console()
if not console.is_terminal:
    console = Console(width=140)

WARMUP = 3
"""Training steps before the timed ones (cuDNN autotuning, allocator growth)."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_gpu(cfg: Config, *, runs: Path, device: str = "cuda", method: str = "rwm",
              steps: int = 20, episodes: int = 0, data_episodes: int = 8) -> dict:
    """Measure training and evaluation of ``method`` at ``cfg``'s sizes on ``device``; print
    one table and return its row."""
    import lightning as L
    from lightning.pytorch.callbacks import Callback

    from models.data import SegmentDataModule

    quiet_libraries()
    dev = torch.device(device)
    spec = METHODS[method]
    cfg = apply_overrides(cfg, [f"data.episodes={data_episodes}",
                                f"data.episodes_per_shard={min(data_episodes, 50)}"])
    collect(cfg, runs)
    ds = open_dataset(cfg, runs, verify=False)
    m, t, section = cfg.model, cfg.train, getattr(cfg, spec.section)
    dm = SegmentDataModule(ds, frame_skip=m.frame_skip, segment=section.segment,
                           history=m.history, batch_size=t.batch_size, val_frac=t.val_frac,
                           seed=0, num_workers=t.num_workers)
    dm.setup("fit")
    total = WARMUP + steps
    kwargs = dict(model=m.model_dump(mode="json"), train=t.model_dump(mode="json"),
                  resolution=ds.resolution, action_dim=ds.action_dim, total_steps=total)
    kwargs[spec.section] = section.model_dump(mode="json")
    torch.manual_seed(0)
    module = module_class(method).for_training(kwargs, None, dm)
    module.set_action_stats(dm.mean, dm.std)

    class Timer(Callback):
        t0 = t1 = None

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == WARMUP:
                _sync(dev)
                if dev.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(dev)
                self.t0 = time.perf_counter()
                self.frames = batch["frames"].shape[1]

        def on_train_end(self, trainer, pl_module):
            _sync(dev)
            self.t1 = time.perf_counter()

    timer = Timer()
    trainer = L.Trainer(max_steps=total, max_epochs=-1, precision=t.precision,
                        gradient_clip_val=t.grad_clip, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0, num_sanity_val_steps=0, callbacks=[timer],
                        accelerator="gpu" if dev.type == "cuda" else dev.type, devices=1)
    with warnings.catch_warnings():  # no validation here, on purpose
        warnings.filterwarnings("ignore", message=".*no `val_dataloader`.*")
        trainer.fit(module, train_dataloaders=dm.train_dataloader())
    dt = timer.t1 - timer.t0
    bs = min(t.batch_size, len(dm.train_set))
    if dev.type == "cuda":
        peak, peak_what = torch.cuda.max_memory_allocated(dev) / 2**30, "peak GPU memory GiB"
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        peak_what = "peak RSS GiB"

    ev = cfg.eval
    n = episodes or ev.num_envs
    ev = ev.model_copy(update={"episodes": n})
    module = module.to(dev).eval()
    planner = load(spec.planner)(module, cfg.plan, seed=0, device=dev)
    starts = sample_starts(ds, ev, 0)
    t0 = time.perf_counter()
    res = run_episodes(cfg.env, planner, ds.state[starts], ds.state[starts + ev.goal_offset],
                       resolution=ds.resolution, env_kwargs=ds.env_kwargs, budget=ev.budget,
                       goal_offset=ev.goal_offset, num_envs=ev.num_envs)
    _sync(dev)
    eval_s = time.perf_counter() - t0
    row = {"device": device_label(dev), "method": method, "env": cfg.env, "preset": cfg.preset,
           "encoder": m.encoder, "resolution": ds.resolution, "batch": bs,
           "precision": t.precision, "steps": steps,
           "images_s": steps * bs * timer.frames / dt, "samples_s": steps * bs / dt,
           "step_s": dt / steps, "peak_gib": peak, "peak_what": peak_what,
           "eval_episodes": len(res), "num_envs": ev.num_envs,
           "episodes_s": len(res) / eval_s, "env_steps_s": sum(
               r.steps_to_success if r.success else ev.budget for r in res) / eval_s}
    tab = Table(title=f"{method} on {row['device']}: {cfg.preset} preset ({m.encoder}, "
                      f"{ds.resolution} px, batch {bs}, {t.precision}; {cfg.env})")
    for c in ("training images/s", "samples/s", "s/step", row["peak_what"],
              f"eval episodes/s ({ev.num_envs} at a time)", "eval env steps/s"):
        tab.add_column(c)
    tab.add_row(f"{row['images_s']:.0f}", f"{row['samples_s']:.1f}", f"{row['step_s']:.3f}",
                f"{peak:.2f}", f"{row['episodes_s']:.2f}", f"{row['env_steps_s']:.0f}")
    console.print(tab)
    out = bench_file(runs, row, dev.type)
    write_json(out, row)
    console.print(f"saved to {out}" + (" (read by `harness run ... --rehearse`)"
                                        if dev.type == "cuda" else ""))
    return row


def bench_file(runs: Path, row: dict, device_type: str) -> Path:
    """Where a bench row is kept: ``<runs>/bench/gpu-<method>-<env>-<preset>.json`` for a GPU
    (the rows :mod:`harness.rehearse` predicts GPU costs from), ``cpu-...`` for a CPU row (a
    CPU measurement never stands for a GPU)."""
    kind = "gpu" if device_type == "cuda" else "cpu"
    return Path(runs) / "bench" / f"{kind}-{row['method']}-{row['env']}-{row['preset']}.json"

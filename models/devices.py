"""Devices: what a run trained on (provenance), where a finished run is loaded, whether this
machine has the devices a training asks for, and this process's data-parallel rank."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from envs.config import ConfigError
from envs.files import read_json
from models.config import TrainConfig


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


def check_devices(t: TrainConfig) -> None:
    """A ConfigError when this machine lacks the devices ``t`` asks for (a GPU accelerator
    without a visible GPU, more GPUs than are visible, MPS off a Mac, more torch threads than
    cores)."""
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
    cores = os.cpu_count() or 1
    if t.threads > cores:
        raise ConfigError(f"train.threads={t.threads} exceeds this machine's {cores} cores")


def ddp_rank() -> int:
    """This process's rank in a data-parallel training (0 outside one)."""
    return int(os.environ.get("LOCAL_RANK", "0") or 0)

"""The probe section (``probe``): the frozen-encoder MLP probes."""

from __future__ import annotations

from pydantic import Field

from envs.config import Section


class ProbeConfig(Section):
    """Frozen-encoder probes."""

    epochs: int = Field(1, ge=1)
    """Probe training epochs (the paper: one)."""
    hidden: int = Field(128, ge=1)
    """Probe MLP hidden width."""
    lr: float = Field(1e-3, gt=0)
    """Probe learning rate."""
    batch_size: int = Field(256, ge=1)
    """Probe batch size."""
    val_frac: float = Field(0.2, gt=0, lt=1)
    """Fraction of episodes in the episode-split validation set."""

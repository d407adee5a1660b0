"""Encoders by name: a CPU-sized GroupNorm CNN and ViT-Tiny/14 in plain torch over images, and an
MLP over the env's probe state (the state track).

The image encoders take uint8 images (B, H, W, 3), the state encoder probe states (B, P); all
return (B, latent_dim) after the latent normalisation.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from models.config import STATE_ENCODERS


class StateFeatures(nn.Module):
    """Probe states (..., P) -> standardised features (..., P + #angles): the linear entries,
    then cos and sin of the angles (``EnvSpec.probe_angles``), so nothing jumps where an angle
    wraps; ``mean`` and ``std`` are fitted on the training rows (:meth:`fit`) and saved."""

    def __init__(self, probe_dim: int, angles: tuple[int, ...]):
        super().__init__()
        self.angles = tuple(int(a) for a in angles)
        self.linear = tuple(i for i in range(probe_dim) if i not in self.angles)
        dim = feature_dim(probe_dim, self.angles)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def raw(self, s: torch.Tensor) -> torch.Tensor:
        s = s.double()
        parts = [s[..., list(self.linear)]]
        if self.angles:
            a = s[..., list(self.angles)]
            parts += [torch.cos(a), torch.sin(a)]
        return torch.cat(parts, -1).float()

    def fit(self, states: np.ndarray) -> None:
        f = self.raw(torch.as_tensor(np.asarray(states, np.float64)))
        self.mean.copy_(f.mean(0))
        self.std.copy_(f.std(0).clamp_min(1e-6))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return (self.raw(s) - self.mean) / self.std


def feature_dim(probe_dim: int, angles: tuple[int, ...]) -> int:
    return probe_dim + len(angles)


class StateMLP(nn.Module):
    """The state encoder: :class:`StateFeatures`, ``layers`` SiLU layers of ``hidden`` units,
    then a linear layer to the latent."""

    def __init__(self, probe_dim: int, angles: tuple[int, ...], latent_dim: int,
                 hidden: int = 256, layers: int = 2):
        super().__init__()
        self.features = StateFeatures(probe_dim, angles)
        dims = [feature_dim(probe_dim, tuple(angles))] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.SiLU()]
        self.net = nn.Sequential(*mods, nn.Linear(dims[-1], latent_dim))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.net(self.features(states))


def to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [-1, 1]."""
    x = images.permute(0, 3, 1, 2).float()
    return x.div_(127.5).sub_(1.0)


class LatentNorm(nn.Module):
    """``batchnorm``: per-dimension standardisation without learned scale (affine off), so
    L_consist cannot be met by shrinking z, and it commutes with interpolation; ``layernorm``:
    per-sample, no affine; ``none``."""

    def __init__(self, kind: str, dim: int):
        super().__init__()
        self.kind = kind
        if kind == "batchnorm":
            self.norm = nn.BatchNorm1d(dim, affine=False, momentum=0.05)
        elif kind == "layernorm":
            self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        else:
            self.norm = nn.Identity()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.norm(z.float())


class CNNEncoder(nn.Module):
    """Four stride-2 conv layers (width w, 2w, 4w, 8w), GroupNorm, SiLU, then a linear head."""

    def __init__(self, resolution: int, latent_dim: int, width: int = 16):
        super().__init__()
        chans = [3, width, 2 * width, 4 * width, 8 * width]
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(cin, cout, 4, stride=2, padding=1),
                       nn.GroupNorm(min(8, cout // 4), cout), nn.SiLU()]
        self.conv = nn.Sequential(*layers)
        side = resolution // 16
        self.head = nn.Linear(chans[-1] * side * side, latent_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        h = self.conv(to_float(images))  # (B, 8w, H/16, W/16)
        return self.head(h.flatten(1))


class ViTEncoder(nn.Module):
    """ViT-Tiny/14: patch 14, width 192, depth 12, 3 heads, MLP 768, CLS token, from scratch."""

    def __init__(self, resolution: int, latent_dim: int, patch: int = 14, dim: int = 192,
                 depth: int = 12, heads: int = 3, mlp: int = 768):
        super().__init__()
        if resolution % patch:
            raise ValueError(f"ViT patch {patch} must divide the resolution {resolution}")
        n = (resolution // patch) ** 2
        self.patch = nn.Conv2d(3, dim, patch, stride=patch)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, n + 1, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, mlp, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, latent_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.patch(to_float(images)).flatten(2).transpose(1, 2)  # (B, N, dim)
        x = torch.cat([self.cls.expand(len(x), -1, -1), x], 1) + self.pos
        x = self.norm(self.blocks(x))
        return self.head(x[:, 0])


class Encoder(nn.Module):
    """Backbone + latent normalisation. ``obs_dim`` and ``obs_angles`` (the probe state's size
    and angle indices) are needed by the state encoder only."""

    def __init__(self, name: str, resolution: int, latent_dim: int, width: int = 16,
                 latent_norm: str = "batchnorm", *, obs_dim: int = 0,
                 obs_angles: tuple[int, ...] = (), mlp_hidden: int = 256, mlp_layers: int = 2):
        super().__init__()
        self.reads_state = name in STATE_ENCODERS
        if name == "cnn":
            self.backbone = CNNEncoder(resolution, latent_dim, width)
        elif name == "vit_tiny":
            self.backbone = ViTEncoder(resolution, latent_dim)
        elif name == "mlp":
            if obs_dim < 1:
                raise ValueError("the mlp state encoder needs the probe state's size (obs_dim)")
            self.backbone = StateMLP(obs_dim, tuple(obs_angles), latent_dim, mlp_hidden,
                                     mlp_layers)
        else:
            raise ValueError(f"unknown encoder {name!r}; choose from cnn, vit_tiny, mlp")
        self.norm = LatentNorm(latent_norm, latent_dim)

    def fit(self, states: np.ndarray) -> None:
        """The state encoder's input standardisation, from the training rows' probe states."""
        if self.reads_state:
            self.backbone.features.fit(states)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 images (..., H, W, 3) or probe states (..., P) -> (..., D)."""
        event = 1 if self.reads_state else 3
        lead = obs.shape[:-event]
        z = self.backbone(obs.reshape(-1, *obs.shape[-event:]))
        return self.norm(z).reshape(*lead, -1)

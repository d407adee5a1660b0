"""Image encoders by name: a CPU-sized GroupNorm CNN and ViT-Tiny/14 in plain torch.

Both take uint8 images (B, H, W, 3) and return (B, latent_dim) after the latent normalisation.
"""

from __future__ import annotations

import torch
from torch import nn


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
    """Backbone + latent normalisation."""

    def __init__(self, name: str, resolution: int, latent_dim: int, width: int = 16,
                 latent_norm: str = "batchnorm"):
        super().__init__()
        if name == "cnn":
            self.backbone = CNNEncoder(resolution, latent_dim, width)
        elif name == "vit_tiny":
            self.backbone = ViTEncoder(resolution, latent_dim)
        else:
            raise ValueError(f"unknown encoder {name!r}; choose from cnn, vit_tiny")
        self.norm = LatentNorm(latent_norm, latent_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (..., H, W, 3) -> (..., D)."""
        lead = images.shape[:-3]
        z = self.backbone(images.reshape(-1, *images.shape[-3:]))
        return self.norm(z).reshape(*lead, -1)

"""The damage scorer: a PointNet autoencoder of local surface patches with a height-grid decoder.

Encoder: a shared per-point MLP on a patch's points (in the patch frame, see
:mod:`detector.patches`) with batch norm and ReLU, then a global max pool into a small latent
code. Decoder: fully connected layers to a ``grid x grid`` height field over the patch's unit
square, so the reconstruction is ``grid**2`` points ``(x, y, h(x, y))``. Trained on undamaged
surface only, the bottleneck learns smooth shapes (planes, curved skins, creases); a point's
score is how far it lies *below* the reconstructed surface at its ``(x, y)``, in metres, since
damage dents a surface inward.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar, cast

import torch
import torch.nn.functional as F
from torch import nn

from detector.model import Fused, cached_fused, shared_max_fused


class TupleFields:
    """Dataclass mixin: a plain-JSON ``to_dict`` (tuples as lists) and its ``from_dict``."""

    __dataclass_fields__: ClassVar[dict[str, Any]]  # set by @dataclass on the subclass

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict):
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


@dataclass(frozen=True)
class PatchAEConfig(TupleFields):
    """Patch autoencoder shape (validated)."""

    widths: tuple[int, ...] = (64, 64, 128)
    latent: int = 16
    decoder_widths: tuple[int, ...] = (128, 128)
    grid: int = 8

    def __post_init__(self) -> None:
        if not self.widths or min(self.widths) < 1:
            raise ValueError(f"PatchAEConfig.widths must be positive, got {self.widths}")
        if self.latent < 1:
            raise ValueError(f"PatchAEConfig.latent must be >= 1, got {self.latent}")
        if not self.decoder_widths or min(self.decoder_widths) < 1:
            raise ValueError(
                f"PatchAEConfig.decoder_widths must be positive, got {self.decoder_widths}"
            )
        if self.grid < 2:
            raise ValueError(f"PatchAEConfig.grid must be >= 2, got {self.grid}")


def mlp(widths: list[int], norm: bool) -> nn.Sequential:
    """Linear layers of the given widths, each followed by (batch norm and) ReLU."""
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:], strict=True):
        layers.append(nn.Linear(a, b))
        if norm:
            layers.append(nn.BatchNorm1d(b))
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def fused_layers(layers: nn.Sequential) -> Fused:
    """(weight (C_in, C_out), bias) per linear layer of an :func:`mlp`, eval-mode BN folded in."""
    modules, i = list(layers), 0
    fused: Fused = []
    while i < len(modules):
        linear = cast(nn.Linear, modules[i])  # mlp(): Linear, (BatchNorm1d,) ReLU
        weight: torch.Tensor = linear.weight
        bias: torch.Tensor = linear.bias
        if i + 1 < len(modules) and isinstance(bn := modules[i + 1], nn.BatchNorm1d):
            assert bn.running_var is not None and bn.running_mean is not None  # tracked stats
            scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            weight, bias = weight * scale[:, None], (bias - bn.running_mean) * scale + bn.bias
            i += 1
        fused.append((weight.t().contiguous(), bias))
        i += 2  # the ReLU
    return fused


def shared_max(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """An :func:`mlp` applied to every point of sets (M, K, C), then the max over K: (M, C_out).

    Without gradients in eval mode it takes the fused path (batch norm folded into the linear
    layers, the last bias and ReLU after the max), which gives the same values faster.
    """
    m, k, c = x.shape
    if layers.training or torch.is_grad_enabled():
        return layers(x.reshape(m * k, c)).reshape(m, k, -1).amax(dim=1)
    return shared_max_fused(x, cached_fused(layers, lambda: fused_layers(layers)), "relu")


class PatchAE(nn.Module):
    """Encode patches (M, K, 3) and decode height grids (M, grid, grid), metres."""

    def __init__(self, config: PatchAEConfig | None = None) -> None:
        super().__init__()
        self.config = config or PatchAEConfig()
        c = self.config
        self.encoder = mlp([3, *c.widths], norm=True)
        self.to_latent = nn.Linear(c.widths[-1], c.latent)
        self.decoder = nn.Sequential(
            mlp([c.latent, *c.decoder_widths], norm=False),
            nn.Linear(c.decoder_widths[-1], c.grid * c.grid),
        )

    def forward(self, local: torch.Tensor) -> torch.Tensor:
        code = self.to_latent(shared_max(self.encoder, local))
        return self.decoder(code).reshape(len(local), self.config.grid, self.config.grid)


def surface_height(heights: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear height (M, K) of grids (M, G, G) at unit-square coordinates xy (M, K, 2).

    Outside the square the border heights are extended.
    """
    sample = F.grid_sample(
        heights[:, None],
        xy[:, None].clamp(-1, 1),
        mode="bilinear",
        padding_mode="border",
        align_corners=True,
    )
    return sample[:, 0, 0]

"""Per-point damage head: learns which reconstruction residuals are damage.

The patch autoencoder (:mod:`detector.patch_model`) reconstructs the smooth local surface and a
point's residual is its depth below it. Raw residuals have a long tail on undamaged surface:
patches at the edge of a scan, or across two faces of a component, reconstruct poorly there.
The head sees, for every point, its patch-frame coordinates and residual together with a
summary of its patch (a PointNet over the patch members' coordinates and residuals, plus the
patch radius), and outputs a damage logit. It is trained with the per-point damage masks of
the training captures, so it learns to trust a residual inside a clean, single-surface patch
and to discount one at a ragged edge.

Inputs per point: ``x, y`` (patch frame, unit disc), ``z`` and the residual (metres, times
``height_scale``), and the in-plane distance from the patch centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from detector.patch_model import TupleFields, mlp, shared_max
from detector.validation import check_finite_fields

N_POINT_FEATURES = 5


@dataclass(frozen=True)
class PointHeadConfig(TupleFields):
    """Damage head shape (validated)."""

    context_widths: tuple[int, ...] = (32, 64)
    head_widths: tuple[int, ...] = (64, 32)
    height_scale: float = 100.0
    """Metres to network units for heights and residuals (100: centimetres)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        for name in ("context_widths", "head_widths"):
            widths = getattr(self, name)
            if not widths or min(widths) < 1:
                raise ValueError(f"PointHeadConfig.{name} must be positive ints, got {widths}")
        if self.height_scale <= 0:
            raise ValueError(f"PointHeadConfig.height_scale must be > 0, got {self.height_scale}")


def point_features(local: torch.Tensor, depth: torch.Tensor, height_scale: float) -> torch.Tensor:
    """Features (..., 5) of points from patch-frame coordinates (..., 3) and residuals (...)."""
    xy = local[..., :2]
    return torch.cat(
        [
            xy,
            local[..., 2:] * height_scale,
            depth[..., None] * height_scale,
            xy.norm(dim=-1, keepdim=True),
        ],
        dim=-1,
    )


class PointHead(nn.Module):
    """Logits (B, N) of points given their features and their patches' members."""

    def __init__(self, config: PointHeadConfig | None = None) -> None:
        super().__init__()
        self.config = config or PointHeadConfig()
        c = self.config
        self.context = mlp([N_POINT_FEATURES, *c.context_widths], norm=True)
        # The head's first layer on [point features, patch code], split in two so that the
        # code's part is computed once per patch instead of once per point.
        self.point_in = nn.Linear(N_POINT_FEATURES, c.head_widths[0])
        self.code_in = nn.Linear(c.context_widths[-1] + 1, c.head_widths[0], bias=False)
        self.head = nn.Sequential(
            nn.ReLU(),
            mlp(list(c.head_widths), norm=False),
            nn.Linear(c.head_widths[-1], 1),
        )

    def patch_codes(self, members: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """Codes (B, P, H) from member features (B, P, K, 5) and patch radii (B, P), metres."""
        b, p, k, f = members.shape
        pooled = shared_max(self.context, members.reshape(b * p, k, f)).reshape(b, p, -1)
        return self.code_in(torch.cat([pooled, radius[..., None]], dim=-1))

    def forward(
        self, features: torch.Tensor, codes: torch.Tensor, patch: torch.Tensor
    ) -> torch.Tensor:
        """Logits (B, N) of points with features (B, N, 5) in patches (B, N) of ``codes``."""
        rows = torch.arange(len(codes), device=codes.device)[:, None]
        return self.head(self.point_in(features) + codes[rows, patch])[..., 0]

"""Point clouds in, damage scores out: the public scorer behind ``detector.load().score``.

A :class:`Detector` holds two networks:

* the thesis's multi-output PointNet (:class:`detector.model.PointNet`) on the whole cloud,
  normalised to unit size: the component's class, and the thesis's reconstruction score
  (Chamfer distance between the cloud and its decoded reconstruction, in normalised units);
* the patch autoencoder (:class:`detector.patch_model.PatchAE`) at metric scale: every input
  point is taken into the frame of its nearest patch and scored by how far (metres) it lies
  below the reconstructed surface there. The cloud's anomaly score is the mean of its
  ``top_k`` highest point scores, so a small crater is not averaged away by a large clean skin.

Clouds are (N, 3) float arrays in a sensor frame (the sensor at the origin, metres), N >= 16.
Scores do not depend on point order: each cloud is sorted lexicographically before it is
resampled to ``n_points``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from detector.chamfer import chamfer_distance
from detector.model import LABELS, PointNet, PointNetConfig, normalize_clouds
from detector.patch_model import PatchAE, PatchAEConfig
from detector.patches import PatchConfig, extract_patches, nearest_patch, to_patch_frame

MIN_POINTS = 16


@dataclass(frozen=True)
class ScoringConfig:
    """How a cloud is turned into scores (validated)."""

    n_points: int = 2048
    top_k: int = 10
    patches: PatchConfig = field(default_factory=PatchConfig)
    reconstruction_score: bool = True
    """Compute the thesis's Chamfer score too (about half the scoring time at 2,048 points)."""

    def __post_init__(self) -> None:
        if self.n_points < MIN_POINTS:
            raise ValueError(f"ScoringConfig.n_points must be >= {MIN_POINTS}, got {self.n_points}")
        if self.top_k < 1:
            raise ValueError(f"ScoringConfig.top_k must be >= 1, got {self.top_k}")


@dataclass(frozen=True)
class ModelConfig:
    """Both networks and the scoring settings of a detector."""

    classifier: PointNetConfig = field(default_factory=lambda: PointNetConfig(n_points=1024))
    patch_ae: PatchAEConfig = field(default_factory=PatchAEConfig)
    scoring: ScoringConfig = field(default_factory=lambda: ScoringConfig(n_points=1024))

    def to_dict(self) -> dict:
        return {
            "classifier": self.classifier.to_dict(),
            "patch_ae": self.patch_ae.to_dict(),
            "scoring": {**asdict(self.scoring), "patches": asdict(self.scoring.patches)},
        }

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        scoring = dict(data["scoring"])
        scoring["patches"] = PatchConfig(**scoring["patches"])
        return cls(
            classifier=PointNetConfig(**data["classifier"]),
            patch_ae=PatchAEConfig.from_dict(data["patch_ae"]),
            scoring=ScoringConfig(**scoring),
        )


@dataclass(frozen=True)
class DamageScore:
    """The detector's verdict on one cloud."""

    label: int
    """Predicted component class (index into :data:`detector.model.LABELS`)."""
    class_probs: np.ndarray = field(repr=False)
    """(4,) softmax probabilities over cone, cube, cylinder, pyramid."""
    score: float
    """Anomaly score: mean of the ``top_k`` largest point scores, metres."""
    is_damaged: bool
    """``score > threshold``."""
    point_scores: np.ndarray = field(repr=False)
    """(N,) per input point: depth below the reconstructed local surface, metres (>= 0)."""
    reconstruction_score: float
    """The thesis's score: Chamfer distance to the decoded cloud, normalised units."""

    @property
    def label_name(self) -> str:
        return LABELS[self.label]


class DetectorNet(nn.Module):
    """The two networks of a detector, as one module (one state dict, one checkpoint)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.classifier = PointNet(config.classifier)
        self.patch_ae = PatchAE(config.patch_ae)


def canonical_resample(points: np.ndarray, n_points: int) -> np.ndarray:
    """Sort a cloud lexicographically, then take ``n_points`` evenly spaced (cycling if short).

    Order-independent and deterministic, so scores are permutation invariant.
    """
    order = np.lexsort(points.T[::-1])
    pick = np.linspace(0, len(points), n_points, endpoint=False).astype(int) % len(points)
    return points[order[pick]]


def _as_cloud(points: np.ndarray | torch.Tensor, index: int) -> np.ndarray:
    cloud = np.array(points, dtype=np.float32)  # a private, writable copy
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"cloud {index}: points must be an (N, 3) array, got shape {cloud.shape}")
    if len(cloud) < MIN_POINTS:
        raise ValueError(f"cloud {index}: needs at least {MIN_POINTS} points, got {len(cloud)}")
    if not np.isfinite(cloud).all():
        raise ValueError(f"cloud {index}: points contain NaN or infinity")
    return cloud


def patch_point_scores(
    net: PatchAE,
    points: torch.Tensor,
    valid: torch.Tensor,
    sampled: torch.Tensor,
    config: PatchConfig,
) -> torch.Tensor:
    """Depth (B, N) of every point below the reconstructed surface of its nearest patch.

    ``sampled`` (B, n, 3) are the resampled clouds the patches are cut from; ``points``
    (B, N, 3) with mask ``valid`` are all the input points to score.
    """
    patches = extract_patches(sampled, config)
    b, p, k, _ = patches.local.shape
    context = config.context(patches.local.reshape(b * p, k, 3))
    heights = net(context).reshape(b, p, net.config.grid, net.config.grid)
    assigned = nearest_patch(points, patches)
    local = to_patch_frame(points, patches, assigned)
    surface = grid_height_at(heights, assigned, local[..., :2])
    depth = (surface - local[..., 2]).clamp_min(0.0)
    return depth * valid


def grid_height_at(heights: torch.Tensor, patch: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear height (B, N) of grids (B, P, G, G) at points xy (B, N, 2) of patch (B, N).

    The same interpolation as :func:`~detector.patch_model.surface_height` (corners at -1 and
    1, border heights extended), gathering four corners per point instead of a grid per point.
    """
    b, p, g, _ = heights.shape
    pos = (xy.clamp(-1, 1) + 1) * (g - 1) / 2  # grid units: x -> column, y -> row
    low = pos.floor().clamp(0, g - 2)
    frac = pos - low
    col, row = low[..., 0].long(), low[..., 1].long()
    flat = heights.reshape(b, p * g * g)
    base = patch * g * g + row * g + col

    def corner(dr: int, dc: int) -> torch.Tensor:
        return flat.gather(1, base + dr * g + dc)

    fx, fy = frac[..., 0], frac[..., 1]
    top = corner(0, 0) * (1 - fx) + corner(0, 1) * fx
    bottom = corner(1, 0) * (1 - fx) + corner(1, 1) * fx
    return top * (1 - fy) + bottom * fy


class Detector:
    """Scores point clouds for damage (build with :func:`detector.load` or from a checkpoint)."""

    def __init__(
        self,
        net: DetectorNet,
        threshold: float,
        thresholds: dict[str, float] | None = None,
        metadata: dict | None = None,
    ) -> None:
        self.net = net.eval()
        self.config = net.config.scoring
        self.threshold = float(threshold)
        self.thresholds = dict(thresholds or {"default": self.threshold})
        self.metadata = dict(metadata or {})

    def score(self, points: np.ndarray) -> DamageScore:
        """Score one cloud (N, 3), metres, in a sensor frame."""
        return self.score_batch([points])[0]

    @torch.inference_mode()
    def score_batch(self, clouds: Sequence[np.ndarray]) -> list[DamageScore]:
        """Score clouds of any sizes together (one batched forward pass)."""
        if len(clouds) == 0:
            return []
        arrays = [_as_cloud(c, i) for i, c in enumerate(clouds)]
        n = self.config.n_points
        sampled = torch.from_numpy(np.stack([canonical_resample(a, n) for a in arrays]))
        longest = max(len(a) for a in arrays)
        points = torch.zeros(len(arrays), longest, 3)
        valid = torch.zeros(len(arrays), longest, dtype=torch.bool)
        for i, a in enumerate(arrays):
            points[i, : len(a)] = torch.from_numpy(a)
            valid[i, : len(a)] = True
        normalized, _, _ = normalize_clouds(sampled)
        out = self.net.classifier(normalized)
        probs = torch.softmax(out.logits, dim=-1).numpy()
        if out.reconstruction is not None and self.config.reconstruction_score:
            recon = chamfer_distance(normalized, out.reconstruction).numpy()
        else:
            recon = np.full(len(arrays), np.nan)
        depth = patch_point_scores(
            self.net.patch_ae, points, valid, sampled, self.config.patches
        ).numpy()
        results = []
        for i, a in enumerate(arrays):
            point_scores = depth[i, : len(a)].astype(np.float32)
            k = min(self.config.top_k, len(a))
            score = float(np.sort(point_scores)[-k:].mean())
            results.append(
                DamageScore(
                    label=int(probs[i].argmax()),
                    class_probs=probs[i],
                    score=score,
                    is_damaged=score > self.threshold,
                    point_scores=point_scores,
                    reconstruction_score=float(recon[i]),
                )
            )
        return results

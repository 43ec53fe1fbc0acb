"""Point clouds in, damage scores out: the public scorer behind ``detector.load().score``.

A :class:`Detector` holds these networks:

* the thesis's multi-output PointNet (:class:`detector.model.PointNet`) on the whole cloud,
  normalised to unit size: the component's class, and the thesis's reconstruction score
  (Chamfer distance between the cloud and its decoded reconstruction, in normalised units);
* the patch autoencoder (:class:`detector.patch_model.PatchAE`) at metric scale: every input
  point is taken into the frame of its nearest patch and its residual is how far (metres) it
  lies below the reconstructed surface there;
* the point head (:class:`detector.point_head.PointHead`): from a point's residual, its place
  in the patch and a summary of the patch, the probability that the point lies on damage;
* optionally the shape head (:class:`detector.shape_head.ShapeHead`): the component's class
  from the raw cloud's metric descriptors (:mod:`detector.descriptors`); where present it
  gives ``label`` and ``class_probs`` in place of the PointNet's softmax.

The cloud's anomaly score is the sigmoid of the mean of its ``top_k`` highest point logits, so
a small crater is not averaged away by a large clean skin.

Clouds are (N, 3) float arrays in a sensor frame (the sensor at the origin, metres), N >= 16.
Scores do not depend on point order: each cloud is sorted lexicographically before it is
resampled to ``n_points``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from detector.chamfer import chamfer_distance
from detector.constants import MIN_POINTS
from detector.descriptors import descriptors_batch
from detector.model import LABELS, PointNet, PointNetConfig, normalize_clouds
from detector.ordering import canonical_order
from detector.patch_model import PatchAE, PatchAEConfig, surface_height
from detector.patches import (
    PatchConfig,
    Patches,
    extract_patches,
    nearest_patch,
    to_patch_frame,
)
from detector.point_head import PointHead, PointHeadConfig, point_features
from detector.shape_head import ShapeHead, ShapeHeadConfig
from detector.validation import is_real

MAX_COORDINATE = 1e6
"""Largest accepted coordinate magnitude, metres: far beyond any scan, and small enough that
the patch covariances (squares of coordinates) stay finite in float32."""


@dataclass(frozen=True)
class ScoringConfig:
    """How a cloud is turned into scores (validated)."""

    n_points: int = 1024
    """Points a cloud is resampled to for the patch networks (the shipped detector's)."""
    top_k: int = 20
    """Highest point logits averaged into the cloud's score (the shipped detector's)."""
    patches: PatchConfig = field(default_factory=PatchConfig)
    reconstruction_score: bool = True
    """Compute the thesis's Chamfer score too (about half the scoring time at 2,048 points)."""
    resamples: int = 1
    """Resamples of a cloud scored together: each starts the canonical picks at another share
    of the stride, so its patches fall elsewhere. Point scores average the resamples' logits,
    the cloud's score is the highest of theirs (the damage networks cost this many times as
    much; the calibrated thresholds are for 1)."""
    resample_gate: float | None = None
    """With several resamples, score the others only for clouds whose first resample gives a
    point a raw logit of at least this; the rest keep the first resample's scores (the cost
    falls with the share of clouds that reach it). None: every cloud, every resample."""

    def __post_init__(self) -> None:
        if self.n_points < MIN_POINTS:
            raise ValueError(f"ScoringConfig.n_points must be >= {MIN_POINTS}, got {self.n_points}")
        if self.top_k < 1:
            raise ValueError(f"ScoringConfig.top_k must be >= 1, got {self.top_k}")
        if isinstance(self.resamples, bool) or not isinstance(self.resamples, int):
            raise ValueError(f"ScoringConfig.resamples must be an int >= 1, got {self.resamples!r}")
        if self.resamples < 1:
            raise ValueError(f"ScoringConfig.resamples must be >= 1, got {self.resamples}")
        if self.resample_gate is not None and not is_real(self.resample_gate):
            raise ValueError(
                f"ScoringConfig.resample_gate must be a finite number or None, "
                f"got {self.resample_gate!r}"
            )


@dataclass(frozen=True)
class ModelConfig:
    """Both networks and the scoring settings of a detector; the defaults are the shipped
    detector's (``python -m detector train`` takes its defaults from here)."""

    classifier: PointNetConfig = field(default_factory=lambda: PointNetConfig(n_points=512))
    patch_ae: PatchAEConfig = field(default_factory=PatchAEConfig)
    point_head: PointHeadConfig = field(default_factory=PointHeadConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    shape_head: ShapeHeadConfig | None = None
    """The metric-scale classification head (:mod:`detector.shape_head`); without one the
    PointNet's softmax is the class."""

    def to_dict(self) -> dict:
        out = {
            "classifier": self.classifier.to_dict(),
            "patch_ae": self.patch_ae.to_dict(),
            "point_head": self.point_head.to_dict(),
            "scoring": {**asdict(self.scoring), "patches": asdict(self.scoring.patches)},
        }
        if self.shape_head is not None:
            out["shape_head"] = self.shape_head.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        scoring = dict(data["scoring"])
        scoring["patches"] = PatchConfig(**scoring["patches"])
        return cls(
            classifier=PointNetConfig(**data["classifier"]),
            patch_ae=PatchAEConfig.from_dict(data["patch_ae"]),
            point_head=PointHeadConfig.from_dict(data["point_head"]),
            scoring=ScoringConfig(**scoring),
            shape_head=(
                ShapeHeadConfig.from_dict(data["shape_head"]) if "shape_head" in data else None
            ),
        )


@dataclass(frozen=True)
class DamageScore:
    """The detector's verdict on one cloud."""

    label: int
    """Predicted component class (index into :data:`detector.model.LABELS`); -1 if not asked."""
    class_probs: np.ndarray = field(repr=False)
    """(4,) probabilities over cone, cube, cylinder, pyramid: the shape head's where the
    detector has one, else the PointNet's softmax."""
    pointnet_probs: np.ndarray = field(repr=False)
    """(4,) the thesis PointNet's softmax (its confidence is the Ch. 5.1 Z-score's input)."""
    score: float
    """Anomaly score in (0, 1): sigmoid of the mean of the ``top_k`` largest point logits."""
    is_damaged: bool
    """``score > threshold``."""
    point_scores: np.ndarray = field(repr=False)
    """(N,) per input point: probability that it lies on damage."""
    point_depths: np.ndarray = field(repr=False)
    """(N,) per input point: depth below the reconstructed local surface, metres (>= 0)."""
    reconstruction_score: float
    """The thesis's score: Chamfer distance to the decoded cloud, normalised units."""

    @property
    def label_name(self) -> str:
        return LABELS[self.label] if self.label >= 0 else "unclassified"


class DetectorNet(nn.Module):
    """The networks of a detector, as one module (one state dict, one checkpoint)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.classifier = PointNet(config.classifier)
        self.patch_ae = PatchAE(config.patch_ae)
        self.point_head = PointHead(config.point_head)
        self.shape_head = ShapeHead(config.shape_head) if config.shape_head else None


def canonical_resample(points: np.ndarray, n_points: int, offset: float = 0.0) -> np.ndarray:
    """Sort a cloud lexicographically, then take ``n_points`` evenly spaced (cycling if short).

    Order-independent and deterministic, so scores are permutation invariant. ``offset`` in
    [0, 1) starts the picks that share of the stride later: another resample of the cloud.
    """
    return canonical_resamples(points, n_points, (offset,))[0]


def canonical_resamples(points: np.ndarray, n_points: int, offsets: Sequence[float]) -> np.ndarray:
    """(len(offsets), n_points, 3): :func:`canonical_resample` at each offset, sorting once."""
    order = canonical_order(points)
    start = np.linspace(0, len(points), n_points, endpoint=False)
    picks = start + np.asarray(offsets, np.float64)[:, None] * (len(points) / n_points)
    return points[order[picks.astype(int) % len(points)]]


def classifier_input(sampled: torch.Tensor, n_points: int) -> torch.Tensor:
    """Evenly strided ``n_points`` of resampled clouds (B, n, 3), normalised to unit size.

    The classifier may use fewer points than the patches; striding a canonical (or random)
    resample keeps it canonical (or random).
    """
    n = sampled.shape[1]
    if n_points < n:
        sampled = sampled[:, torch.linspace(0, n - 1, n_points, device=sampled.device).long()]
    return normalize_clouds(sampled)[0]


def _as_cloud(points: np.ndarray | torch.Tensor, index: int) -> np.ndarray:
    cloud = np.array(points, dtype=np.float32)  # a private, writable copy
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"cloud {index}: points must be an (N, 3) array, got shape {cloud.shape}")
    if len(cloud) < MIN_POINTS:
        raise ValueError(f"cloud {index}: needs at least {MIN_POINTS} points, got {len(cloud)}")
    if not np.isfinite(cloud).all():
        raise ValueError(f"cloud {index}: points contain NaN or infinity")
    if (largest := float(np.abs(cloud).max())) > MAX_COORDINATE:
        raise ValueError(
            f"cloud {index}: a coordinate is {largest:.3g} m; points must be in metres in the "
            f"sensor frame, within {MAX_COORDINATE:g} m (MAX_COORDINATE)"
        )
    return cloud


def patch_surfaces(
    net: DetectorNet, sampled: torch.Tensor, config: PatchConfig
) -> tuple[Patches, torch.Tensor]:
    """Patches of clouds ``sampled`` (B, n, 3) and their reconstructed height grids (B, P, G, G)."""
    patches = extract_patches(sampled, config)
    return patches, patch_heights(net, patches, config)


def patch_heights(net: DetectorNet, patches: Patches, config: PatchConfig) -> torch.Tensor:
    """Height grids (B, P, G, G) the patch autoencoder reconstructs for ``patches``."""
    b, p, k, _ = patches.local.shape
    context = config.context(patches.local.reshape(b * p, k, 3))
    g = net.patch_ae.config.grid
    return net.patch_ae(context).reshape(b, p, g, g)


def point_outputs(
    net: DetectorNet, patches: Patches, heights: torch.Tensor, points: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals (B, N), metres below the surface, and damage logits (B, N) of ``points``.

    Every point (B, N, 3) is taken into the frame of the patch with the nearest centre; its
    residual is the reconstructed height there minus its own (positive below the surface).
    """
    b, p, k, _ = patches.local.shape
    g = heights.shape[-1]
    scale = net.point_head.config.height_scale
    member_surface = surface_height(
        heights.reshape(b * p, g, g), patches.local[..., :2].reshape(b * p, k, 2)
    ).reshape(b, p, k)
    member_features = point_features(patches.local, member_surface - patches.local[..., 2], scale)
    codes = net.point_head.patch_codes(member_features, patches.radius)
    assigned = nearest_patch(points, patches)
    local = to_patch_frame(points, patches, assigned)
    residual = grid_height_at(heights, assigned, local[..., :2]) - local[..., 2]
    logits = net.point_head(point_features(local, residual, scale), codes, assigned)
    return residual, logits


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


POINT_BLOCK = 8192
"""Returns per pass of the point networks in :meth:`Detector.score_batch`: 4 clouds of 2,048
go through 1.4x faster together than one at a time (2 cores)."""


def size_groups(lengths: Sequence[int], max_points: int) -> list[list[int]]:
    """Indices of clouds grouped by size, largest first, for padding to the group's largest.

    A group's smallest cloud has at least half the points of its largest, and the group holds
    at most ``max_points`` once padded (a cloud larger than that goes alone).
    """
    groups: list[list[int]] = []
    for i in sorted(range(len(lengths)), key=lambda j: -lengths[j]):
        group = groups[-1] if groups else []
        largest = lengths[group[0]] if group else 0
        if group and (len(group) + 1) * largest <= max_points and 2 * lengths[i] >= largest:
            group.append(i)
        else:
            groups.append([i])
    return groups


def _scored(arrays: list[np.ndarray], scored_points: Sequence[int] | None) -> list[np.ndarray]:
    """The returns of each cloud that get damage scores: its first ``scored_points[i]``."""
    if scored_points is None:
        return arrays
    if len(scored_points) != len(arrays):
        raise ValueError(f"scored_points: {len(scored_points)} counts for {len(arrays)} clouds")
    out = []
    for i, (a, n) in enumerate(zip(arrays, scored_points, strict=True)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= len(a):
            raise ValueError(
                f"scored_points[{i}] must be an int in 1..{len(a)} (the cloud's returns), got {n!r}"
            )
        out.append(a[:n])
    return out


def _pad_edge(points: np.ndarray, n: int) -> np.ndarray:
    """``points`` (M, 3) extended to (n, 3) with copies of the last one."""
    return np.pad(points, ((0, n - len(points)), (0, 0)), mode="edge")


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
        self.device = next(net.parameters()).device
        """Where the networks run (:meth:`to`); scores come back as numpy arrays either way."""
        self.config = net.config.scoring
        self.threshold = float(threshold)
        self.thresholds = dict(thresholds or {"default": self.threshold})
        self.metadata = dict(metadata or {})

    def with_scoring(self, **changes: Any) -> Detector:
        """This detector (the same networks and thresholds) with scoring settings changed,
        e.g. ``with_scoring(resamples=4)``; unknown or invalid settings raise ValueError."""
        try:
            scoring = replace(self.config, **changes)
        except TypeError as e:
            raise ValueError(f"ScoringConfig: {e}") from e
        other = Detector(self.net, self.threshold, self.thresholds, self.metadata)
        other.config, other.device = scoring, self.device
        return other

    def to(self, device: str | torch.device = "auto") -> Detector:
        """Move the networks to ``device`` (``auto``, ``cpu``, ``cuda``; see
        :func:`detector.device.resolve_device`); returns ``self``."""
        from detector.device import resolve_device

        self.device = resolve_device(device)
        self.net.to(self.device)
        return self

    def score(self, points: np.ndarray) -> DamageScore:
        """Score one cloud (N, 3), metres, in a sensor frame."""
        return self.score_batch([points])[0]

    @torch.inference_mode()
    def score_batch(
        self,
        clouds: Sequence[np.ndarray],
        classify: bool = True,
        damage: bool = True,
        scored_points: Sequence[int] | None = None,
    ) -> list[DamageScore]:
        """Score clouds of any sizes together: the resampled clouds go through the networks as
        one batch, then every return of each cloud is scored against its own patches.

        ``classify=False`` skips the classifier, the shape head and the thesis's Chamfer score
        (about a third of the time), for callers that need only the damage scores: ``label`` is
        then -1 and ``class_probs``, ``pointnet_probs`` and ``reconstruction_score`` are NaN.
        ``damage=False`` skips the damage networks, for callers that score damage otherwise
        (in chunks): ``score``, ``point_scores`` and ``point_depths`` are then NaN.
        ``scored_points``: per cloud, how many of its first returns get damage scores; the
        others are context that shapes the patches only, so ``point_scores`` and
        ``point_depths`` cover the scored returns, and the cloud's score and the resample
        gate read only theirs (None: every return).
        """
        if not (classify or damage):
            raise ValueError("score_batch: classify and damage are both False: nothing to score")
        if len(clouds) == 0:
            return []
        arrays = [_as_cloud(c, i) for i, c in enumerate(clouds)]
        offsets = [k / self.config.resamples for k in range(self.config.resamples if damage else 1)]
        resampled = np.stack(
            [canonical_resamples(a, self.config.n_points, offsets) for a in arrays]
        )
        sets = [
            torch.from_numpy(np.ascontiguousarray(resampled[:, k])).to(self.device)
            for k in range(len(offsets))
        ]
        probs = np.full((len(arrays), len(LABELS)), np.nan, dtype=np.float32)
        pointnet_probs, recon = probs, np.full(len(arrays), np.nan)
        if classify:
            normalized = classifier_input(sets[0], self.net.config.classifier.n_points)
            out = self.net.classifier(normalized)
            probs = pointnet_probs = torch.softmax(out.logits, dim=-1).cpu().numpy()
            if out.reconstruction is not None and self.config.reconstruction_score:
                recon = chamfer_distance(normalized, out.reconstruction).cpu().numpy()
            if self.net.shape_head is not None:
                probs = self._shape_probs(arrays, out.global_feature)
        if damage:
            damage_outputs = self._damage(_scored(arrays, scored_points), sets)
        else:
            damage_outputs = [
                (math.nan, np.full(len(a), np.nan, np.float32), np.full(len(a), np.nan, np.float32))
                for a in _scored(arrays, scored_points)
            ]
        return [
            DamageScore(
                label=int(probs[i].argmax()) if classify else -1,
                class_probs=probs[i],
                pointnet_probs=pointnet_probs[i],
                score=score,
                is_damaged=score > self.threshold,
                point_scores=point_scores,
                point_depths=point_depths,
                reconstruction_score=float(recon[i]),
            )
            for i, (score, point_scores, point_depths) in enumerate(damage_outputs)
        ]

    def _damage(
        self, arrays: list[np.ndarray], sets: list[torch.Tensor]
    ) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """(score, point scores, point depths) of every cloud from its resamples ``sets``
        (the resamples after the first only for the clouds that reach the resample gate)."""
        outputs = self._point_outputs(arrays, sets[:1])
        gate = self.config.resample_gate
        chosen: list[int] = []
        if len(sets) > 1:
            chosen = [i for i, (lo, _) in enumerate(outputs) if gate is None or lo.max() >= gate]
        if chosen:
            index = torch.tensor(chosen, device=self.device)
            more = self._point_outputs([arrays[i] for i in chosen], [s[index] for s in sets[1:]])
            for i, (logits, residuals) in zip(chosen, more, strict=True):
                first_logits, first_residuals = outputs[i]
                outputs[i] = (
                    np.concatenate([first_logits, logits]),
                    np.concatenate([first_residuals, residuals]),
                )
        return [
            (
                _cloud_score(logits, self.config.top_k),
                _sigmoid(logits.mean(axis=0)).astype(np.float32),
                residuals.mean(axis=0).clip(min=0.0).astype(np.float32),
            )
            for logits, residuals in outputs
        ]

    def _point_outputs(
        self, arrays: list[np.ndarray], sets: list[torch.Tensor]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """(logits, residuals), each (K, N), of every return of every cloud against the
        patches of each of its K resamples ``sets``."""
        surfaces = [patch_surfaces(self.net, s, self.config.patches) for s in sets]
        results: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(arrays)
        # every return of every cloud; clouds of a batch differ in size by 10-100x, so those
        # of similar size go through together, each padded with copies of its last return
        for group in size_groups([len(a) for a in arrays], POINT_BLOCK):
            longest = len(arrays[group[0]])
            padded = np.stack([_pad_edge(arrays[i], longest) for i in group])
            index = torch.tensor(group, device=self.device)
            points = torch.from_numpy(padded).to(self.device)
            outputs = [
                point_outputs(self.net, patches.rows(index), heights[index], points)
                for patches, heights in surfaces
            ]
            group_residuals = torch.stack([r for r, _ in outputs]).cpu().numpy()  # (K, G, N)
            group_logits = torch.stack([g for _, g in outputs]).cpu().numpy()
            for row, i in enumerate(group):
                n_points = len(arrays[i])
                results[i] = (
                    group_logits[:, row, :n_points],
                    group_residuals[:, row, :n_points],
                )
        return [r for r in results if r is not None]

    def _shape_probs(self, arrays: list[np.ndarray], global_feature: torch.Tensor) -> np.ndarray:
        """(B, 4) class probabilities of the shape head from the raw clouds' descriptors."""
        head = self.net.shape_head
        assert head is not None
        desc = torch.from_numpy(descriptors_batch(arrays, head.config.descriptors))
        logits = head(head.inputs(desc.to(self.device), global_feature))
        return torch.softmax(logits, dim=-1).cpu().numpy()


def _cloud_score(logits: np.ndarray, top_k: int) -> float:
    """A cloud's score from its point logits (K resamples, N): the sigmoid of the mean of the
    ``top_k`` highest, the highest over the resamples."""
    k = min(top_k, logits.shape[1])
    return float(_sigmoid(np.sort(logits, axis=1)[:, -k:].mean(axis=1)).max())


def _sigmoid(x: np.ndarray | float) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64)))

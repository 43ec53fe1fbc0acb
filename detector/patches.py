"""Local surface patches at metric scale, the unit the damage scorer reconstructs.

A crater a few millimetres deep on a component metres across vanishes once a whole segment is
normalised to unit size, so damage is scored on small patches that keep metres: ``n_patches``
centres by farthest-point sampling, the ``patch_points`` nearest neighbours of each, expressed
in the patch's own frame (origin at the neighbours' centroid, z along the smallest principal
axis, turned towards the sensor, which sits at the origin of a scan's sensor frame). In that
frame a patch of undamaged surface is a smooth height field ``z = h(x, y)`` and damage is
where points sink below it. ``x, y`` are divided by ``DISC_SCALE`` x the patch radius, so the
members fill a disc of radius 1/sqrt(2) that any in-plane rotation keeps inside the decoder's
unit square; ``z`` stays in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import torch

DISC_SCALE = math.sqrt(2.0)


@dataclass(frozen=True)
class PatchConfig:
    """How clouds are cut into patches (validated)."""

    n_patches: int = 48
    patch_points: int = 64
    hole_points: int = 0
    """The patch's nearest members kept from the encoder (context inpainting); 0 = none."""

    def __post_init__(self) -> None:
        if self.n_patches < 1:
            raise ValueError(f"PatchConfig.n_patches must be >= 1, got {self.n_patches}")
        if self.patch_points < 8:
            raise ValueError(f"PatchConfig.patch_points must be >= 8, got {self.patch_points}")
        if not 0 <= self.hole_points <= self.patch_points - 8:
            raise ValueError(
                f"PatchConfig.hole_points must be in 0..patch_points - 8, got {self.hole_points}"
            )

    def context(self, local: torch.Tensor) -> torch.Tensor:
        """The members the encoder sees: all but the ``hole_points`` nearest the patch seed.

        Members are ordered by distance from the seed, so the hole is the patch's middle: the
        encoder must infer the surface there from its surroundings, and damage in the middle
        cannot be reconstructed away.
        """
        return local[..., self.hole_points :, :]


@dataclass(frozen=True)
class Patches:
    """Patches of a batch of clouds (all tensors batched over clouds B and patches P)."""

    local: torch.Tensor  # (B, P, K, 3): x, y / (DISC_SCALE radius), z in metres, patch frame
    center: torch.Tensor  # (B, P, 3): patch origins in the cloud frame
    frame: torch.Tensor  # (B, P, 3, 3): rows = patch axes (u, v, n) in the cloud frame
    radius: torch.Tensor  # (B, P): largest in-plane distance of a member, metres
    members: torch.Tensor  # (B, P, K) long: indices of the member points in their cloud

    def rows(self, index: torch.Tensor | slice) -> Patches:
        """The patches of the clouds ``index`` selects (a bool mask, indices or a slice over
        B)."""
        return Patches(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


def farthest_point_sample(points: torch.Tensor, count: int, valid: torch.Tensor) -> torch.Tensor:
    """Indices (B, count) of farthest-point samples, starting from the first valid point.

    ``valid`` (B, N) masks padding; a cloud with fewer valid points than ``count`` repeats.
    The loop runs in numpy on the host (any device's points): its 48 steps are a few small
    operations each, 2-4x faster there than as torch operations.
    """
    xyz = points.detach().cpu().numpy()
    b = len(xyz)
    chosen = np.zeros((b, count), dtype=np.int64)
    distance = np.where(valid.cpu().numpy(), np.inf, -np.inf).astype(xyz.dtype)
    current = distance.argmax(axis=1)  # the first valid point
    rows = np.arange(b)
    x, y, z = np.ascontiguousarray(xyz.transpose(2, 0, 1))  # coordinate planes
    step, term = np.empty_like(x), np.empty_like(x)
    for i in range(count):  # padding stays at -inf: min(-inf, d) = -inf
        chosen[:, i] = current
        seed = xyz[rows, current]
        np.square(np.subtract(x, seed[:, 0:1], out=step), out=step)
        step += np.square(np.subtract(y, seed[:, 1:2], out=term), out=term)
        step += np.square(np.subtract(z, seed[:, 2:3], out=term), out=term)
        np.minimum(distance, step, out=distance)
        current = distance.argmax(axis=1)
    return torch.from_numpy(chosen).to(points.device)


def nearest_members(distance: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (..., k) of the ``k`` smallest of ``distance`` (..., N) along its last axis,
    nearest first, equal distances in index order (``torch.topk`` leaves their order open).

    ``np.argpartition`` on the host, then a sort of the ``k``: twice ``torch.topk``'s speed
    for 48 patches of 64 among 1,024 points.
    """
    values = distance.detach().cpu().numpy()
    picked = np.sort(np.argpartition(values, k - 1, axis=-1)[..., :k], axis=-1)
    order = np.argsort(np.take_along_axis(values, picked, axis=-1), axis=-1, kind="stable")
    return torch.from_numpy(np.take_along_axis(picked, order, axis=-1)).to(distance.device)


def extract_patches(
    points: torch.Tensor, config: PatchConfig, valid: torch.Tensor | None = None
) -> Patches:
    """Cut clouds (B, N, 3) in a sensor frame (metres) into patches (see the module docstring)."""
    b, n, _ = points.shape
    if valid is None:
        valid = torch.ones(b, n, dtype=torch.bool, device=points.device)
    k = min(config.patch_points, n)
    centers_idx = farthest_point_sample(points, config.n_patches, valid)
    rows = torch.arange(b, device=points.device)[:, None]
    seeds = points[rows, centers_idx]  # (B, P, 3)
    distance = exact_distances(seeds, points).masked_fill_(~valid[:, None, :], torch.inf)
    members = nearest_members(distance, k)  # (B, P, K)
    neighbours = points[rows[..., None], members]  # (B, P, K, 3)
    center = neighbours.mean(dim=2)
    offsets = neighbours - center[:, :, None]
    cov = offsets.transpose(-1, -2) @ offsets
    _, vectors = torch.linalg.eigh(cov.double())
    vectors = vectors.to(points.dtype)  # columns ascending: normal first
    normal, v_axis, u_axis = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    faces_away = (normal * -center).sum(-1, keepdim=True) < 0  # the sensor is at the origin
    normal = torch.where(faces_away, -normal, normal)
    v_axis = torch.linalg.cross(normal, u_axis)  # right-handed (u, v, n)
    frame = torch.stack([u_axis, v_axis, normal], dim=-2)  # rows
    local = offsets @ frame.transpose(-1, -2)
    radius = local[..., :2].norm(dim=-1).amax(dim=-1).clamp_min(1e-6)
    xy = local[..., :2] / (DISC_SCALE * radius[..., None, None])
    local = torch.cat([xy, local[..., 2:]], dim=-1)
    return Patches(local=local, center=center, frame=frame, radius=radius, members=members)


def to_patch_frame(
    points: torch.Tensor, patches: Patches, patch_index: torch.Tensor
) -> torch.Tensor:
    """Points (B, N, 3) in the frame of their assigned patch (B, N), xy scaled like members."""
    rows = torch.arange(points.shape[0], device=points.device)[:, None]
    center = patches.center[rows, patch_index]
    frame = patches.frame[rows, patch_index]
    local = ((points - center)[..., None, :] @ frame.transpose(-1, -2))[..., 0, :]
    radius = patches.radius[rows, patch_index]
    return torch.cat([local[..., :2] / (DISC_SCALE * radius[..., None]), local[..., 2:]], dim=-1)


def nearest_patch(points: torch.Tensor, patches: Patches) -> torch.Tensor:
    """Index (B, N) of the patch whose centre is nearest to each point (the first on ties)."""
    return exact_distances(points, patches.center).min(dim=-1).indices  # twice argmin's speed


def exact_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distances (B, N, M) between points (B, N, 3) and (B, M, 3), pair by pair.

    ``torch.cdist``'s default for large sets expands ``|a|^2 - 2 a.b + |b|^2`` into a matrix
    product: for a scan 3-10 m from the sensor that loses up to 0.01 m^2 to cancellation, more
    than a patch's size, and its rounding varies from run to run with the matrix library's
    memory alignment, so patches and scores were not reproducible.
    """
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")

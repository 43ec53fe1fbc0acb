"""Metric shape descriptors of a segment: what separates cone, cube, cylinder and pyramid at
their station sizes, computed from the raw points (sensor frame, metres, un-normalised).

The thesis's PointNet sees a cloud normalised to unit size, so a 3 m cylinder seen close up
looks like a flat panel. These descriptors keep the metres:

* **extents**: square roots of the covariance eigenvalues, and the 2-98 % ranges along the
  principal axes (metres);
* **global curvature**: a quadric ``z = a x^2 + b xy + c y^2 + d x + e y + f`` fitted in the
  principal frame (z along the smallest axis, turned to the sensor), its two principal
  curvatures (1/m, signed: positive bends towards the sensor) and the RMS residuals of the
  plane and of the quadric (metres);
* **local surface**: per point, the PCA of its ``k`` nearest neighbours: the surface variation
  ``l0 / (l0 + l1 + l2)`` (0 on a plane) in quantiles, the share of points on planar patches,
  and the metric curvature ``|n_i - n_j| / |p_i - p_j|`` (1/m) between neighbouring normals in
  quantiles;
* **normals**: the eigenvalues of the normals' orientation tensor ``mean(n n^T)`` (one face:
  ``(1, 0, 0)``; a cylinder's normals span a plane: ``(a, b, 0)``), and the shares of the
  three largest groups of parallel normals with the angles between their directions (a
  cube's faces meet at 90 degrees, a pyramid's do not).

The point order does not matter: a cloud of more than ``max_points`` is subsampled by
sorting it lexicographically and taking evenly spaced points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from detector.constants import MIN_POINTS
from detector.ordering import canonical_order
from detector.validation import check_finite_fields, check_int, check_real

QUANTILES = (0.1, 0.5, 0.9)
"""Quantiles of the per-point statistics."""

NAMES: tuple[str, ...] = (
    "log_points",
    *(f"sigma_{i}" for i in range(3)),
    *(f"extent_{i}" for i in range(3)),
    "curvature_max",
    "curvature_min",
    "plane_rms",
    "quadric_rms",
    *(f"variation_q{int(q * 100)}" for q in QUANTILES),
    "planar_share",
    *(f"local_curvature_q{int(q * 100)}" for q in QUANTILES),
    *(f"normal_tensor_{i}" for i in range(3)),
    *(f"face_share_{i}" for i in range(3)),
    "face_angle_01",
    "face_angle_02",
    "face_angle_12",
    "log_range",
    "log_spacing",
    *(f"patch_curvature_{m}_q{int(q * 100)}" for m in ("max", "min") for q in QUANTILES),
    "patch_rms_q50",
    "patch_flat_share",
    "patch_cylindrical_share",
    "outline_fill",
    "face_fill",
    "face_long",
    "face_short",
    *(f"taper_{i}" for i in range(4)),
)
"""Names of the descriptor vector's entries, in order."""

N_DESCRIPTORS = len(NAMES)


@dataclass(frozen=True)
class DescriptorConfig:
    """How descriptors are computed (validated)."""

    max_points: int = 512
    """Clouds with more points are subsampled to this many."""
    neighbours: int = 16
    """Neighbours of a point's local PCA (fewer on smaller clouds)."""
    planar_variation: float = 0.01
    """A point lies on a planar patch when its surface variation is below this."""
    face_angle_deg: float = 10.0
    """Normals within this angle of a group's direction belong to the group."""
    patches: int = 16
    """Patches (farthest-point seeds) whose quadrics give the local curvatures."""
    patch_points: int = 48
    """Points per patch (fewer on smaller clouds)."""
    flat_curvature: float = 0.25
    """A principal curvature below this (1/m) counts as flat (a 4 m radius)."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        check_int("DescriptorConfig", "max_points", self.max_points, MIN_POINTS)
        check_int("DescriptorConfig", "neighbours", self.neighbours, 4)
        check_int("DescriptorConfig", "patches", self.patches, 1)
        check_int("DescriptorConfig", "patch_points", self.patch_points, 8)
        check_real("DescriptorConfig", "flat_curvature", self.flat_curvature, positive=True)
        if not 0 < self.planar_variation < 1 / 3:
            raise ValueError(
                "DescriptorConfig.planar_variation must be in (0, 1/3), "
                f"got {self.planar_variation!r}"
            )
        if not 0 < self.face_angle_deg < 90:
            raise ValueError(
                f"DescriptorConfig.face_angle_deg must be in (0, 90), got {self.face_angle_deg!r}"
            )


def subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` distinct points of a cloud, independent of the point order."""
    if len(points) <= max_points:
        return points
    order = canonical_order(points)
    pick = np.linspace(0, len(points) - 1, max_points).round().astype(int)
    return points[order[pick]]


def descriptors(points: np.ndarray, config: DescriptorConfig | None = None) -> np.ndarray:
    """The :data:`NAMES` descriptors (float32, length :data:`N_DESCRIPTORS`) of one cloud.

    Parameters
    ----------
    points : np.ndarray
        ``(N, 3)`` finite points in metres in the sensor frame (the sensor at the origin),
        ``N >= MIN_POINTS``.
    config : DescriptorConfig, optional
        Defaults to ``DescriptorConfig()``.

    Raises
    ------
    ValueError
        Naming ``points`` when it has the wrong shape or dtype, too few points, or NaN/inf.
    """
    config = config or DescriptorConfig()
    p = subsample(_checked(points), config.max_points).astype(np.float64)
    centre = p.mean(axis=0)
    values, axes = np.linalg.eigh(np.cov((p - centre).T))  # ascending
    axes = axes[:, ::-1]
    if axes[:, 2] @ -centre < 0:  # z of the principal frame towards the sensor
        axes[:, 2] *= -1
    local = (p - centre) @ axes
    sigma = np.sqrt(np.clip(values[::-1], 0, None))
    lo, hi = np.percentile(local, [2, 98], axis=0)
    curvatures, plane_rms, quadric_rms = _quadric(local)

    tree = cKDTree(p)
    dist, idx = _query(tree, p, min(config.neighbours, len(p) - 1) + 1)
    normals, variation = _local_pca(p, idx)
    normals *= np.where(np.einsum("ij,ij->i", normals, -p) < 0, -1.0, 1.0)[:, None]
    local_curvature = _local_curvature(normals, dist, idx)
    tensor = np.linalg.eigvalsh(normals.T @ normals / len(normals))[::-1]
    shares, angles, face = _faces(normals, np.cos(np.radians(config.face_angle_deg)))
    patch_k, patch_rms = _patch_quadrics(p, tree, config)
    flat = patch_k < config.flat_curvature
    out = np.concatenate(
        [
            [np.log(len(points))],
            sigma,
            hi - lo,
            curvatures,
            [plane_rms, quadric_rms],
            np.quantile(variation, QUANTILES),
            [(variation < config.planar_variation).mean()],
            np.quantile(local_curvature, QUANTILES),
            tensor,
            shares,
            angles,
            [np.log(np.linalg.norm(centre)), np.log(max(float(np.median(dist[:, 1])), 1e-6))],
            np.quantile(patch_k, QUANTILES, axis=0).T.ravel(),
            [np.median(patch_rms), flat.all(axis=1).mean(), (flat[:, 1] & ~flat[:, 0]).mean()],
            [_outline(local[:, :2])[0]],
            _outline(_plane_coordinates(p[face])),
            _taper(local),
        ]
    )
    return out.astype(np.float32)


def descriptors_batch(
    clouds: Sequence[np.ndarray], config: DescriptorConfig | None = None
) -> np.ndarray:
    """``(B, N_DESCRIPTORS)`` float32 descriptors of clouds (see :func:`descriptors`)."""
    rows = []
    for i, cloud in enumerate(clouds):
        try:
            rows.append(descriptors(cloud, config))
        except ValueError as e:
            raise ValueError(f"cloud {i}: {e}") from e
    return np.stack(rows) if rows else np.zeros((0, N_DESCRIPTORS), np.float32)


def _checked(points: np.ndarray) -> np.ndarray:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"points must be floats, got dtype {array.dtype}")
    if len(array) < MIN_POINTS:
        raise ValueError(f"points: needs at least {MIN_POINTS} points, got {len(array)}")
    if not np.isfinite(array).all():
        raise ValueError("points contain NaN or infinity")
    return array


def _quadric(local: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Principal curvatures (max, min; 1/m) of a quadric fitted to principal-frame points,
    and the RMS residuals (m) of the best plane and of the quadric."""
    x, y, z = local.T
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(design, z, rcond=None)
    hessian = np.array([[2 * coef[0], coef[1]], [coef[1], 2 * coef[2]]])
    curvatures = np.linalg.eigvalsh(hessian)[::-1]
    quadric_rms = float(np.sqrt(np.mean((design @ coef - z) ** 2)))
    return curvatures, float(np.sqrt(np.mean(z * z))), quadric_rms


def _patch_quadrics(
    p: np.ndarray, tree: cKDTree, config: DescriptorConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute principal curvatures (P, 2; larger first, 1/m) and RMS residuals (P,) of
    quadrics fitted to patches around farthest-point seeds."""
    seeds = [0]
    gap = np.linalg.norm(p - p[0], axis=1)
    for _ in range(min(config.patches, len(p)) - 1):
        seeds.append(int(gap.argmax()))
        gap = np.minimum(gap, np.linalg.norm(p - p[seeds[-1]], axis=1))
    _, idx = _query(tree, p[seeds], min(config.patch_points, len(p)))
    curvatures, rms = [], []
    for rows in idx:
        hood = p[rows] - p[rows].mean(axis=0)
        _, axes = np.linalg.eigh(hood.T @ hood)
        k, _, residual = _quadric(hood @ axes[:, ::-1])
        curvatures.append(np.sort(np.abs(k))[::-1])
        rms.append(residual)
    return np.array(curvatures), np.array(rms)


def _query(tree: cKDTree, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices (n, k) of the ``k`` nearest tree points to each of ``points``."""
    dist, idx = tree.query(points, k=k)
    return np.asarray(dist).reshape(len(points), k), np.asarray(idx).reshape(len(points), k)


def _local_pca(p: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (N, 3) and surface variation (N,) of each point's neighbourhood ``idx``
    (N, k + 1), the point itself included."""
    hood = p[idx] - p[idx].mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", hood, hood) / idx.shape[1])
    values = np.clip(values, 0, None)
    variation = values[:, 0] / np.maximum(values.sum(axis=1), 1e-30)
    return vectors[:, :, 0], variation


def _local_curvature(normals: np.ndarray, dist: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per point, the mean over its neighbours of ``|n_i - n_j| / |p_i - p_j|`` (1/m);
    ``dist`` and ``idx`` (N, k + 1) from a k-d tree query, the point itself first."""
    dist, idx = dist[:, 1:], idx[:, 1:]
    turn = np.linalg.norm(normals[idx] - normals[:, None], axis=-1)
    return (turn / np.maximum(dist, 1e-9)).mean(axis=1)


def _taper(local: np.ndarray, bins: int = 4) -> np.ndarray:
    """Widths (2-98 % range along the second principal axis) of ``bins`` equal-count slices
    along the first, over the largest, the wider end first: flat for a rectangle or a
    cylinder's side, falling for a triangle or a cone."""
    slices = np.array_split(local[np.argsort(local[:, 0], kind="stable"), 1], bins)
    widths = np.array([np.ptp(np.percentile(s, [2, 98])) if len(s) else 0.0 for s in slices])
    widths = widths / max(float(widths.max()), 1e-9)
    half = bins // 2
    return widths if widths[:half].sum() >= widths[-half:].sum() else widths[::-1]


def _plane_coordinates(points: np.ndarray) -> np.ndarray:
    """(n, 2) coordinates of points in their best-fitting plane (the two principal axes)."""
    centred = points - points.mean(axis=0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    return centred @ axes[:, 1:]


def _outline(xy: np.ndarray) -> np.ndarray:
    """Fill ratio (convex hull area over its smallest enclosing rectangle's: 1 for a rectangle,
    pi/4 for a disc, 1/2 for a triangle) and that rectangle's long and short sides (m) of
    planar points (n, 2); ``(0, 0, 0)`` for fewer than three points or a degenerate hull."""
    if len(xy) < 3:
        return np.zeros(3)
    try:
        hull = xy[ConvexHull(xy).vertices]
    except QhullError:
        return np.zeros(3)
    edges = np.roll(hull, -1, axis=0) - hull
    angle = np.arctan2(edges[:, 1], edges[:, 0])
    rotation = np.stack([np.cos(angle), np.sin(angle), -np.sin(angle), np.cos(angle)], 1)
    turned = np.einsum("rij,hj->rhi", rotation.reshape(-1, 2, 2), hull)  # per edge direction
    sides = turned.max(axis=1) - turned.min(axis=1)
    best = int(np.argmin(sides.prod(axis=1)))
    x, y = hull.T
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    rect = float(sides[best].prod())
    return np.array([area / rect if rect > 0 else 0.0, sides[best].max(), sides[best].min()])


def _faces(normals: np.ndarray, cos_tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shares of the three largest groups of parallel normals, the angles (rad) between the
    groups' mean directions (pi/2 where a group is empty), and the largest group's mask.

    Greedy: the normal with the most others within the tolerance seeds a group, whose
    members are removed before the next one; candidates are evenly spaced normals.
    """
    n = len(normals)
    candidates = normals[np.linspace(0, n - 1, min(n, 64)).round().astype(int)]
    free = np.ones(n, dtype=bool)
    shares, directions = np.zeros(3), np.zeros((3, 3))
    largest = np.zeros(n, dtype=bool)
    for g in range(3):
        inside = (candidates @ normals.T > cos_tol) & free
        counts = inside.sum(axis=1)
        best = int(counts.argmax())
        if counts[best] == 0:
            break
        members = inside[best]
        mean = normals[members].mean(axis=0)
        directions[g] = mean / max(np.linalg.norm(mean), 1e-12)
        shares[g] = members.sum() / n
        free &= ~members
        largest = largest if g else members
    angles = np.full(3, np.pi / 2)
    for a, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        if shares[i] > 0 and shares[j] > 0:
            angles[a] = float(np.arccos(np.clip(directions[i] @ directions[j], -1, 1)))
    return shares, angles, largest

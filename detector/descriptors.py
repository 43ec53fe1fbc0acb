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
* **field-of-view cuts**: how much of each of the cloud's four angular sides is the edge of
  the sensor's raster rather than of the surface (:func:`field_of_view_cuts`): a face that
  fills the view has no outline of its own to tell a square from a disc (they read the
  LiDAR's sensor frame, +z the boresight; a cloud in another frame gets other sides);
* **normals**: the eigenvalues of the normals' orientation tensor ``mean(n n^T)`` (one face:
  ``(1, 0, 0)``; a cylinder's normals span a plane: ``(a, b, 0)``), and the shares of the
  three largest groups of parallel normals with the angles between their directions (a
  cube's faces meet at 90 degrees, a pyramid's do not).

The point order does not matter: a cloud of more than ``max_points`` is subsampled by
sorting it lexicographically and taking evenly spaced points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from detector.constants import MIN_POINTS
from detector.ordering import canonical_order
from detector.validation import check_finite_fields, check_int, check_real

QUANTILES = (0.1, 0.5, 0.9)
"""Quantiles of the per-point statistics."""

FOV_CUT_TOLERANCE = 0.75
"""Returns within this many mean angular spacings of a side's extreme angle lie on it
(:func:`field_of_view_cuts`)."""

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
    *(f"fov_cut_{i}" for i in range(4)),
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
    cloud = _checked(points)
    p, cuts = _prepared(cloud, config)
    return _descriptors_of_equal_size(p[None], np.array([len(cloud)]), cuts[None], config)[0]


_GROUP = 64
"""Clouds computed together at most (bounds the (B, N, k, 3) neighbourhood arrays)."""


def descriptors_batch(
    clouds: Sequence[np.ndarray], config: DescriptorConfig | None = None
) -> np.ndarray:
    """``(B, N_DESCRIPTORS)`` float32 descriptors of clouds (see :func:`descriptors`).

    Clouds of the same size after subsampling (all those above ``max_points``) are computed
    together, a row each: the same values as one at a time, with 1.7x less CPU time.
    """
    config = config or DescriptorConfig()
    checked = []
    for i, cloud in enumerate(clouds):
        try:
            checked.append(_checked(cloud))
        except ValueError as e:
            raise ValueError(f"cloud {i}: {e}") from e
    prepared = [_prepared(cloud, config) for cloud in checked]
    subsampled = [p for p, _ in prepared]
    cuts = np.stack([c for _, c in prepared])
    out = np.zeros((len(clouds), N_DESCRIPTORS), np.float32)
    sizes = np.array([len(p) for p in subsampled])
    lengths = np.array([len(c) for c in checked])
    for size in np.unique(sizes):
        rows = np.flatnonzero(sizes == size)
        for start in range(0, len(rows), _GROUP):
            block = rows[start : start + _GROUP]
            stacked = np.stack([subsampled[i] for i in block])
            out[block] = _descriptors_of_equal_size(stacked, lengths[block], cuts[block], config)
    return out


def _descriptors_of_equal_size(
    p: np.ndarray, lengths: np.ndarray, cuts: np.ndarray, config: DescriptorConfig
) -> np.ndarray:
    """(B, N_DESCRIPTORS) float32 of subsampled clouds ``p`` (B, N, 3; float64) that had
    ``lengths`` points and :func:`field_of_view_cuts` ``cuts`` (B, 4) before subsampling."""
    b, n, _ = p.shape
    centre = p.mean(axis=1)
    centred = p - centre[:, None]
    values, axes = np.linalg.eigh((centred.transpose(0, 2, 1) @ centred) / (n - 1))
    axes = axes[:, :, ::-1].copy()  # descending
    towards = np.einsum("bi,bi->b", axes[:, :, 2], -centre) < 0  # z towards the sensor
    axes[towards, :, 2] *= -1
    local = centred @ axes
    sigma = np.sqrt(np.clip(values[:, ::-1], 0, None))
    lo, hi = np.percentile(local, [2, 98], axis=1)
    curvatures, plane_rms, quadric_rms = _quadric(local)

    trees = [cKDTree(cloud) for cloud in p]
    k = min(config.neighbours, n - 1) + 1
    dist, idx = _query(trees, p, k)
    normals, variation = _local_pca(p, idx)
    normals *= np.where(np.einsum("bni,bni->bn", normals, -p) < 0, -1.0, 1.0)[..., None]
    local_curvature = _local_curvature(normals, dist, idx)
    tensor = np.linalg.eigvalsh((normals.transpose(0, 2, 1) @ normals) / n)[:, ::-1]
    shares, angles, face = _faces(normals, np.cos(np.radians(config.face_angle_deg)))
    patch_k, patch_rms = _patch_quadrics(p, trees, config)
    flat = patch_k < config.flat_curvature
    outlines = [_outline(_plane_coordinates(c[m])) for c, m in zip(p, face, strict=True)]
    out = np.concatenate(
        [
            np.log(lengths)[:, None],
            sigma,
            hi - lo,
            curvatures,
            plane_rms[:, None],
            quadric_rms[:, None],
            np.quantile(variation, QUANTILES, axis=1).T,
            (variation < config.planar_variation).mean(axis=1, keepdims=True),
            np.quantile(local_curvature, QUANTILES, axis=1).T,
            tensor,
            shares,
            angles,
            np.log(np.linalg.norm(centre, axis=1))[:, None],
            np.log(np.maximum(np.median(dist[:, :, 1], axis=1), 1e-6))[:, None],
            np.quantile(patch_k, QUANTILES, axis=1).transpose(1, 2, 0).reshape(b, -1),
            np.median(patch_rms, axis=1)[:, None],
            flat.all(axis=2).mean(axis=1, keepdims=True),
            (flat[:, :, 1] & ~flat[:, :, 0]).mean(axis=1, keepdims=True),
            np.stack([_outline(xy)[:1] for xy in local[:, :, :2]]),
            np.stack(outlines),
            _taper(local),
            cuts,
        ],
        axis=1,
    )
    return out.astype(np.float32)


def _prepared(cloud: np.ndarray, config: DescriptorConfig) -> tuple[np.ndarray, np.ndarray]:
    """A checked cloud subsampled to at most ``config.max_points`` (float64), and its
    :func:`field_of_view_cuts` (on every return)."""
    return subsample(cloud, config.max_points).astype(np.float64), field_of_view_cuts(cloud)


def field_of_view_cuts(points: np.ndarray) -> np.ndarray:
    """(4,) how much of each angular side of a cloud is cut by the field of view, largest first.

    ``points`` (N, 3) are in the sensor frame, +z the boresight (the LiDAR's frame and the
    detector's): a return's azimuth is ``atan2(x, z)`` and its elevation
    ``atan2(y, hypot(x, z))``, and the raster's edges are lines of constant azimuth or
    elevation. Where the field of view cuts a surface, a whole raster column or row of returns
    sits at the cloud's extreme angle on that side; where the surface ends by itself, a point
    or a corner does. For each side (lowest and highest azimuth, lowest and highest elevation)
    this is the span, across the side, of the returns within :data:`FOV_CUT_TOLERANCE` mean
    angular spacings of its extreme, over the cloud's whole span that way: 1 when the side is
    the raster's edge from end to end; a disc within the view gives about 0.18 on every side
    (its outline's chord within the tolerance), an edge slanted across the raster less.
    """
    p = np.asarray(points, dtype=np.float64)
    angles = np.column_stack(
        [np.arctan2(p[:, 0], p[:, 2]), np.arctan2(p[:, 1], np.hypot(p[:, 0], p[:, 2]))]
    )
    span = np.ptp(angles, axis=0)
    spacing = math.sqrt(max(float(span.prod()), 1e-18) / len(p))  # as if filling its box
    cuts = np.zeros(4)
    for side, (along, across, sign) in enumerate(((0, 1, 1), (0, 1, -1), (1, 0, 1), (1, 0, -1))):
        angle = sign * angles[:, along]
        edge = angles[angle >= angle.max() - FOV_CUT_TOLERANCE * spacing, across]
        cuts[side] = np.ptp(edge) / span[across] if span[across] > 0 else 0.0
    return -np.sort(-cuts)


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


def _quadric(local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Principal curvatures (B, 2; max, min; 1/m) of quadrics fitted to principal-frame
    points (B, N, 3), and the RMS residuals (B,; m) of the best planes and of the quadrics.

    Least squares through the pseudo-inverse with ``lstsq``'s cut-off, so rank-deficient
    fits (a line of points) get its minimum-norm solution."""
    x, y, z = np.moveaxis(local, -1, 0)
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=-1)
    cutoff = np.finfo(np.float64).eps * max(design.shape[-2:])
    coef = (np.linalg.pinv(design, rcond=cutoff) @ z[..., None])[..., 0]
    hessian = np.stack([2 * coef[:, 0], coef[:, 1], coef[:, 1], 2 * coef[:, 2]], axis=-1).reshape(
        -1, 2, 2
    )
    curvatures = np.linalg.eigvalsh(hessian)[:, ::-1]
    fitted = np.einsum("bnj,bj->bn", design, coef)
    quadric_rms = np.sqrt(np.mean((fitted - z) ** 2, axis=1))
    return curvatures, np.sqrt(np.mean(z * z, axis=1)), quadric_rms


def _patch_quadrics(
    p: np.ndarray, trees: Sequence[cKDTree], config: DescriptorConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute principal curvatures (B, P, 2; larger first, 1/m) and RMS residuals (B, P) of
    quadrics fitted to patches around farthest-point seeds of clouds ``p`` (B, N, 3)."""
    b, n, _ = p.shape
    rows = np.arange(b)
    seeds = [np.zeros(b, dtype=int)]
    gap = np.linalg.norm(p - p[:, :1], axis=2)
    for _ in range(min(config.patches, n) - 1):
        seeds.append(gap.argmax(axis=1))
        gap = np.minimum(gap, np.linalg.norm(p - p[rows, seeds[-1]][:, None], axis=2))
    centres = p[rows[:, None], np.stack(seeds, axis=1)]  # (B, P, 3)
    k = min(config.patch_points, n)
    _, idx = _query(trees, centres, k)  # (B, P, k)
    hood = p[rows[:, None, None], idx]
    hood = hood - hood.mean(axis=2, keepdims=True)
    _, axes = np.linalg.eigh(hood.swapaxes(-1, -2) @ hood)
    n_patches = idx.shape[1]
    framed = (hood @ axes[..., ::-1]).reshape(b * n_patches, k, 3)
    curvatures, _, rms = _quadric(framed)
    curvatures = -np.sort(-np.abs(curvatures), axis=1)
    return curvatures.reshape(b, n_patches, 2), rms.reshape(b, n_patches)


def _query(trees: Sequence[cKDTree], points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices (B, n, k) of the ``k`` nearest points of each cloud's tree to
    that cloud's query ``points`` (B, n, 3)."""
    dist, idx = np.empty(points.shape[:2] + (k,)), np.empty(points.shape[:2] + (k,), int)
    for j, (tree, queries) in enumerate(zip(trees, points, strict=True)):
        d, i = tree.query(queries, k=k)
        dist[j], idx[j] = np.reshape(d, (-1, k)), np.reshape(i, (-1, k))
    return dist, idx


def _local_pca(p: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (B, N, 3) and surface variation (B, N) of each point's neighbourhood
    ``idx`` (B, N, k + 1), the point itself included."""
    hood = p[np.arange(len(p))[:, None, None], idx]
    hood = hood - hood.mean(axis=2, keepdims=True)
    covariance = (hood.swapaxes(-1, -2) @ hood) / idx.shape[2]
    values, vectors = np.linalg.eigh(covariance)
    values = np.clip(values, 0, None)
    variation = values[..., 0] / np.maximum(values.sum(axis=-1), 1e-30)
    return vectors[..., 0], variation


def _local_curvature(normals: np.ndarray, dist: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per point (B, N), the mean over its neighbours of ``|n_i - n_j| / |p_i - p_j|`` (1/m);
    ``dist`` and ``idx`` (B, N, k + 1) from k-d tree queries, the point itself first."""
    dist, idx = dist[:, :, 1:], idx[:, :, 1:]
    neighbours = normals[np.arange(len(normals))[:, None, None], idx]
    turn = np.linalg.norm(neighbours - normals[:, :, None], axis=-1)
    return (turn / np.maximum(dist, 1e-9)).mean(axis=2)


def _taper(local: np.ndarray, bins: int = 4) -> np.ndarray:
    """Widths (2-98 % range along the second principal axis) of ``bins`` equal-count slices
    along the first, over the largest, the wider end first: flat for a rectangle or a
    cylinder's side, falling for a triangle or a cone. ``local`` (B, N, 3); returns (B, bins)."""
    order = np.argsort(local[:, :, 0], axis=1, kind="stable")
    across = np.take_along_axis(local[:, :, 1], order, axis=1)
    widths = np.zeros((len(local), bins))
    for j, part in enumerate(np.array_split(np.arange(local.shape[1]), bins)):
        if len(part):
            widths[:, j] = np.ptp(np.percentile(across[:, part], [2, 98], axis=1), axis=0)
    widths = widths / np.maximum(widths.max(axis=1, keepdims=True), 1e-9)
    half = bins // 2
    wider_first = widths[:, :half].sum(axis=1) >= widths[:, -half:].sum(axis=1)
    return np.where(wider_first[:, None], widths, widths[:, ::-1])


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
    """Shares (B, 3) of the three largest groups of parallel normals of each cloud (normals
    B, N, 3), the angles (B, 3; rad) between the groups' mean directions (pi/2 where a group is
    empty), and the largest group's mask (B, N).

    Greedy: the normal with the most others within the tolerance seeds a group, whose
    members are removed before the next one; candidates are evenly spaced normals.
    """
    b, n, _ = normals.shape
    rows = np.arange(b)
    candidates = normals[:, np.linspace(0, n - 1, min(n, 64)).round().astype(int)]
    similar = candidates @ normals.transpose(0, 2, 1) > cos_tol  # (B, candidates, N)
    free = np.ones((b, n), dtype=bool)
    shares, directions = np.zeros((b, 3)), np.zeros((b, 3, 3))
    largest = free
    for g in range(3):
        inside = similar & free[:, None, :]
        members = inside[rows, inside.sum(axis=2).argmax(axis=1)]  # empty once none is free
        count = members.sum(axis=1)
        mean = np.einsum("bn,bni->bi", members, normals) / np.maximum(count, 1)[:, None]
        directions[:, g] = mean / np.maximum(np.linalg.norm(mean, axis=1), 1e-12)[:, None]
        shares[:, g] = count / n
        free &= ~members
        largest = members if g == 0 else largest
    angles = np.full((b, 3), np.pi / 2)
    for a, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        both = (shares[:, i] > 0) & (shares[:, j] > 0)
        cos = np.clip(np.einsum("bi,bi->b", directions[:, i], directions[:, j]), -1, 1)
        angles[both, a] = np.arccos(cos[both])
    return shares, angles, largest

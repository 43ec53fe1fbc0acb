"""The thesis's Simple Objects point clouds (thesis Ch. 3): full, targeted, random and damaged.

Four primitives at the thesis's Blender scale (cube 2 m, cylinder and cone of radius 1 m and
height 2 m, pyramid of 2 m base and height), each sampled densely (``DENSE_POINTS`` = 50,000,
as the thesis) and then cut into one of these styles:

=============  ==========================================================================
style          what it is
=============  ==========================================================================
``full``       the whole surface (thesis 3.1.1)
``targeted``   a view of one feature (thesis Table 3-1: cube face/edge/vertex, cone top/side,
               cylinder face/side/edge, pyramid top/edge/face) at two zoom levels, visible
               points by Katz hidden-point removal from a camera at ``(0, 0, D)``, ``D`` the
               cloud's bounding-box diagonal, with radius ``D`` (far) or ``D/2`` (near) (3.1.3)
``random``     a random slice: the cloud's bounding box rotated by roll/pitch/yaw uniform in
               0-180 deg about its centre and shifted by 0.1-0.9 of each extent in a random
               direction; the points inside are kept (3.1.4)
``damaged``    ``random`` slices of whole-object damaged meshes (3.2, the node group's outward
               offset, :func:`thesis_raised_vertices`); a slice counts as damaged when at
               least ``DAMAGED_MIN_POINTS`` of its points lie in the pits, which replaces the
               thesis's visual check
=============  ==========================================================================

Every cloud is resampled to ``n_points`` (without replacement when it has enough points). Cloud
``i`` of a dataset comes from its own generator ``np.random.default_rng([seed, i])``, so an
interrupted generation resumes with exactly the records an uninterrupted one writes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from detector.dataset import LABELS, CloudRecord, Dataset, DatasetWriter, resume_range
from detector.validation import check_finite_fields
from inspect_env.damage import Crater, DamageConfig, DamagedMesh, damage_whole_object
from inspect_env.progress import progress
from inspect_env.shapes import primitive_mesh, sample_surface

SIMPLE_SIZES: dict[str, tuple[float, ...]] = {
    "cone": (1.0, 2.0),
    "cube": (2.0, 2.0, 2.0),
    "cylinder": (1.0, 2.0),
    "pyramid": (2.0, 2.0),
}
"""Sizes of the four simple objects (the thesis's Blender defaults), metres."""

TARGETED_VIEWS: dict[str, tuple[tuple[str, tuple[float, float, float]], ...]] = {
    "cube": (("face", (0, 0, 0)), ("edge", (15, 0, 0)), ("vertex", (15, 15, 0))),
    "cone": (("top", (0, 0, 0)), ("side", (30, 0, 0))),
    "cylinder": (("face", (0, 0, 0)), ("side", (30, 0, 0)), ("edge", (0, 15, 0))),
    "pyramid": (("top", (0, 0, 0)), ("edge", (15, 90, 0)), ("face", (300, 0, 0))),
}
"""Thesis Table 3-1: feature views as rotations about x, y, z (degrees) of the object."""

STYLES: tuple[str, ...] = ("full", "targeted", "random", "damaged")
DENSE_POINTS = 50_000
DAMAGED_MIN_POINTS = 20
"""Damage points a ``damaged``-style slice needs to be labelled damaged."""

MAX_SLICE_TRIES = 50
"""Random slices drawn until one has enough points (and, for ``damaged``, shows damage)."""

MIN_SLICE_FRACTION = 0.25
"""A random slice needs at least this fraction of ``n_points`` dense points."""

DAMAGE_POINT_FRACTION = 0.1
"""A point is on damage where its inward displacement exceeds this fraction of the deepest."""

THESIS_DAMAGE_DEPTH_FRACTION = 0.3
"""Whole-object damage depth scale for the ``damaged`` style, fraction of the diagonal.

The thesis's node group offsets vertices by ``value x normal`` with ``value`` 0.1-0.95 Blender
units on objects 2 m across, i.e. craters up to about 0.3 of the bounding-box diagonal
(2.8-3.5 m). With the station's scale instead (``damage.WHOLE_OBJECT_MAX_DEPTH_FRACTION``,
0.02) no normalised-cloud detector of Ch. 5-6 separates damaged from normal slices (AUROC 0.5
in the first reproduction run)."""
"""A point is on damage where its inward displacement exceeds this fraction of the deepest."""


@dataclass(frozen=True)
class SimpleObjectsConfig:
    """A Simple Objects dataset: ``per_object`` clouds of each shape in one style."""

    style: str = "random"
    per_object: int = 250
    n_points: int = 2048
    seed: int = 0
    damage_depth_fraction: float = THESIS_DAMAGE_DEPTH_FRACTION
    """``damaged`` style only: crater depth scale, fraction of the object's diagonal."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        if self.style not in STYLES:
            raise ValueError(f"SimpleObjectsConfig.style: {self.style!r}; allowed: {STYLES}")
        if self.per_object < 1:
            raise ValueError(f"SimpleObjectsConfig.per_object must be >= 1, got {self.per_object}")
        if self.n_points < 16:
            raise ValueError(f"SimpleObjectsConfig.n_points must be >= 16, got {self.n_points}")
        if not 0 < self.damage_depth_fraction <= 1:
            raise ValueError(
                "SimpleObjectsConfig.damage_depth_fraction must be in (0, 1], "
                f"got {self.damage_depth_fraction}"
            )


def thesis_raised_vertices(damaged: DamagedMesh, crater: Crater) -> np.ndarray:
    """Vertices of the thesis's node group read literally (thesis 3.2, Fig. 3-11 - 3-13).

    Its Set Position offset is ``ramp(F1) x normal`` with a ramp from 0 at the Voronoi feature
    points up to the value slider: outward, zero at the feature points and the full depth
    between them, so the surface is raised with pits back down to the nominal one.
    :func:`inspect_env.damage.damage_whole_object` digs the same pits inward from the nominal
    surface instead (``depth_scale x ramp`` inward); this is its pattern shifted outward by
    ``depth_scale``.
    """
    if damaged.nominal_vertices is None or damaged.vertex_normals is None:
        raise ValueError("damaged: needs nominal vertices and normals (from damage_mesh)")
    offset = crater.depth_scale - damaged.vertex_displacement
    return damaged.nominal_vertices + offset[:, None] * damaged.vertex_normals


def hidden_point_removal(points: np.ndarray, camera: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the points visible from ``camera`` (Katz et al. 2007, as Open3D's).

    Spherical flipping about the camera with parameter ``radius`` (``p + 2 (R - |p|) p / |p|``),
    then the convex hull of the flipped points and the camera: points whose flipped image is a
    hull vertex are visible. Katz's method wants ``R`` well above every ``|p|``; the thesis used
    ``R`` equal to (far) or half (near) the camera distance, which also crops the view.
    """
    p = np.asarray(points, dtype=float) - camera
    norm = np.linalg.norm(p, axis=1, keepdims=True)
    flipped = p + 2 * (radius - norm) * p / np.maximum(norm, 1e-12)
    hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    visible = hull.vertices[hull.vertices < len(points)]
    return np.sort(visible)


def random_slice_mask(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Thesis 3.1.4: points inside the cloud's bounding box rotated and shifted at random."""
    lo, hi = points.min(0), points.max(0)
    center, half = (lo + hi) / 2, (hi - lo) / 2
    rotation = Rotation.from_euler("xyz", rng.uniform(0, 180, 3), degrees=True).as_matrix()
    shift = rng.uniform(0.1, 0.9, 3) * (hi - lo) * rng.choice([-1.0, 1.0], 3)
    local = (points - center - shift) @ rotation  # box frame: rotated about its centre
    return np.all(np.abs(local) <= half, axis=1)


def random_slice(
    points: np.ndarray, rng: np.random.Generator, n_points: int, on_damage: np.ndarray | None
) -> np.ndarray:
    """Indices of a random slice with at least ``MIN_SLICE_FRACTION * n_points`` points.

    With ``on_damage`` given, the slice must also show damage (the thesis kept only those).
    """
    keep = np.arange(len(points))
    for _ in range(MAX_SLICE_TRIES):
        keep = np.flatnonzero(random_slice_mask(points, rng))
        if len(keep) < MIN_SLICE_FRACTION * n_points:
            continue
        if on_damage is None:
            return keep
        if on_damage[keep].sum() * n_points / len(keep) >= 2 * DAMAGED_MIN_POINTS:
            return keep
    return keep if len(keep) else np.arange(len(points))


def _resample(n_available: int, n_points: int, rng: np.random.Generator) -> np.ndarray:
    return rng.choice(n_available, size=n_points, replace=n_available < n_points)


def simple_object_cloud(
    shape: str,
    style: str,
    rng: np.random.Generator,
    n_points: int = 2048,
    view: int = 0,
    damage_depth_fraction: float = THESIS_DAMAGE_DEPTH_FRACTION,
) -> CloudRecord:
    """One Simple Objects cloud of ``shape`` in ``style`` (``view`` picks the targeted view)."""
    if shape not in SIMPLE_SIZES:
        raise ValueError(f"shape {shape!r}; allowed: {sorted(SIMPLE_SIZES)}")
    mesh = primitive_mesh(shape, SIMPLE_SIZES[shape], edge=0.5)
    label, source = LABELS.index(shape), STYLES.index(style)
    displacement = None
    if style == "damaged":
        damaged, crater = damage_whole_object(
            mesh, rng, DamageConfig(), max_depth_fraction=damage_depth_fraction
        )
        raised = thesis_raised_vertices(damaged, crater)
        mesh = trimesh.Trimesh(raised, damaged.mesh.faces, process=False)
        vertex_disp = damaged.vertex_displacement
    points, faces, bary = sample_surface(mesh, DENSE_POINTS, rng)
    if style == "damaged":
        displacement = np.einsum("nk,nk->n", bary, vertex_disp[mesh.faces[faces]])
    if style == "full":
        keep = np.arange(len(points))
    elif style == "targeted":
        views = TARGETED_VIEWS[shape]
        _, angles = views[(view // 2) % len(views)]
        rotation = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        points = points @ rotation.T
        diagonal = float(np.linalg.norm(points.max(0) - points.min(0)))
        radius = diagonal if view % 2 == 0 else diagonal / 2
        keep = hidden_point_removal(points, np.array([0.0, 0.0, diagonal]), radius)
    else:
        on_damage = None
        if style == "damaged":
            assert displacement is not None  # set above for "damaged"
            on_damage = displacement > DAMAGE_POINT_FRACTION * displacement.max()
        keep = random_slice(points, rng, n_points, on_damage)
    chosen = keep[_resample(len(keep), n_points, rng)]
    mask = np.zeros(n_points, dtype=bool)
    if style == "damaged":
        assert on_damage is not None  # set above for "damaged"
        mask = on_damage[chosen]
        if mask.sum() < DAMAGED_MIN_POINTS:
            mask[:] = False  # a slice that misses the damage is a normal cloud
    return CloudRecord(
        points=points[chosen].astype(np.float32),
        damage_mask=mask,
        label=label,
        damaged=bool(mask.any()),
        sensor_pose=np.eye(4, dtype=np.float32),
        source=source,
        tier=0,
    )


def generate_simple_objects(
    root: str | Path,
    config: SimpleObjectsConfig,
    show_progress: bool = True,
    chunk_size: int = 256,
) -> Dataset:
    """Write (or resume) a Simple Objects dataset of ``4 * per_object`` clouds.

    Record ``i`` is shape ``i % 4`` (cone, cube, cylinder, pyramid); for targeted scans the
    view and zoom cycle with ``i // 4``.
    """
    total = 4 * config.per_object
    generator = {"name": "simple_objects", **asdict(config)}
    if config.style != "damaged":
        del generator["damage_depth_fraction"]  # it only shapes damaged clouds
    with DatasetWriter(
        root,
        chunk_size=chunk_size,
        generator=generator,
        seed=config.seed,
        sources=list(STYLES),
        description=f"thesis Simple Objects, {config.style} style",
    ) as writer:
        for i in progress(resume_range(writer, total), "simple objects", show_progress, total):
            rng = np.random.default_rng([config.seed, i])
            shape = LABELS[i % 4]
            writer.append(
                simple_object_cloud(
                    shape, config.style, rng, config.n_points, i // 4, config.damage_depth_fraction
                )
            )
    return Dataset(root)

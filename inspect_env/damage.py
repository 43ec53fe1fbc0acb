"""Crater-field surface damage on triangle meshes.

The pattern is the thesis's Blender node group (Voronoi texture, F1, Euclidean -> colour ramp
-> x surface normal -> set position, faces subdivided first), made *local* to a damage site:

* **Voronoi F1**: a 3-D lattice of cells of edge ``cell_size``, laid out in the site's own frame
  (origin at the centre, z along the site normal, the surface cutting the middle of a cell
  layer). Cell ``c`` holds one feature point ``c + 0.5 + randomness * (h(c) - 0.5)`` (cell units)
  where ``h`` is a vectorised integer hash (splitmix64) of the cell and the crater seed. ``F1`` is
  the distance to the nearest feature point over the 27 neighbouring cells, in cell units.
* **Colour ramp**: ``ramp(F1)`` falls by a smoothstep from 1 at ``F1 = 0`` to 0 at
  ``F1 = ramp_position`` (0 beyond), so every feature point near the surface digs a pit.
* **Site falloff** (:func:`site_falloff`): 1 out to ``FALLOFF_PLATEAU * R``, then a smoothstep
  down to exactly 0 at ``R`` and beyond (``r`` = distance from the site centre), so a site is a
  field of full-depth pits with a soft rim rather than one dimple. Displacement
  ``d = depth_scale * ramp * falloff`` moves a vertex *inward*
  along its nominal unit normal, ``v' = v - d n``, with ``depth_scale = value * max_depth``.
* **Side rule**: a vertex is in a site's region only if ``r < R`` and ``n . n_site > -0.5``,
  so the back face of a thin panel is never hit (:meth:`Crater.region_mask`).
* **Whole-object mode** (:func:`damage_whole_object`, the thesis's setting): one pattern over the
  complete primitive, lattice randomly oriented, no falloff and no side rule; cell 5 - 15 % and
  max depth 2 % of the bounding-box diagonal.

Size tiers (peak depth = ``value`` range (0.1 - 0.95) x max depth; the depth a site really
reaches also depends on its pits and is reported in :attr:`DamagedMesh.max_depths`):

======  ==============  =========  ===================
tier    radius R (m)    max depth  peak depth range
======  ==============  =========  ===================
easy    0.20 - 0.35     100 mm     10 - 95 mm
medium  0.10 - 0.20     50 mm      5.0 - 47.5 mm
hard    0.05 - 0.10     20 mm      2.0 - 19 mm
======  ==============  =========  ===================

**Subdivision rule**: before displacing, every face that can reach a site (face centroid closer
than ``R + longest edge`` to the centre, and some vertex passing the side rule) is split 1-to-4
(:func:`trimesh.remesh.subdivide`, vertex normals interpolated and renormalised), and the test is
repeated on the children, until all such faces have their longest edge ``<= cell_size *``
:data:`CELL_EDGE_FRACTION` (1/4). All sites of one mesh are refined in one pass. A face left
unsplit next to a split one reaches no site, so the T-junctions on the border of the refined
patch sit on vertices that never move and the surface stays closed. The first ``V`` vertices of
a damaged mesh are the input's, in order.
"""

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from trimesh.remesh import subdivide

from detector.constants import DAMAGE_TIERS
from detector.validation import check_finite_fields

__all__ = [
    "CELL_EDGE_FRACTION",
    "DEFAULT_MAX_FACES",
    "FALLOFF_PLATEAU",
    "MAX_SUBDIVISION_ITERATIONS",
    "SIDE_RULE_MIN_COS",
    "TIERS",
    "WHOLE_OBJECT_CELL_FRACTION",
    "WHOLE_OBJECT_MAX_DEPTH_FRACTION",
    "Crater",
    "DamageConfig",
    "DamagedMesh",
    "SubdivisionLimitError",
    "TierSpec",
    "damage_mesh",
    "damage_whole_object",
    "sample_crater",
    "site_falloff",
]

FALLOFF_PLATEAU = 0.5
"""Fraction of a site's radius over which its pits keep their full depth."""


def site_falloff(r_over_radius: np.ndarray) -> np.ndarray:
    """Radial falloff of a site: 1 inside ``FALLOFF_PLATEAU``, smoothstep to 0 at 1, 0 beyond."""
    t = np.clip((np.asarray(r_over_radius, float) - FALLOFF_PLATEAU) / (1 - FALLOFF_PLATEAU), 0, 1)
    return 1.0 - t * t * (3.0 - 2.0 * t)


CELL_EDGE_FRACTION = 0.25
"""Refined faces have their longest edge ``<= cell_size * CELL_EDGE_FRACTION``: a pit (radius
``ramp_position`` cells, 0.2 - 0.8) then spans about 1.6 - 6.4 edges across its radius."""

MAX_SUBDIVISION_ITERATIONS = 12
"""Most 1-to-4 rounds one refinement may take (each halves the edges: 4096x shorter)."""

DEFAULT_MAX_FACES = 1_000_000
"""Default cap on a damaged mesh's face count; refinement past it raises."""

SIDE_RULE_MIN_COS = -0.5
"""A vertex belongs to a site only if ``dot(n_vertex, n_site) > SIDE_RULE_MIN_COS``."""

WHOLE_OBJECT_CELL_FRACTION: tuple[float, float] = (0.05, 0.15)
"""Whole-object mode: Voronoi cell size range as a fraction of the bounding-box diagonal
(about 7 - 20 cells along the diagonal)."""

WHOLE_OBJECT_MAX_DEPTH_FRACTION = 0.02
"""Whole-object mode: max depth as a fraction of the bounding-box diagonal (x ``value``)."""

_SLACK = 1e-9  # relative margin for conservative geometric tests
_OFFSETS = (
    np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), dtype=np.int64)
    .reshape(3, -1)
    .T
)  # (27, 3)


class SubdivisionLimitError(ValueError):
    """Raised when refining a mesh for damage would exceed the face cap or iteration limit."""


# --------------------------------------------------------------------------- configuration


def _check_n_sites(n_sites: object) -> int | tuple[int, int]:
    def is_int(x: object) -> bool:
        return isinstance(x, int | np.integer) and not isinstance(x, bool | np.bool_)

    if is_int(n_sites):
        if int(n_sites) < 0:  # type: ignore[call-overload]
            raise ValueError(f"DamageConfig.n_sites: must be >= 0, got {n_sites!r}")
        return int(n_sites)  # type: ignore[call-overload]
    if isinstance(n_sites, tuple | list) and len(n_sites) == 2 and all(map(is_int, n_sites)):
        lo, hi = int(n_sites[0]), int(n_sites[1])
        if lo < 0 or hi < lo:
            raise ValueError(
                f"DamageConfig.n_sites: a range (lo, hi) needs 0 <= lo <= hi, "
                f"got {tuple(n_sites)!r}"
            )
        return (lo, hi)
    raise ValueError(
        f"DamageConfig.n_sites: must be an int >= 0 or an inclusive (lo, hi) range "
        f"of ints, got {n_sites!r}"
    )


def _check_range(
    name: str, value: object, low: float, high: float, *, low_open: bool
) -> tuple[float, float]:
    bound = f"{'(' if low_open else '['}{low:g}, {high:g}]"
    try:
        lo, hi = (float(x) for x in cast(Iterable[Any], value))  # TypeError if not
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}: must be a (lo, hi) pair of numbers within {bound}, got {value!r}"
        ) from None
    ok_low = (lo > low) if low_open else (lo >= low)
    if not (np.isfinite(lo) and np.isfinite(hi)) or not ok_low or hi > high:
        raise ValueError(f"{name}: both ends must lie within {bound}, got {value!r}")
    if hi < lo:
        raise ValueError(f"{name}: reversed range, need lo <= hi, got {value!r}")
    return (lo, hi)


@dataclass(frozen=True)
class TierSpec:
    """Size class of damage sites.

    Parameters
    ----------
    radius_range : (lo, hi) site radius ``R``, metres.
    max_depth : metres; a site's ``depth_scale = value * max_depth``.
    """

    radius_range: tuple[float, float]
    max_depth: float

    def __post_init__(self) -> None:
        check_finite_fields(self)
        lo, hi = _check_range(
            "TierSpec.radius_range", self.radius_range, 0.0, np.inf, low_open=True
        )
        object.__setattr__(self, "radius_range", (lo, hi))
        depth = float(self.max_depth)
        if not np.isfinite(depth) or depth <= 0:
            raise ValueError(
                f"TierSpec.max_depth: must be a positive number of metres, got {self.max_depth!r}"
            )
        object.__setattr__(self, "max_depth", depth)


TIERS: dict[str, TierSpec] = dict(
    zip(
        DAMAGE_TIERS,  # easy, medium, hard: the names' home is detector.constants
        (
            TierSpec((0.20, 0.35), 0.100),
            TierSpec((0.10, 0.20), 0.050),
            TierSpec((0.05, 0.10), 0.020),  # a few mm: what a LiDAR at a few metres just sees
        ),
        strict=True,
    )
)
"""Damage size tiers by name (see the module table)."""


@dataclass(frozen=True)
class DamageConfig:
    """How many damage sites a station gets and how they are drawn.

    Parameters
    ----------
    n_sites : sites per station, or an inclusive ``(lo, hi)`` range; 0 allowed.
    tier : one of :data:`TIERS`.
    cell_fraction : Voronoi cell size as a fraction of the site radius. At 0.35 - 0.7 a site
        holds about 6 - 25 cells: several pits, each wide enough (0.07 - 0.55 R across) for a
        LiDAR at a few metres to put returns in it. Refined edges are ``cell / 4``, so a site
        costs about ``200 / fraction**2`` faces (400 - 1,600, up to 4x more where halving
        overshoots the edge target) whatever its radius.
    randomness : feature-point jitter range, thesis Table 3-2 (0.35 - 1), within [0, 1].
    value : depth range as a fraction of the tier's max depth, Table 3-2 (0.1 - 0.95).
    ramp_position : second colour-ramp stop (pit radius in cells), Table 3-2 (0.2 - 0.8).
    """

    n_sites: int | tuple[int, int] = 0
    tier: str = "medium"
    cell_fraction: tuple[float, float] = (0.35, 0.7)
    randomness: tuple[float, float] = (0.35, 1.0)
    value: tuple[float, float] = (0.1, 0.95)
    ramp_position: tuple[float, float] = (0.2, 0.8)

    def __post_init__(self) -> None:
        check_finite_fields(self)
        object.__setattr__(self, "n_sites", _check_n_sites(self.n_sites))
        if not isinstance(self.tier, str) or self.tier not in TIERS:
            raise ValueError(
                f"DamageConfig.tier: must be one of {sorted(TIERS)}, got {self.tier!r}"
            )
        for name, low, high, low_open in (
            ("cell_fraction", 0.0, 1.0, True),
            ("randomness", 0.0, 1.0, False),
            ("value", 0.0, 1.0, False),
            ("ramp_position", 0.0, 1.0, True),
        ):
            checked = _check_range(
                f"DamageConfig.{name}", getattr(self, name), low, high, low_open=low_open
            )
            object.__setattr__(self, name, checked)

    @property
    def tier_spec(self) -> TierSpec:
        """The :class:`TierSpec` of :attr:`tier`."""
        return TIERS[self.tier]

    def sample_n_sites(self, rng: np.random.Generator) -> int:
        """Number of sites for one station (draws from ``rng`` only for a range)."""
        if isinstance(self.n_sites, int):
            return self.n_sites
        lo, hi = self.n_sites
        return int(rng.integers(lo, hi + 1))


# --------------------------------------------------------------------------- crater pattern


@dataclass(frozen=True, eq=False)
class Crater:
    """One damage site's crater pattern, in the mesh's own frame.

    Parameters
    ----------
    center : (3,) site centre on the surface, metres.
    normal : (3,) outward surface normal at the centre (normalised on construction).
    radius : site radius ``R``, metres; nothing moves at ``r >= R``.
    depth_scale : largest possible inward displacement, metres.
    cell_size : Voronoi cell edge, metres.
    randomness : feature-point jitter in [0, 1].
    ramp_position : colour-ramp stop in (0, 1], cell units.
    seed : hash seed of the feature points, in [0, 2**64).
    whole_object : thesis-style mode: no falloff and no side rule (radius only bounds it);
        ``normal`` then only orients the Voronoi lattice.
    """

    center: np.ndarray
    normal: np.ndarray
    radius: float
    depth_scale: float
    cell_size: float
    randomness: float
    ramp_position: float
    seed: int
    whole_object: bool = False
    _frame: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        center = _vector3("Crater.center", self.center)
        normal = _vector3("Crater.normal", self.normal)
        length = float(np.linalg.norm(normal))
        if length < 1e-12:
            raise ValueError(f"Crater.normal: must be a non-zero vector, got {self.normal!r}")
        normal = normal / length
        for name, low_open in (("radius", True), ("depth_scale", False), ("cell_size", True)):
            x = float(getattr(self, name))
            if not np.isfinite(x) or x < 0 or (low_open and x == 0):
                need = "> 0" if low_open else ">= 0"
                raise ValueError(
                    f"Crater.{name}: must be finite and {need}, got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, x)
        if not 0.0 <= float(self.randomness) <= 1.0:
            raise ValueError(f"Crater.randomness: must lie in [0, 1], got {self.randomness!r}")
        if not 0.0 < float(self.ramp_position) <= 1.0:
            raise ValueError(
                f"Crater.ramp_position: must lie in (0, 1], got {self.ramp_position!r}"
            )
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, int | np.integer)
            or not 0 <= int(self.seed) < 2**64
        ):
            raise ValueError(f"Crater.seed: must be an int in [0, 2**64), got {self.seed!r}")
        helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        t1 = np.cross(helper, normal)
        t1 /= np.linalg.norm(t1)
        frame = np.stack([t1, np.cross(normal, t1), normal])
        for array in (center, normal, frame):
            array.setflags(write=False)
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "randomness", float(self.randomness))
        object.__setattr__(self, "ramp_position", float(self.ramp_position))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "whole_object", bool(self.whole_object))
        object.__setattr__(self, "_frame", frame)

    def region_mask(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Which points belong to this site: ``r < R`` and ``dot(n, n_site) > -0.5``.

        Parameters
        ----------
        points : (M, 3) positions in the mesh frame (nominal or damaged; metres).
        normals : (M, 3) surface normals at the points (any length; zero fails the side rule).

        Returns
        -------
        (M,) bool. In whole-object mode only ``r < R`` is tested.
        """
        return self._region(*_points_normals(points, normals))

    def displacement(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Inward displacement ``depth_scale * ramp(F1) * site_falloff(r / R)`` at nominal points.

        Parameters
        ----------
        points, normals : (M, 3) nominal positions and normals in the mesh frame.

        Returns
        -------
        (M,) float64 ``>= 0``, exactly 0 outside :meth:`region_mask`.
        """
        p, n = _points_normals(points, normals)
        out = np.zeros(len(p))
        mask = self._region(p, n)
        if not mask.any() or self.depth_scale == 0:
            return out
        pm = p[mask]
        t = np.clip(self._f1(pm) / self.ramp_position, 0.0, 1.0)
        value = 1.0 - t * t * (3.0 - 2.0 * t)
        if not self.whole_object:
            r = np.sqrt(np.einsum("ij,ij->i", pm - self.center, pm - self.center))
            value *= site_falloff(r / self.radius)
        out[mask] = self.depth_scale * value
        return out

    def _region(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        d = p - self.center
        inside = np.einsum("ij,ij->i", d, d) < self.radius**2
        if self.whole_object:
            return inside
        scale = np.sqrt(np.einsum("ij,ij->i", n, n))
        return inside & (n @ self.normal > SIDE_RULE_MIN_COS * scale)

    def _f1(self, p: np.ndarray) -> np.ndarray:
        """Voronoi F1 distance (cell units) of points in the mesh frame."""
        q = (p - self.center) @ self._frame.T / self.cell_size
        q[:, 2] += 0.5  # the surface plane cuts the middle of a cell layer
        base = np.floor(q).astype(np.int64)
        lo = base.min(axis=0) - 1
        dims = base.max(axis=0) - lo + 2
        best = np.full(len(q), np.inf)
        if int(np.prod(dims)) <= 27 * len(q) + 64:
            # hash each cell of the bounding block once, then gather the 27 neighbours
            cells = np.indices(tuple(dims)).reshape(3, -1).T + lo
            features = self._features(cells)
            rel = base - lo
            flat = (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]
            neighbour = (_OFFSETS[:, 0] * dims[1] + _OFFSETS[:, 1]) * dims[2] + _OFFSETS[:, 2]
            for offset in neighbour:
                diff = q - features[flat + offset]
                np.minimum(best, np.einsum("ij,ij->i", diff, diff), out=best)
        else:
            for off in _OFFSETS:
                diff = q - self._features(base + off)
                np.minimum(best, np.einsum("ij,ij->i", diff, diff), out=best)
        return np.sqrt(best)

    def _features(self, cells: np.ndarray) -> np.ndarray:
        """Feature point (cell units) of each integer cell, (K, 3) int64 -> (K, 3) float."""
        h = _hash_unit3(cells, self.seed)
        return cells + 0.5 + self.randomness * (h - 0.5)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def _hash_unit3(cells: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic (K, 3) values in [0, 1) from integer cells (K, 3) and a seed."""
    u = np.ascontiguousarray(cells, dtype=np.int64).view(np.uint64)
    with np.errstate(over="ignore"):
        k = _splitmix64(np.full(len(u), seed, dtype=np.uint64))
        for axis in range(3):
            k = _splitmix64(k ^ u[:, axis])
        out = np.empty((len(u), 3))
        for axis in range(3):
            bits = _splitmix64(k ^ np.uint64(axis + 1)) >> np.uint64(11)
            out[:, axis] = bits.astype(np.float64) * 2.0**-53
    return out


def sample_crater(
    rng: np.random.Generator,
    center: np.ndarray | Sequence[float],
    normal: np.ndarray | Sequence[float],
    config: DamageConfig,
) -> Crater:
    """Draw one site's pattern from ``config``'s ranges.

    Draws, in this order: radius (tier range), cell fraction, randomness, value, ramp position,
    seed.

    Parameters
    ----------
    rng : the only source of randomness.
    center : (3,) a point on the surface, mesh frame.
    normal : (3,) the outward surface normal there (a face normal is fine).
    config : ranges and tier.
    """
    if not isinstance(config, DamageConfig):
        raise ValueError(f"config: must be a DamageConfig, got {type(config).__name__}")
    spec = config.tier_spec
    radius = float(rng.uniform(*spec.radius_range))
    cell = float(rng.uniform(*config.cell_fraction)) * radius
    randomness = float(rng.uniform(*config.randomness))
    value = float(rng.uniform(*config.value))
    ramp = float(rng.uniform(*config.ramp_position))
    seed = int(rng.integers(0, 2**63))
    return Crater(
        center=np.asarray(center, dtype=np.float64),
        normal=np.asarray(normal, dtype=np.float64),
        radius=radius,
        depth_scale=value * spec.max_depth,
        cell_size=cell,
        randomness=randomness,
        ramp_position=ramp,
        seed=seed,
    )


# --------------------------------------------------------------------------- damaging meshes


@dataclass(frozen=True, eq=False)
class DamagedMesh:
    """A damaged mesh and its ground truth.

    The first ``V`` vertices are the input's, in order (moved where damaged); vertices made by
    subdivision follow.

    Attributes
    ----------
    mesh : the damaged mesh (a new object; the input is untouched).
    face_site : (F,) int32, index into the craters of the site that moved a vertex of the face
        (the largest mover if several), else -1.
    vertex_displacement : (V',) float64 inward displacement applied to each vertex, ``>= 0``.
    max_depths : (n_craters,) the largest displacement each crater really applied, metres.
    nominal_vertices : (V', 3) vertex positions before displacement (on the nominal surface).
    vertex_normals : (V', 3) nominal unit vertex normals the displacement followed.
    """

    mesh: trimesh.Trimesh
    face_site: np.ndarray
    vertex_displacement: np.ndarray
    max_depths: np.ndarray
    nominal_vertices: np.ndarray | None = None
    vertex_normals: np.ndarray | None = None


def damage_mesh(
    mesh: trimesh.Trimesh, craters: Sequence[Crater], *, max_faces: int = DEFAULT_MAX_FACES
) -> DamagedMesh:
    """Refine ``mesh`` locally around the craters and displace it inward by them.

    Parameters
    ----------
    mesh : closed triangle mesh with merged vertices, in the craters' frame. Its area-weighted
        ``vertex_normals`` are the nominal normals.
    craters : sites on this mesh (assumed not to overlap; where they do, each vertex takes the
        largest displacement).
    max_faces : cap on the result's face count.

    Returns
    -------
    DamagedMesh ; with no craters a copy of ``mesh`` with ``face_site`` all -1.

    Raises
    ------
    SubdivisionLimitError
        if refinement would exceed ``max_faces`` or :data:`MAX_SUBDIVISION_ITERATIONS`.
    """
    craters = tuple(craters)
    for k, crater in enumerate(craters):
        if not isinstance(crater, Crater):
            raise ValueError(f"craters[{k}]: must be a Crater, got {type(crater).__name__}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    if len(faces) == 0:
        return _undamaged(mesh, vertices, normals, len(craters))
    patch = _relevant(vertices, faces, normals, craters)[0].any(axis=0)
    if not patch.any():
        return _undamaged(mesh, vertices, normals, len(craters))

    # work on the patch of faces that can reach a site; the rest never changes
    patch_vid, inverse = np.unique(faces[patch], return_inverse=True)
    n_fixed = int(len(faces) - patch.sum())
    lv, lf, ln = _refine(
        vertices[patch_vid], inverse.reshape(-1, 3), normals[patch_vid], craters, n_fixed, max_faces
    )

    per_site = np.stack([c.displacement(lv, ln) for c in craters])
    per_site *= np.einsum("ij,ij->i", ln, ln) > 0.25  # degenerate interpolated normals: no move
    site = np.argmax(per_site, axis=0)
    local_disp = per_site[site, np.arange(len(lv))]
    site[local_disp <= 0] = -1

    n_v, n_patch = len(vertices), len(patch_vid)
    index_map = np.concatenate([patch_vid, np.arange(n_v, n_v + len(lv) - n_patch)])
    nominal = np.concatenate([vertices, lv[n_patch:]])
    all_normals = np.concatenate([normals, ln[n_patch:]])
    new_faces = np.concatenate([faces[~patch], index_map[lf]])
    disp = np.zeros(len(nominal))
    disp[index_map] = local_disp
    vertex_site = np.full(len(nominal), -1, dtype=np.int64)
    vertex_site[index_map] = site

    face_disp = disp[new_faces]
    mover = np.argmax(face_disp, axis=1)
    face_site = vertex_site[new_faces[np.arange(len(new_faces)), mover]].astype(np.int32)
    face_site[face_disp.max(axis=1) <= 0] = -1
    max_depths = np.zeros(len(craters))
    np.maximum.at(max_depths, site[site >= 0], local_disp[site >= 0])

    damaged = trimesh.Trimesh(nominal - disp[:, None] * all_normals, new_faces, process=False)
    return DamagedMesh(
        mesh=damaged,
        face_site=face_site,
        vertex_displacement=disp,
        max_depths=max_depths,
        nominal_vertices=nominal,
        vertex_normals=all_normals,
    )


def _undamaged(
    mesh: trimesh.Trimesh, vertices: np.ndarray, normals: np.ndarray, n_craters: int
) -> DamagedMesh:
    return DamagedMesh(
        mesh=mesh.copy(),
        face_site=np.full(len(mesh.faces), -1, dtype=np.int32),
        vertex_displacement=np.zeros(len(vertices)),
        max_depths=np.zeros(n_craters),
        nominal_vertices=vertices.copy(),
        vertex_normals=normals.copy(),
    )


def _relevant(
    vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, craters: Sequence[Crater]
) -> tuple[np.ndarray, np.ndarray]:
    """(K, F) bool faces that can reach crater k (may hold a point of its region), and (F,)
    longest edges.

    A face whose centroid is at least ``R + longest edge`` away lies wholly outside the ball, and
    a face whose three vertex normals all fail the side rule has only failing descendants.
    """
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    centroid = (v0 + v1 + v2) / 3.0
    longest_sq = np.maximum(_norm_sq(v1 - v0), _norm_sq(v2 - v1))
    longest = np.sqrt(np.maximum(longest_sq, _norm_sq(v0 - v2), out=longest_sq))
    out = np.empty((len(craters), len(faces)), dtype=bool)
    for k, c in enumerate(craters):
        d = centroid - c.center
        near = np.einsum("ij,ij->i", d, d) < (c.radius * (1 + _SLACK) + longest) ** 2
        if not c.whole_object:
            facing = normals @ c.normal > SIDE_RULE_MIN_COS - _SLACK
            near &= facing[faces].any(axis=1)
        out[k] = near
    return out, longest


def _norm_sq(x: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, x)


def _refine(
    lv: np.ndarray,
    lf: np.ndarray,
    ln: np.ndarray,
    craters: Sequence[Crater],
    n_fixed: int,
    max_faces: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split faces 1-to-4 until every face reaching a crater is fine enough for it.

    Each round, a crater that still has a coarse reaching face splits all its reaching faces,
    so its region is refined uniformly. With several craters, any face that reaches some
    (finished) crater and is edge-connected through reaching faces to the split set is split
    too. So a face left unsplit beside a split one reaches no crater: it lies wholly outside
    every ball or faces away from it, its vertices and every hanging vertex later put on its
    edges stay unmoved, and it is never split later (children of a non-reaching face do not
    reach). Hence only the newest children need testing, and no crack can open.
    """
    targets = np.array([c.cell_size * CELL_EDGE_FRACTION for c in craters]) * (1 + _SLACK)
    start = 0  # faces before `start` can no longer be selected
    for iteration in range(MAX_SUBDIVISION_ITERATIONS + 1):
        relevant, longest = _relevant(lv, lf[start:], ln, craters)
        select = np.zeros(len(lf) - start, dtype=bool)
        for k in range(len(craters)):
            if (relevant[k] & (longest > targets[k])).any():
                select |= relevant[k]
        if not select.any():
            return lv, lf, ln
        if iteration == MAX_SUBDIVISION_ITERATIONS:
            raise SubdivisionLimitError(
                f"damage: faces still longer than cell_size * {CELL_EDGE_FRACTION} after "
                f"{MAX_SUBDIVISION_ITERATIONS} subdivision rounds (longest {longest.max():.3g} m)"
            )
        reaching = cast(np.ndarray, relevant.any(axis=0))  # (faces,) bool
        if (reaching & ~select).any():
            select = _close_selection(lf[start:], select, reaching)
        n_split = int(select.sum())
        n_next = n_fixed + len(lf) + 3 * n_split
        if n_next > max_faces:
            raise SubdivisionLimitError(
                f"damage: refining to cell_size * {CELL_EDGE_FRACTION} needs {n_next} faces, "
                f"over max_faces={max_faces}; use coarser cells (cell_fraction) or a larger cap"
            )
        n_old = len(lv)
        lv, lf, attributes = subdivide(
            lv, lf, face_index=start + np.flatnonzero(select), vertex_attributes={"normal": ln}
        )
        ln = attributes["normal"]
        fresh = ln[n_old:]
        length = np.linalg.norm(fresh, axis=1, keepdims=True)
        ln[n_old:] = np.divide(fresh, length, out=np.zeros_like(fresh), where=length > 1e-12)
        # subdivide puts the 4 children of each split face last; only they can be split next
        start = len(lf) - 4 * n_split
    raise AssertionError("unreachable")  # pragma: no cover


def _close_selection(faces: np.ndarray, select: np.ndarray, reaching: np.ndarray) -> np.ndarray:
    """Grow ``select`` by every reaching face edge-connected to it through reaching faces."""
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]], axis=2).reshape(-1, 2)
    keys = edges[:, 0] * (int(faces.max()) + 1) + edges[:, 1]
    owner = np.repeat(np.arange(len(faces)), 3)
    keep = reaching[owner]
    keys, owner = keys[keep], owner[keep]
    order = np.argsort(keys, kind="stable")
    keys, owner = keys[order], owner[order]
    pair = np.flatnonzero(keys[1:] == keys[:-1])
    graph = coo_matrix(
        (np.ones(len(pair)), (owner[pair], owner[pair + 1])), shape=(len(faces), len(faces))
    )
    _, label = connected_components(graph, directed=False)
    hit = np.zeros(label.max() + 1, dtype=bool)
    hit[label[select]] = True
    return select | (reaching & hit[label])


def damage_whole_object(
    mesh: trimesh.Trimesh,
    rng: np.random.Generator,
    config: DamageConfig | None = None,
    *,
    cell_fraction: tuple[float, float] = WHOLE_OBJECT_CELL_FRACTION,
    max_depth_fraction: float = WHOLE_OBJECT_MAX_DEPTH_FRACTION,
    max_faces: int = DEFAULT_MAX_FACES,
) -> tuple[DamagedMesh, Crater]:
    """Thesis-style damage: one crater pattern over the complete object, no falloff.

    The cell size is ``U(cell_fraction) * diagonal`` of the bounding box; the depth scale is
    ``U(config.value) * max_depth_fraction * diagonal``; randomness and ramp position come from
    ``config``; the side rule is off and the whole mesh is subdivided to ``cell / 4``.

    Parameters
    ----------
    mesh : closed triangle mesh with merged vertices.
    rng : the only source of randomness. Draws: cell fraction, randomness, value, ramp, seed,
        lattice orientation (the crater's ``normal``).
    config : parameter ranges (its tier and ``n_sites`` are not used); default
        ``DamageConfig()``.
    cell_fraction : cell size range, fraction of the bounding-box diagonal.
    max_depth_fraction : max depth, fraction of the diagonal.
    max_faces : cap on the result's face count.

    Returns
    -------
    (DamagedMesh, Crater) : the damaged mesh (``face_site`` 0 where damaged) and its pattern.
    """
    config = DamageConfig() if config is None else config
    if not isinstance(config, DamageConfig):
        raise ValueError(f"config: must be a DamageConfig, got {type(config).__name__}")
    lo, hi = _check_range("cell_fraction", cell_fraction, 0.0, 1.0, low_open=True)
    if not 0 < max_depth_fraction <= 1:
        raise ValueError(f"max_depth_fraction: must lie in (0, 1], got {max_depth_fraction!r}")
    bounds = np.asarray(mesh.bounds, dtype=np.float64) if len(mesh.vertices) else None
    diagonal = 0.0 if bounds is None else float(np.linalg.norm(bounds[1] - bounds[0]))
    if bounds is None or diagonal <= 0:
        raise ValueError("mesh: needs a non-empty extent for whole-object damage")
    cell = float(rng.uniform(lo, hi)) * diagonal
    randomness = float(rng.uniform(*config.randomness))
    value = float(rng.uniform(*config.value))
    ramp = float(rng.uniform(*config.ramp_position))
    seed = int(rng.integers(0, 2**63))
    axis = rng.normal(size=3)  # a random lattice orientation: no face lies along a cell layer
    crater = Crater(
        center=bounds.mean(axis=0),
        normal=axis,
        radius=diagonal,
        depth_scale=value * max_depth_fraction * diagonal,
        cell_size=cell,
        randomness=randomness,
        ramp_position=ramp,
        seed=seed,
        whole_object=True,
    )
    return damage_mesh(mesh, [crater], max_faces=max_faces), crater


def _vector3(name: str, value: object) -> np.ndarray:
    array = np.array(value, dtype=np.float64).reshape(-1)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: must be 3 finite numbers, got {value!r}")
    return array


def _points_normals(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if p.shape != n.shape:
        raise ValueError(f"normals: need one per point, got {n.shape} for points {p.shape}")
    return p, n

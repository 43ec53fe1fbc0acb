"""The four primitive component shapes: tessellated meshes and exact signed distances.

Every shape lives in its own local frame with the origin at the centre of its bounding box:

========  ================  ==================================================================
shape     ``size``          local geometry
========  ================  ==================================================================
cube      ``[sx, sy, sz]``  box with full extents ``sx, sy, sz``
cylinder  ``[r, length]``   axis along z, ``z`` in ``[-length/2, length/2]``
cone      ``[r, height]``   base disc at ``z = -height/2``, apex at ``z = +height/2``
pyramid   ``[side, h]``     square base (``side`` x ``side``) at ``z = -h/2``, apex at ``+h/2``
========  ================  ==================================================================

Meshes are closed, outward-facing and tessellated with roughly isotropic triangles (edges near
``edge`` metres) so that damage can refine them locally without slivers; curved surfaces use
enough segments that the facets stay within ``SAGITTA`` of the true surface.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import trimesh

from detector.constants import SHAPES

SIZE_FIELDS: dict[str, tuple[str, ...]] = {
    "cone": ("radius", "height"),
    "cube": ("sx", "sy", "sz"),
    "cylinder": ("radius", "length"),
    "pyramid": ("side", "height"),
}
"""What each entry of a shape's ``size`` means."""

EDGE = 0.25
"""Default target edge length of the tessellation, metres."""

SAGITTA = 0.0005
"""Largest distance between a facet and the true curved surface, metres."""


def check_shape(shape: str, size: np.ndarray | Sequence[float], where: str = "component") -> None:
    """Raise ``ValueError`` naming ``where`` unless ``shape`` and ``size`` are valid."""
    if shape not in SIZE_FIELDS:
        raise ValueError(f"{where}: field 'shape' is {shape!r}; allowed: {', '.join(SHAPES)}")
    fields = SIZE_FIELDS[shape]
    values = np.asarray(size, dtype=float)
    if values.shape != (len(fields),):
        raise ValueError(
            f"{where}: field 'size' of a {shape} needs {len(fields)} values "
            f"[{', '.join(fields)}], got {values.tolist()}"
        )
    if not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(
            f"{where}: field 'size' must be positive [{', '.join(fields)}], got {values.tolist()}"
        )


def cached_mesh(shape: str, size: tuple[float, ...], edge: float = EDGE) -> trimesh.Trimesh:
    """Like :func:`primitive_mesh` but shared: callers must not modify the returned mesh."""
    check_shape(shape, size)
    return _cached_mesh(shape, tuple(float(s) for s in size), float(edge))


def primitive_mesh(
    shape: str, size: np.ndarray | Sequence[float], edge: float = EDGE
) -> trimesh.Trimesh:
    """Closed tessellated mesh of a primitive in its local frame (a fresh copy each call).

    Parameters
    ----------
    shape : one of :data:`SHAPES`.
    size : the shape's size vector (see the module table), metres.
    edge : target triangle edge length, metres.
    """
    return cached_mesh(shape, tuple(np.ravel(size)), edge).copy()


@lru_cache(maxsize=256)
def _cached_mesh(shape: str, size: tuple[float, ...], edge: float) -> trimesh.Trimesh:
    builders = {"cube": _box, "cylinder": _cylinder, "cone": _cone, "pyramid": _pyramid}
    vertices, faces = builders[shape](size, edge)
    # process merges the seams between patches; the builders wind every face outward, so no
    # fix_normals (tests/test_layout.py checks the winding over sizes and edges)
    return trimesh.Trimesh(vertices, faces, process=True)


def _segments(radius: float, edge: float) -> int:
    """Segments around a circle: edge-sized, and within SAGITTA of the circle."""
    by_sagitta = np.pi / np.arccos(max(1.0 - SAGITTA / radius, -1.0))
    return int(max(16, np.ceil(by_sagitta), np.ceil(2 * np.pi * radius / edge)))


def _grid(corner: np.ndarray, u: np.ndarray, v: np.ndarray, nu: int, nv: int):
    """A quad patch ``corner + s*u + t*v`` split into ``2*nu*nv`` triangles (normal u x v)."""
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = corner + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + (nv + 1), a + (nv + 1) + 1, a + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


def _merge(parts):
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(faces)


def _box(size, edge):
    half = np.asarray(size) / 2
    parts = []
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        for sign in (-1.0, 1.0):
            corner = np.zeros(3)
            corner[axis] = sign * half[axis]
            corner[a], corner[b] = -half[a], -half[b]
            u, v = np.zeros(3), np.zeros(3)
            u[a], v[b] = 2 * half[a], 2 * half[b]
            if sign < 0:
                u, v = v, u
                corner = corner.copy()
            n_u = max(1, int(np.ceil(np.linalg.norm(u) / edge)))
            n_v = max(1, int(np.ceil(np.linalg.norm(v) / edge)))
            parts.append(_grid(corner, u, v, n_u, n_v))
    return _merge(parts)


def _revolved(profile: np.ndarray, n_seg: int):
    """Surface of revolution about z of a polyline ``profile`` of (rho, z) points.

    Profile points with ``rho == 0`` become single pole vertices.
    """
    angles = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], 1)
    vertices: list[np.ndarray] = []
    index = np.empty((len(profile), n_seg), dtype=np.int64)  # each profile point's ring
    count = 0
    for row, (rho, z) in enumerate(profile):
        if rho == 0:
            index[row] = count
            vertices.append(np.array([[0.0, 0.0, z]]))
        else:
            index[row] = np.arange(count, count + n_seg)
            vertices.append(np.column_stack([rho * ring, np.full(n_seg, z)]))
        count += len(vertices[-1])
    # per pair of rings, per segment k: (a, b, c) and (a, c, d), a = lower[k],
    # b = lower[k + 1], c = upper[k + 1], d = upper[k] (indices mod n_seg)
    lower, upper = index[:-1], index[1:]
    a, b = lower, np.roll(lower, -1, axis=1)
    c, d = np.roll(upper, -1, axis=1), upper
    faces = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3)
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    return np.concatenate(vertices).astype(float), faces[keep]


def _polyline(a: tuple[float, float], b: tuple[float, float], edge: float) -> np.ndarray:
    n = max(1, int(np.ceil(np.hypot(b[0] - a[0], b[1] - a[1]) / edge)))
    t = np.linspace(0, 1, n + 1)[:, None]
    return (1 - t) * np.asarray(a) + t * np.asarray(b)


def _profile_mesh(corners: list[tuple[float, float]], radius: float, edge: float):
    n_seg = _segments(radius, edge)
    ring_edge = min(edge, 2 * np.pi * radius / n_seg * 2)
    points = [_polyline(a, b, ring_edge) for a, b in zip(corners[:-1], corners[1:], strict=True)]
    profile = np.concatenate([points[0]] + [p[1:] for p in points[1:]])
    return _revolved(profile, n_seg)


def _cylinder(size, edge):
    r, length = size
    h = length / 2
    return _profile_mesh([(0.0, -h), (r, -h), (r, h), (0.0, h)], r, edge)


def _cone(size, edge):
    r, height = size
    h = height / 2
    return _profile_mesh([(0.0, -h), (r, -h), (0.0, h)], r, edge)


def _triangle_patch(a: np.ndarray, b: np.ndarray, c: np.ndarray, n: int):
    """Triangle ``abc`` split into ``n*n`` similar triangles."""
    vertices: list[np.ndarray] = []
    index: dict[tuple[int, int], int] = {}
    for i in range(n + 1):
        for j in range(n + 1 - i):
            index[i, j] = len(vertices)
            vertices.append(a + (b - a) * i / n + (c - a) * j / n)
    faces = []
    for i in range(n):
        for j in range(n - i):
            faces.append([index[i, j], index[i + 1, j], index[i, j + 1]])
            if i + j < n - 1:
                faces.append([index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]])
    return np.asarray(vertices), np.asarray(faces)


def _pyramid(size, edge):
    side, height = size
    s, h = side / 2, height / 2
    apex = np.array([0.0, 0.0, h])
    base = np.array([[-s, -s, -h], [s, -s, -h], [s, s, -h], [-s, s, -h]])
    slant = np.linalg.norm(apex - base[0])
    n = max(1, int(np.ceil(max(side, slant) / edge)))
    parts = [_triangle_patch(base[k], base[(k + 1) % 4], apex, n) for k in range(4)]
    parts.append(_grid(base[0], np.array([0.0, side, 0.0]), np.array([side, 0.0, 0.0]), n, n))
    return _merge(parts)


def sample_surface(
    mesh: trimesh.Trimesh, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted surface samples: points (N, 3), face index (N,), barycentrics (N, 3)."""
    area = mesh.area_faces
    faces = rng.choice(len(area), size=count, p=area / area.sum())
    r = rng.random((count, 2))
    flip = r.sum(1) > 1
    r[flip] = 1 - r[flip]
    bary = np.column_stack([1 - r.sum(1), r])
    points = np.einsum("nk,nkd->nd", bary, mesh.triangles[faces])
    return points, faces, bary


# --------------------------------------------------------------------------- signed distance


def signed_distance(
    shape: str, size: np.ndarray | Sequence[float], points_local: np.ndarray
) -> np.ndarray:
    """Exact signed distance from points to the nominal primitive (negative inside).

    Parameters
    ----------
    shape, size : the primitive, as in :func:`primitive_mesh`.
    points_local : (N, 3) points in the shape's local frame, metres.

    Returns
    -------
    (N,) float64 distances, metres.
    """
    check_shape(shape, size)
    p = np.asarray(points_local, dtype=float).reshape(-1, 3)
    size = np.asarray(size, dtype=float).ravel()
    if shape == "cube":
        q = np.abs(p) - size / 2
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)
    if shape == "pyramid":
        return _pyramid_sdf(size, p)
    radius, height = size
    rho = np.linalg.norm(p[:, :2], axis=1)
    h = height / 2
    if shape == "cylinder":
        d = np.stack([rho - radius, np.abs(p[:, 2]) - h], 1)
        return np.minimum(d.max(axis=1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=1)
    # cone: distance in the (rho, z) half-plane to the base segment and the slant segment
    q = np.stack([rho, p[:, 2]], 1)
    d_base = _segment_distance(q, np.array([0.0, -h]), np.array([radius, -h]))
    d_slant = _segment_distance(q, np.array([radius, -h]), np.array([0.0, h]))
    inside = (p[:, 2] >= -h) & (rho * height <= radius * (h - p[:, 2]))
    return np.where(inside, -1.0, 1.0) * np.minimum(d_base, d_slant)


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((q - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(q - (a + t[:, None] * ab), axis=1)


def _pyramid_sdf(size: np.ndarray, p: np.ndarray) -> np.ndarray:
    side, height = size
    s, h = side / 2, height / 2
    apex = np.array([0.0, 0.0, h])
    base = np.array([[-s, -s, -h], [s, -s, -h], [s, s, -h], [-s, s, -h]])
    tri = np.array(
        [(base[k], base[(k + 1) % 4], apex) for k in range(4)]
        + [(base[0], base[2], base[1]), (base[0], base[3], base[2])]
    )  # (6, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    plane = p @ normals.T - np.einsum("fk,fk->f", tri[:, 0], normals)  # (N, 6)
    # distance to each triangle: to its plane where the projection falls inside, else to an edge
    foot = p[:, None, :] - plane[..., None] * normals[None]  # (N, 6, 3)
    inside_tri = np.ones(plane.shape, dtype=bool)
    edge_distance = np.full(plane.shape, np.inf)
    for k in range(3):
        a, b = tri[:, k], tri[:, (k + 1) % 3]
        edge = b - a
        inside_tri &= np.einsum("nfk,fk->nf", np.cross(edge[None], foot - a[None]), normals) >= 0
        t = np.clip(
            np.einsum("nfk,fk->nf", p[:, None] - a[None], edge) / (edge * edge).sum(1), 0.0, 1.0
        )
        closest = a[None] + t[..., None] * edge[None]
        edge_distance = np.minimum(edge_distance, np.linalg.norm(p[:, None] - closest, axis=2))
    distance = np.where(inside_tri, np.abs(plane), edge_distance).min(axis=1)
    return np.where(plane.max(axis=1) <= 0, plane.max(axis=1), distance)

"""Point-cloud files in and out: a user's scan read and checked, a scored cloud written as PLY.

Read (:func:`read_cloud`): ``.ply`` (any PLY trimesh reads: a point cloud, or a mesh whose
vertices are taken), ``.pcd`` (PCL's format, ASCII, binary or compressed: :mod:`detector.pcd`),
``.npy`` (an ``(N, 3)`` float array) and ``.npz`` (member ``points``). Every cloud is checked
before it is scored; a bad one raises a ``ValueError`` that names the file and what is wrong
(shape, dtype, NaN or infinite points, too few points). :func:`read_scan` also gives the
scanner position a file records (a PCD's ``VIEWPOINT``), where it records one.

Write (:func:`write_scored_ply`): a binary PLY with the points, an RGB colour per point from
its damage probability (grey-blue at 0 through yellow to red at 1) and the probability itself
as the float vertex property ``damage_probability``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from detector.atomic import atomic_write
from detector.pcd import read_pcd
from detector.scoring import MIN_POINTS

SUFFIXES = (".ply", ".pcd", ".npy", ".npz")
"""File types :func:`read_cloud` reads."""

PROBABILITY_PROPERTY = "damage_probability"
"""Name of the PLY vertex property holding each point's damage probability."""

_COLOUR_STOPS = np.array(
    [[0.0, 150, 160, 175], [0.5, 240, 200, 40], [1.0, 215, 25, 28]], dtype=np.float64
)
"""(probability, red, green, blue) stops of the colour ramp, linearly interpolated."""


def read_cloud(path: str | Path) -> np.ndarray:
    """The ``(N, 3)`` float64 points of the cloud file at ``path``, checked.

    Raises
    ------
    FileNotFoundError
        No file at ``path``.
    ValueError
        An unsupported suffix, a file the reader cannot parse, or a cloud that fails
        :func:`check_cloud`.
    """
    return read_scan(path).points


@dataclass(frozen=True)
class ScanFile:
    """A cloud file's points, checked (:func:`read_scan`)."""

    points: np.ndarray
    """(N, 3) float64."""
    scanner: tuple[float, float, float] | None = None
    """The scanner position in the cloud's frame the file records (a PCD's ``VIEWPOINT``);
    None for a file type that records none (PLY, NPY, NPZ)."""
    dropped: int = 0
    """Points with a NaN or infinite coordinate removed before the check."""


def read_scan(path: str | Path, drop_nonfinite: bool = False) -> ScanFile:
    """:func:`read_cloud`, and with ``drop_nonfinite`` the points with a NaN or infinite
    coordinate (an organised cloud's missing returns) removed instead of refused."""
    path = Path(path)
    points, scanner = _read_file(path)
    dropped = 0
    if drop_nonfinite and points.ndim == 2:
        finite = np.isfinite(points).all(axis=1)
        points, dropped = points[finite], int((~finite).sum())
    return ScanFile(check_cloud(points, str(path)), scanner, dropped)


def _read_file(path: Path) -> tuple[np.ndarray, tuple[float, float, float] | None]:
    """The unchecked array of the cloud file at ``path`` and the scanner position it records
    (errors as :func:`read_cloud`'s)."""
    if not path.is_file():
        raise FileNotFoundError(f"no point cloud file at {path}")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(
            f"{path}: unsupported file type {suffix!r}; supported: {', '.join(SUFFIXES)} "
            "(convert LAS files to PLY first)"
        )
    try:
        if suffix == ".pcd":
            pcd = read_pcd(path)
            return pcd.points, pcd.viewpoint
        return np.asarray(_read(path, suffix)), None
    except (OSError, ValueError, KeyError, EOFError) as error:
        raise ValueError(f"{path}: cannot read it as {suffix[1:].upper()}: {error}") from None


def _read(path: Path, suffix: str) -> np.ndarray:
    if suffix == ".npy":
        return np.load(path, allow_pickle=False)
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            if "points" not in data:
                raise KeyError(f"no member 'points' (members: {', '.join(data.files) or 'none'})")
            return data["points"]
    import trimesh

    declared = _declared_vertices(path)
    try:
        loaded = trimesh.load(path, file_type="ply", process=False)
    except Exception as error:  # trimesh's parser raises many kinds on a malformed file
        raise ValueError(f"{type(error).__name__} in trimesh's PLY parser: {error}") from None
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise ValueError(f"trimesh read a {type(loaded).__name__}, not a point cloud or mesh")
    if len(vertices) != declared:
        raise ValueError(
            f"its header declares {declared} vertices but it holds {len(vertices)} "
            "(a truncated file?)"
        )
    return np.asarray(vertices)


def _declared_vertices(path: Path) -> int:
    """The vertex count a PLY file's header declares (ValueError when the header is not one)."""
    with open(path, "rb") as file:
        head = file.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError("not a PLY file (it must start with 'ply' and have an 'end_header')")
    for line in head[:end].decode("ascii", "replace").splitlines():
        parts = line.split()
        if parts[:2] == ["element", "vertex"] and len(parts) == 3 and parts[2].isdigit():
            return int(parts[2])
    raise ValueError("its header declares no 'element vertex <count>'")


def check_cloud(points: np.ndarray, where: str = "cloud") -> np.ndarray:
    """``points`` as float64 ``(N, 3)``, or a ``ValueError`` naming ``where`` and the problem.

    Checks, in order: a floating-point dtype, shape ``(N, 3)``, at least
    :data:`~detector.scoring.MIN_POINTS` points, every coordinate finite.
    """
    return validate_cloud(points, where).astype(np.float64)


def validate_cloud(points: np.ndarray, where: str = "cloud") -> np.ndarray:
    """:func:`check_cloud`'s checks, ``points`` returned as an array of its own dtype (no
    copy)."""
    points = np.asarray(points)
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(
            f"{where}: points must be floating point (float16/32/64), got dtype {points.dtype}"
        )
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(
            f"{where}: points must be an (N, 3) array of x, y, z, got shape {points.shape}"
        )
    if len(points) < MIN_POINTS:
        raise ValueError(f"{where}: needs at least {MIN_POINTS} points, got {len(points)}")
    if not np.isfinite(points).all():
        bad = ~np.isfinite(points).all(axis=1)
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{where}: {int(bad.sum())} of {len(points)} points have NaN or infinite "
            f"coordinates (first: point {first}, {points[first].tolist()}); remove them first "
            "(python -m detector score --drop-nonfinite does)"
        )
    return points


def probability_colours(probability: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 RGB of damage probabilities in [0, 1] on the module's colour ramp."""
    p = np.clip(np.asarray(probability, np.float64), 0.0, 1.0)
    channels = [np.interp(p, _COLOUR_STOPS[:, 0], _COLOUR_STOPS[:, c]) for c in (1, 2, 3)]
    return np.round(np.stack(channels, axis=1)).astype(np.uint8)


def write_scored_ply(path: str | Path, points: np.ndarray, probability: np.ndarray) -> Path:
    """Write ``points`` (N, 3) coloured by ``probability`` (N,) as a binary PLY at ``path``.

    Written atomically (:func:`detector.atomic.atomic_write`): a PLY that exists is complete.
    """
    import trimesh

    points = np.asarray(points, np.float64)
    probability = np.asarray(probability, np.float32)
    if probability.shape != (len(points),):
        raise ValueError(
            f"probability must have shape ({len(points)},) to match points, got {probability.shape}"
        )
    rgba = np.concatenate(
        [probability_colours(probability), np.full((len(points), 1), 255, np.uint8)], axis=1
    )
    cloud = trimesh.Trimesh(
        vertices=points, faces=np.zeros((0, 3), int), vertex_colors=rgba, process=False
    )
    cloud.vertex_attributes[PROBABILITY_PROPERTY] = probability
    path = Path(path)
    data = cloud.export(file_type="ply", encoding="binary")
    assert isinstance(data, bytes)  # trimesh's export returns bytes for a binary PLY
    atomic_write(path, lambda f: f.write(data))
    return path

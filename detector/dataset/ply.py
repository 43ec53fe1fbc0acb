"""A record as a coloured PLY point cloud, for viewing (written by trimesh, atomically)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from detector.atomic import atomic_write
from detector.dataset.record import CloudRecord

DAMAGE_RGB = (255, 0, 0)
"""PLY colour of points on damage."""
SURFACE_RGB = (160, 160, 160)
"""PLY colour of the other points."""


def export_ply(
    record: CloudRecord,
    path: str | os.PathLike[str],
    *,
    binary: bool = True,
    world: bool = False,
) -> Path:
    """Write a record as a PLY point cloud for viewing.

    Vertices carry ``x y z`` (float) and ``red green blue alpha`` (uchar): damage points
    :data:`DAMAGE_RGB`, the others :data:`SURFACE_RGB`, all opaque.

    Parameters
    ----------
    record : CloudRecord
        The cloud; it needs at least one point.
    path : str or Path
        Output file (parent folders are created).
    binary : bool
        ``binary_little_endian`` if True, else ASCII.
    world : bool
        Write world coordinates (``sensor_pose`` applied) instead of the cloud's frame.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ValueError
        If the record has no points (a PLY of no vertices is of no use to a viewer).
    """
    if not isinstance(record, CloudRecord):
        raise TypeError(f"export_ply() takes a CloudRecord, got {type(record).__name__}")
    if record.n_points == 0:
        raise ValueError("export_ply: CloudRecord.points is empty; nothing to draw")
    path = Path(path)
    points = record.points
    if world:
        pose = record.sensor_pose.astype(np.float64)
        points = (points @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    rgb = np.where(record.damage_mask[:, None], DAMAGE_RGB, SURFACE_RGB)
    rgba = np.column_stack([rgb, np.full(len(rgb), 255)]).astype(np.uint8)
    cloud = trimesh.PointCloud(points, colors=rgba)
    data = cloud.export(file_type="ply", encoding="binary" if binary else "ascii")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda file: file.write(data))
    return path

"""Scan-to-map registration: correct a scan's reported pose against what the map already holds.

With a sensor pose error (``LidarConfig.pose_error_*``) every scan lands in the map displaced
by its own error, so one surface seen twice is smeared over two places. Before it is scored
and fused, the scan's returns are aligned to the map's cells they overlap with point-to-point
ICP (``trimesh.registration.icp``), and the scan's reported pose is replaced by the corrected
one, so a detector that uses the pose (the nominal model) sees it too. Only returns within
:data:`MAX_CORRESPONDENCE` of a map cell take part (the rest of the scan is new surface), and
a correction larger than a pose error could plausibly be is refused. The first scan has
nothing to register to: it anchors the map.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from inspect_env.lidar import Scan

if TYPE_CHECKING:
    from inspect_env.env.evidence import EvidenceMap

MAX_CORRESPONDENCE = 0.08
"""Returns farther than this from every map cell (metres) are left out of the alignment."""

MIN_OVERLAP = 200
"""Returns that must overlap the map for a scan to be registered."""

MAX_SOURCE_POINTS = 2000
"""Returns used for the alignment (an evenly strided subset)."""

MAX_TRANSLATION = 0.15
"""Largest accepted move of the scan's centre, metres ..."""

MAX_ROTATION = np.radians(5.0)
"""... and radians."""


def register_scan(scan: Scan, evidence_map: EvidenceMap) -> Scan:
    """``scan`` with its reported sensor pose corrected by the rigid transform that aligns its
    returns to the map (the same scan where the map overlaps too little or the correction is
    implausible). The true pose and the returns themselves are untouched."""
    rotation, position = scan.sensor_rotation, scan.sensor_position
    transform = scan_correction(scan.points_reported(), evidence_map)
    if transform is None:
        return scan
    correction = transform[:3, :3]
    return replace(
        scan,
        sensor_rotation=correction @ rotation,
        sensor_position=correction @ position + transform[:3, 3],
    )


def scan_correction(points_world: np.ndarray, evidence_map: EvidenceMap) -> np.ndarray | None:
    """The (4, 4) correction of a scan against the map, or None (see :func:`register_scan`)."""
    from trimesh.registration import icp

    if len(evidence_map) < MIN_OVERLAP or len(points_world) < MIN_OVERLAP:
        return None
    cells = evidence_map.positions
    lo = points_world.min(axis=0) - MAX_CORRESPONDENCE
    hi = points_world.max(axis=0) + MAX_CORRESPONDENCE
    near_box = np.all((cells >= lo) & (cells <= hi), axis=1)
    reference = cells[near_box]
    if len(reference) < MIN_OVERLAP:
        return None
    stride = max(1, len(points_world) // MAX_SOURCE_POINTS)
    source = points_world[::stride]
    distance, _ = cKDTree(reference).query(source, distance_upper_bound=MAX_CORRESPONDENCE)
    source = source[np.isfinite(distance)]
    if len(source) < MIN_OVERLAP:
        return None
    matrix, _, _ = icp(
        source, reference, threshold=1e-6, max_iterations=30, scale=False, reflection=False
    )
    rotation_angle = np.arccos(np.clip((np.trace(matrix[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    center = source.mean(axis=0)
    shift = np.linalg.norm(matrix[:3, :3] @ center + matrix[:3, 3] - center)
    if shift > MAX_TRANSLATION or rotation_angle > MAX_ROTATION:
        return None
    return matrix

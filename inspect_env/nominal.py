"""Deviation of LiDAR returns from the undamaged (nominal) model of the station.

The physically-informed reference for learned detectors: with the station's CAD model known,
a return's depth below the nominal surface of the component it hit is its damage evidence
(range noise included, since the points are the measured ones).
"""

from __future__ import annotations

import numpy as np

from inspect_env.lidar import Scan
from inspect_env.station import Station


def nominal_depth(station: Station, scan: Scan) -> np.ndarray:
    """Depth (N,) of each return below its component's nominal surface, metres (>= 0)."""
    depth = np.zeros(len(scan))
    for cid in np.unique(scan.component_id):
        mine = scan.component_id == cid
        depth[mine] = -station.components[cid].signed_distance(scan.points_world[mine])
    return np.maximum(depth, 0.0)

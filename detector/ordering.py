"""The canonical order of a cloud's points, on which order-independent resampling rests."""

from __future__ import annotations

import numpy as np


def _sortable_bits(values: np.ndarray) -> np.ndarray:
    """uint64 keys of float32 ``values`` whose unsigned order is the values' order."""
    bits = (values + np.float32(0.0)).view(np.uint32).astype(np.uint64)  # -0.0 -> +0.0
    negative = (bits >> np.uint64(31)).astype(bool)
    return np.where(negative, ~bits & np.uint64(0xFFFFFFFF), bits | np.uint64(0x80000000))


def canonical_order(points: np.ndarray) -> np.ndarray:
    """Indices that sort ``points`` (N, 3) lexicographically by x, then y, then z.

    The same as ``np.lexsort(points.T[::-1])``, twice as fast on float32 LiDAR clouds: one
    argsort of a 64-bit (x, y) key, with ``lexsort`` kept for the rare cloud where two points
    share both x and y.
    """
    points = np.asarray(points)
    if points.dtype != np.float32 or len(points) < 2:
        return np.lexsort(points.T[::-1])
    xy = np.ascontiguousarray(points[:, :2])
    key = (_sortable_bits(xy[:, 0]) << np.uint64(32)) | _sortable_bits(xy[:, 1])
    order = np.argsort(key, kind="stable")
    ordered = key[order]
    if (ordered[1:] == ordered[:-1]).any():
        return np.lexsort(points.T[::-1])
    return order

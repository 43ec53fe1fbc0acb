"""Sensor poses that view a surface point: stand-off candidates and the first reachable one."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from functools import lru_cache

import numpy as np

from inspect_env.station import Station

STANDOFFS: tuple[float, ...] = (3.0, 2.0, 4.0, 1.5, 5.0)
"""Default stand-off distances tried, metres, in order of preference."""

TILTS: tuple[float, ...] = (0.0, np.radians(25.0), np.radians(50.0))
"""Angles between the view axis and the surface normal tried, radians."""


def view_axes(normal: np.ndarray, tilts: Sequence[float] = TILTS, n_azimuth: int = 6) -> np.ndarray:
    """(A, 3) unit directions from a surface point to its sensor positions: along ``normal``
    (tilt 0), then tilted around it at ``n_azimuth`` azimuths per tilt, in that order."""
    normal = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    cos_t, sin_t, cos_p, sin_p = _view_angles(tuple(float(t) for t in tilts), n_azimuth)
    return cos_t * normal + sin_t * (cos_p * u + sin_p * v)


@lru_cache(maxsize=16)
def _view_angles(tilts: tuple[float, ...], n_azimuth: int) -> tuple[np.ndarray, ...]:
    """(A, 1) cosines and sines of each view axis's tilt and azimuth (see :func:`view_axes`)."""
    rows = []
    for tilt in tilts:
        azimuths = [0.0] if tilt == 0 else np.linspace(0, 2 * np.pi, n_azimuth, endpoint=False)
        for phi in azimuths:
            rows.append((np.cos(tilt), np.sin(tilt), np.cos(phi), np.sin(phi)))
    table = np.array(rows, dtype=float)
    table.setflags(write=False)
    return tuple(table[:, k : k + 1] for k in range(4))


def candidate_positions(
    target: np.ndarray,
    normal: np.ndarray,
    standoffs: Sequence[float] = STANDOFFS,
    tilts: Sequence[float] = TILTS,
    n_azimuth: int = 6,
) -> Iterator[np.ndarray]:
    """Sensor positions looking at ``target``: along ``normal``, then tilted around it."""
    axes = view_axes(normal, tilts, n_azimuth)
    start = 0
    for tilt in tilts:
        count = 1 if tilt == 0 else n_azimuth
        for standoff in standoffs:
            for axis in axes[start : start + count]:
                yield np.asarray(target, dtype=float) + standoff * axis
        start += count


def find_view(
    station: Station,
    target: np.ndarray,
    normal: np.ndarray,
    standoffs: Sequence[float] = STANDOFFS,
    tilts: Sequence[float] = TILTS,
) -> np.ndarray | None:
    """Joint vector of the first reachable, collision-free pose viewing ``target``, or None."""
    for position in candidate_positions(target, normal, standoffs, tilts):
        q = station.solve_ik(position, target)
        if q is not None:
            return q
    return None

"""Coverage: which of the station's ground-truth surface samples a scan has seen.

A sample is *seen* by a scan when the true hit point of one of the scan's returns (where the ray
met the surface, before range noise) lies within :data:`COVERAGE_RADIUS` of it on the same
component (each return marks at most its :data:`NEIGHBOURS` nearest samples). Coverage is
counted against all samples of the station (``Station.surface``, about one per 10 cm x 10 cm),
never against the partial scans.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from inspect_env.station import SurfaceSamples

COVERAGE_RADIUS = 0.1
"""How close a return must land to a surface sample to see it, metres (the sample spacing)."""

NEIGHBOURS = 4
"""Samples one return can mark (about 3 samples lie within the radius at 100 per m^2)."""


class Coverage:
    """Maps scan returns to the surface samples they see (a k-d tree over the samples)."""

    def __init__(self, surface: SurfaceSamples) -> None:
        self.sample_component = surface.component_id
        self._tree = cKDTree(surface.points_world.astype(np.float64))
        self.n_samples = len(surface)

    def samples_near(self, points_world: np.ndarray, component_id: np.ndarray) -> np.ndarray:
        """(N, NEIGHBOURS) int32: the samples each return sees (-1 pads)."""
        if len(points_world) == 0:
            return np.zeros((0, NEIGHBOURS), dtype=np.int32)
        _, found = self._tree.query(
            points_world, k=NEIGHBOURS, distance_upper_bound=COVERAGE_RADIUS
        )
        index = np.asarray(found)  # (N, NEIGHBOURS) for k > 1
        hit = index < self.n_samples
        index[~hit] = 0
        same = self.sample_component[index] == np.asarray(component_id)[:, None]
        return np.where(hit & same, index, -1).astype(np.int32)

    def seen_by(self, points_world: np.ndarray, component_id: np.ndarray) -> np.ndarray:
        """Indices of the samples seen by returns ``points_world`` (N, 3) (true hit points) on
        components ``component_id`` (N,); may repeat."""
        near = self.samples_near(points_world, component_id).ravel()
        return near[near >= 0]

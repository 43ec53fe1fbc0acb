"""Scans from library viewpoints that reuse the nominal ray hits and recast only near damage.

Damage only ever moves a component's surface *inward*, inside a site's radius (``v' = v - d n``
with ``d >= 0``, :mod:`inspect_env.damage`). So a ray whose hit on the undamaged station lies
away from every site hits the damaged station at the same place, and only rays whose nominal
hit lies on a damaged component within :data:`RECAST_FACTOR` x the site radius (plus
:data:`RECAST_MARGIN`) of a site centre need casting again. The result equals a full
:meth:`inspect_env.lidar.Lidar.scan` (same generator, same draws) up to floating-point rounding
of the ranges (``tests/test_env_parts.py``), at a fraction of the cost; the samples the
reused rays see (coverage) come from a table computed with the library.
"""

from __future__ import annotations

import numpy as np

from inspect_env.env.coverage import Coverage
from inspect_env.lidar import Lidar, RayHits, Scan
from inspect_env.station import Station

RECAST_FACTOR = 1.25
"""Site radii around a site centre inside which rays are recast (the displaced region is
``r < R``; faces touching it reach at most one refined edge, below ``R / 5``, beyond)."""

RECAST_MARGIN = 0.02
"""Extra recast distance, metres."""


class Scanner:
    """Takes the environment's scans and says which surface samples each one saw.

    With the nominal hits of a library viewpoint (and no sensor pose error), only rays near
    damage are cast and the samples seen by the other rays come from the library's table;
    otherwise every ray is cast. Either way the result is the same scan.
    """

    def __init__(self, lidar: Lidar, coverage: Coverage) -> None:
        self.lidar = lidar
        self.coverage = coverage

    def scan(
        self,
        station: Station,
        rng: np.random.Generator | None,
        nominal: RayHits | None = None,
        nominal_samples: np.ndarray | None = None,
    ) -> tuple[Scan, np.ndarray]:
        """A scan from the arm's current pose and the indices of the samples it saw.

        ``nominal`` / ``nominal_samples``: the undamaged hits of every ray from this pose and
        the (R, NEIGHBOURS) samples each sees (:class:`ViewpointLibrary`); used only without
        sensor pose error.
        """
        lidar = self.lidar
        origin, rotation = station.sensor_pose()
        if nominal is None or lidar.config.has_pose_error:
            true_origin, true_rotation = lidar.true_pose(origin, rotation, rng)
            hits = lidar.cast(station, true_origin, true_rotation)
            scan = lidar.finish(station, hits, true_origin, true_rotation, rng, origin, rotation)
            return scan, self._seen(scan, hits, np.ones(lidar.config.n_rays, dtype=bool))
        assert nominal_samples is not None  # passed with nominal
        recast = recast_rays(lidar, station, nominal, origin, rotation)
        hits = nominal
        if len(recast):
            fresh = lidar.cast(station, origin, rotation, recast)
            geom, dist, normal = nominal.geom_id.copy(), nominal.dist.copy(), nominal.normal.copy()
            geom[recast], dist[recast], normal[recast] = fresh.geom_id, fresh.dist, fresh.normal
            hits = RayHits(nominal.index, geom, dist, normal)
        scan = lidar.finish(station, hits, origin, rotation, rng)
        fresh_ray = np.zeros(lidar.config.n_rays, dtype=bool)
        fresh_ray[recast] = True
        known = scan.ray_index[~fresh_ray[scan.ray_index]]
        from_table = nominal_samples[known].ravel()
        seen = self._seen(scan, hits, fresh_ray)
        return scan, np.concatenate([from_table[from_table >= 0], seen])

    def _seen(self, scan: Scan, hits: RayHits, rays: np.ndarray) -> np.ndarray:
        """Samples seen by the scan's returns whose rays are marked in ``rays`` (R,) bool."""
        pick = rays[scan.ray_index]
        index = scan.ray_index[pick]
        assert scan.true_sensor_rotation is not None  # Scan.__post_init__ fills it
        directions = self.lidar.directions_sensor[index] @ scan.true_sensor_rotation.T
        true_hits = scan.true_sensor_position + directions * hits.dist[index, None]
        return self.coverage.seen_by(true_hits, scan.component_id[pick])


def recast_rays(
    lidar: Lidar, station: Station, nominal: RayHits, origin: np.ndarray, rotation: np.ndarray
) -> np.ndarray:
    """Indices of the rays whose nominal hit lies near a damage site (on its component)."""
    if not station.sites:
        return np.zeros(0, dtype=np.int32)
    component = np.where(nominal.geom_id >= 0, station.geom_component[nominal.geom_id], -1)
    near = np.zeros(len(component), dtype=bool)
    candidates = np.flatnonzero(np.isin(component, station.site_component))
    if len(candidates) == 0:
        return np.zeros(0, dtype=np.int32)
    directions = lidar.directions_sensor[candidates] @ rotation.T
    hits = origin + directions * nominal.dist[candidates, None]
    for site in station.sites:
        mine = component[candidates] == site.component_id
        reach = RECAST_FACTOR * site.radius + RECAST_MARGIN
        close = np.einsum("ij,ij->i", hits - site.center_world, hits - site.center_world)
        near[candidates[mine & (close < reach * reach)]] = True
    return np.flatnonzero(near).astype(np.int32)

"""Ray casting against a station with ``mj_multiRay``: exact shapes first, meshes near damage.

With ``surfaces="exact"`` (the default) a cast takes two passes:

1. every ray against the components' exact nominal shapes (:data:`~inspect_env.station.
   NOMINAL_GROUP`: MuJoCo's box and cylinder, the nominal mesh of cones and pyramids), which
   costs a fraction of a mesh cast (no triangle BVH to walk for boxes and cylinders);
2. the rays whose first hit lies on a damaged component within :data:`RECAST_FACTOR` x a
   site's radius (plus :data:`RECAST_MARGIN`) of its centre, again against the damaged
   meshes (:data:`~inspect_env.station.STATION_GROUP`).

Damage only ever moves a surface *inward* (``inspect_env.damage``), and a mesh's cylinder is a
polygon inside the exact one, so a ray whose nominal hit lies away from every site hits the
same place on the nominal surface; near a site it sees the crater. The difference to casting
every ray against the meshes (``surfaces="mesh"``, the reference) is the tessellation: at most
``shapes.SAGITTA`` (0.5 mm) on cylinders away from damage, where the exact cylinder's smooth
normal replaces a facet's (docs/simulation.md).

Large casts are split into :data:`RAY_THREADS` contiguous parts cast at once on threads
(MuJoCo's Python binding releases the GIL in ``mj_multiRay``; each thread casts on its own
``MjData`` holding the station's geom poses). Every ray's hit depends on that ray alone, so
the result is the same bit for bit whatever the split or the thread count.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

from inspect_env.station import NOMINAL_GROUP, STATION_GROUP, Station

SURFACES = ("exact", "mesh")
"""What rays hit: ``"exact"`` nominal shapes with the damaged meshes near damage, or ``"mesh"``
every component's (damaged) triangle mesh."""

RAY_THREADS = min(2, os.cpu_count() or 1)
"""Threads a large cast is split over (the parts are joined in ray order)."""

MIN_RAYS_PER_THREAD = 2048
"""Casts smaller than this per thread (recasts near damage) stay on the calling thread."""

RECAST_FACTOR = 1.25
"""Site radii around a site centre inside which rays are cast against the meshes (the
displaced region is ``r < R``; faces touching it reach at most one refined edge, below
``R / 5``, beyond)."""

RECAST_MARGIN = 0.02
"""Extra recast distance, metres."""


@dataclass(frozen=True)
class Hits:
    """Per ray: the station geom hit (its :data:`STATION_GROUP` mesh geom, -1 for none), the
    distance along the ray (metres, -1 for none) and the surface normal (world frame)."""

    geom_id: np.ndarray  # (n,) int32
    dist: np.ndarray  # (n,) float64
    normal: np.ndarray  # (n, 3) float64


def cast_rays(
    station: Station,
    origin: np.ndarray,
    directions: np.ndarray,
    cutoff: float,
    surfaces: str = "exact",
    threads: int = RAY_THREADS,
) -> Hits:
    """Cast rays from one origin at the station's geoms (never the arm's).

    Parameters
    ----------
    station : the world, its geom poses current (``Station.set_arm`` keeps them so).
    origin : (3,) world frame.
    directions : (n, 3) unit directions, world frame.
    cutoff : nothing farther than this is hit, metres.
    surfaces : one of :data:`SURFACES`.
    threads : most threads to cast on.
    """
    if surfaces not in SURFACES:
        raise ValueError(f"surfaces must be one of {SURFACES}, got {surfaces!r}")
    if not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    if surfaces == "mesh":
        return _multi_ray(station, origin, directions, STATION_GROUP, cutoff, threads)
    hits = _multi_ray(station, origin, directions, NOMINAL_GROUP, cutoff, threads)
    component, geom = _nominal_lookup(station)
    component = component[hits.geom_id]  # -1 (no hit) reads the last entry, -1
    hits.geom_id[:] = geom[hits.geom_id]
    recast = near_damage(station, component, origin, directions, hits.dist)
    if len(recast):
        fresh = _multi_ray(station, origin, directions[recast], STATION_GROUP, cutoff, threads)
        hits.geom_id[recast], hits.dist[recast] = fresh.geom_id, fresh.dist
        hits.normal[recast] = fresh.normal
    return hits


def near_damage(
    station: Station,
    component: np.ndarray,
    origin: np.ndarray,
    directions: np.ndarray,
    dist: np.ndarray,
) -> np.ndarray:
    """Indices of the rays whose hit lies on a damaged component within :data:`RECAST_FACTOR`
    x a site's radius plus :data:`RECAST_MARGIN` of the site's centre, ascending.

    ``component`` (n,) is each ray's hit component (-1 for none); the rays run from ``origin``
    along ``directions`` (n, 3, world frame) for ``dist`` (n,) metres.
    """
    if not station.sites:
        return np.zeros(0, dtype=np.int32)
    damaged = np.zeros(len(station.components) + 1, dtype=bool)  # the last: no hit (-1)
    damaged[station.site_component] = True
    candidates = np.flatnonzero(damaged[component]).astype(np.int32)
    points = origin + np.take(directions, candidates, 0) * np.take(dist, candidates)[:, None]
    mine = np.take(component, candidates)
    near = np.zeros(len(candidates), dtype=bool)
    for site in station.sites:
        offset = points - site.center_world
        reach = RECAST_FACTOR * site.radius + RECAST_MARGIN
        close = np.einsum("ij,ij->i", offset, offset) < reach * reach
        near |= close & (mine == site.component_id)
    return candidates[near]


def _nominal_lookup(station: Station) -> tuple[np.ndarray, np.ndarray]:
    """Per geom of the station's model, plus a last entry -1 for "no hit": the component of
    a nominal shape and that component's mesh geom (-1 for every other geom)."""
    component = np.full(station.model.ngeom + 1, -1, dtype=np.int32)
    component[station.nominal_geom] = np.arange(len(station.nominal_geom), dtype=np.int32)
    geom = np.full(station.model.ngeom + 1, -1, dtype=np.int32)
    geom[station.nominal_geom] = station.component_geom
    return component, geom


def _multi_ray(
    station: Station,
    origin: np.ndarray,
    directions: np.ndarray,
    group: int,
    cutoff: float,
    threads: int,
) -> Hits:
    """One geom group's hits: ``mj_multiRay`` over up to ``threads`` contiguous parts."""
    n = len(directions)
    vec = directions.ravel()
    geomid = np.empty(n, dtype=np.int32)
    dist = np.empty(n, dtype=np.float64)
    normal = np.empty(3 * n, dtype=np.float64)
    mask = np.zeros(6, dtype=np.uint8)
    mask[group] = 1
    parts = max(1, min(threads, n // MIN_RAYS_PER_THREAD))
    bounds = np.linspace(0, n, parts + 1).astype(int)
    datas = [station.data]

    def cast_part(k: int) -> None:
        lo, hi = bounds[k], bounds[k + 1]
        if hi > lo:
            mujoco.mj_multiRay(
                station.model,
                datas[k],
                origin,
                vec[3 * lo : 3 * hi],
                mask,
                1,
                -1,
                geomid[lo:hi],
                dist[lo:hi],
                normal[3 * lo : 3 * hi],
                hi - lo,
                cutoff,
            )

    if parts == 1:
        cast_part(0)
    else:
        with _lock:
            datas = [station.data, *_worker_data(station, parts - 1)]
            futures = [_pool(parts - 1).submit(cast_part, k) for k in range(1, parts)]
            cast_part(0)
            for future in futures:
                future.result()
    return Hits(geomid, dist, normal.reshape(n, 3))


_pools: dict[tuple[int, int], ThreadPoolExecutor] = {}
_workers: dict[int, tuple[mujoco.MjModel, list[mujoco.MjData]]] = {}
_lock = threading.Lock()  # one threaded cast at a time: they share the worker MjData


def _pool(workers: int) -> ThreadPoolExecutor:
    """This process's ray-casting threads (made on first use, again after a fork)."""
    key = (os.getpid(), workers)
    if key not in _pools:
        _pools[key] = ThreadPoolExecutor(workers, thread_name_prefix="lidar")
    return _pools[key]


def _worker_data(station: Station, count: int) -> list[mujoco.MjData]:
    """``count`` private ``MjData`` of the station's model holding its current geom and body
    poses (all ``mj_multiRay`` reads), for casting on other threads."""
    if count == 0:
        return []
    model, datas = _workers.get(count, (None, []))
    if model is not station.model:
        datas = [mujoco.MjData(station.model) for _ in range(count)]
        _workers.clear()  # one station at a time: the last one scanned
        _workers[count] = (station.model, datas)
    source = station.data
    for data in datas:
        for name in ("geom_xpos", "geom_xmat", "xpos", "xmat", "xipos", "ximat"):
            getattr(data, name)[:] = getattr(source, name)
    return datas

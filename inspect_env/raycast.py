"""Ray casting against a station with ``mj_multiRay``: exact shapes first, meshes near damage.

With ``surfaces="nominal"`` (the default) a cast takes two passes:

1. every ray against the components' exact nominal shapes (``Station.ray_model``, see
   :func:`~inspect_env.station.nominal_model`: MuJoCo's box and cylinder, the nominal mesh of
   cones and pyramids, and nothing else), which costs a fraction of a mesh cast: no triangle
   BVH to walk for boxes and cylinders, and no arm geoms to skip for every ray;
2. the rays whose first hit lies on a damaged component within :data:`RECAST_FACTOR` x a
   site's radius (plus :data:`RECAST_MARGIN`) of its centre, again against the station's
   damaged meshes (:data:`~inspect_env.station.STATION_GROUP` of ``Station.model``).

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

from inspect_env.station import STATION_GROUP, Station

SURFACES = ("nominal", "mesh")
"""What rays hit: ``"nominal"``, the components' nominal shapes (exact boxes and cylinders) with
the damaged meshes near damage, or ``"mesh"``, every component's (damaged) triangle mesh."""

RAY_THREADS = min(2, os.cpu_count() or 1)
"""Threads a large cast is split over (the parts are joined in ray order)."""

MIN_RAYS_PER_THREAD = 4096
"""Casts smaller than this per thread (recasts near damage) stay on the calling thread."""

RECAST_FACTOR = 1.2
"""Site radii around a site centre inside which rays are cast against the meshes: the
displaced region is ``r < R`` and the faces touching it reach at most one refined edge
(``cell_size / 4 <= 0.175 R``) beyond. Within the environment's own recast rule
(``inspect_env.env.scanning``, 1.25 R + 2 cm), so its scans equal full ones."""

RECAST_MARGIN = 0.005
"""Extra recast distance, metres: where an oblique ray crosses the exact surface above a
mesh face lies up to ``SAGITTA * tan(80 deg)`` (2.8 mm) beside the face."""


@dataclass(frozen=True)
class Hits:
    """Per ray: the station geom hit (its :data:`STATION_GROUP` mesh geom, -1 for none), the
    distance along the ray (metres, -1 for none) and the surface normal (world frame)."""

    geom_id: np.ndarray  # (n,) int32
    dist: np.ndarray  # (n,) float64
    normal: np.ndarray  # (n, 3) float64
    recast: np.ndarray | None = None
    """(n,) bool with ``surfaces="nominal"``: the rays cast again on the meshes. Every ray
    whose hit lies within a site's radius is one of them."""


def cast_rays(
    station: Station,
    origin: np.ndarray,
    directions: np.ndarray,
    cutoff: float,
    surfaces: str = "nominal",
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
    meshes = (station.model, station.data)
    if surfaces == "mesh":
        return _cut(_multi_ray(*meshes, origin, directions, cutoff, threads), cutoff)
    hits = _multi_ray(station.ray_model, station.ray_data, origin, directions, cutoff, threads)
    component = hits.geom_id.copy()  # the nominal model's geom i is component i
    geom = np.append(station.component_geom, -1)  # -1 (no hit) reads the last entry
    hits.geom_id[:] = geom[component]
    recast = near_damage(station, component, origin, directions, hits.dist)
    recast_mask = np.zeros(len(component), dtype=bool)
    recast_mask[recast] = True
    hits = Hits(hits.geom_id, hits.dist, hits.normal, recast_mask)
    if len(recast):
        fresh = _multi_ray(*meshes, origin, directions[recast], cutoff, threads)
        hits.geom_id[recast], hits.dist[recast] = fresh.geom_id, fresh.dist
        hits.normal[recast] = fresh.normal
    return _cut(hits, cutoff)


def _cut(hits: Hits, cutoff: float) -> Hits:
    """No hit beyond the cutoff (``mj_multiRay`` uses it only to skip far geoms)."""
    far = hits.dist > cutoff
    if far.any():
        hits.geom_id[far], hits.dist[far], hits.normal[far] = -1, -1.0, 0.0
    return hits


def near_damage(
    station: Station,
    component: np.ndarray,
    origin: np.ndarray,
    directions: np.ndarray,
    dist: np.ndarray,
) -> np.ndarray:
    """Indices of the rays whose hit lies on a damaged component within :data:`RECAST_FACTOR`
    x a site's radius plus :data:`RECAST_MARGIN` of the site's centre, ascending (arguments
    as :func:`site_near`)."""
    near = site_near(station, component, origin, directions, dist, RECAST_FACTOR, RECAST_MARGIN)
    return np.flatnonzero(near >= 0).astype(np.int32)


def site_near(
    station: Station,
    component: np.ndarray,
    origin: np.ndarray,
    directions: np.ndarray,
    dist: np.ndarray,
    factor: float = 1.0,
    margin: float = 0.0,
) -> np.ndarray:
    """Per ray, the index into ``station.sites`` of the site whose centre lies closer than
    ``factor`` x its radius + ``margin`` to the ray's hit, on the site's component; -1 for
    none (sites lie apart, so at most one is that close for ``factor`` <= 1.25).

    ``component`` (n,) is each ray's hit component (-1 for none); the rays run from ``origin``
    along the unit ``directions`` (n, 3, world frame) for ``dist`` (n,) metres.
    """
    out = np.full(len(component), -1, dtype=np.int32)
    if not station.sites:
        return out
    damaged = np.zeros(len(station.components) + 1, dtype=bool)  # the last: no hit (-1)
    damaged[station.site_component] = True
    candidates = np.flatnonzero(damaged[component])
    if len(candidates) == 0:
        return out
    t = np.take(dist, candidates)
    rays = np.take(directions, candidates, 0)
    mine = np.take(component, candidates)
    for k, site in enumerate(station.sites):  # 1-D work per site: cheaper than (n, S) arrays
        offset = origin - site.center_world
        reach = factor * site.radius + margin
        # |o + t d - c|^2 = |o - c|^2 + t (2 d.(o - c) + t) for a unit d
        d2 = offset @ offset + t * (2 * (rays @ offset) + t)
        out[candidates[(d2 < reach * reach) & (mine == site.component_id)]] = k
    return out


def _multi_ray(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    origin: np.ndarray,
    directions: np.ndarray,
    cutoff: float,
    threads: int,
) -> Hits:
    """Hits on the :data:`STATION_GROUP` geoms of a model whose geom poses ``data`` holds:
    ``mj_multiRay`` over up to ``threads`` contiguous parts."""
    n = len(directions)
    vec = directions.ravel()
    geomid = np.empty(n, dtype=np.int32)
    dist = np.empty(n, dtype=np.float64)
    normal = np.empty(3 * n, dtype=np.float64)
    mask = np.zeros(6, dtype=np.uint8)
    mask[STATION_GROUP] = 1
    parts = max(1, min(threads, n // MIN_RAYS_PER_THREAD))
    bounds = [n * k // parts for k in range(parts + 1)]
    datas = [data]

    def cast_part(k: int) -> None:
        lo, hi = bounds[k], bounds[k + 1]
        if hi > lo:
            mujoco.mj_multiRay(
                model,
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
            datas = [data, *_worker_data(model, data, parts - 1)]
            futures = [_pool(parts - 1).submit(cast_part, k) for k in range(1, parts)]
            cast_part(0)
            for future in futures:
                future.result()
    return Hits(geomid, dist, normal.reshape(n, 3))


_pools: dict[tuple[int, int], ThreadPoolExecutor] = {}
_workers: dict[int, tuple[mujoco.MjModel, list[mujoco.MjData]]] = {}  # by id(model)
_lock = threading.Lock()  # one threaded cast at a time: they share the worker MjData


def _pool(workers: int) -> ThreadPoolExecutor:
    """This process's ray-casting threads (made on first use, again after a fork)."""
    key = (os.getpid(), workers)
    if key not in _pools:
        _pools[key] = ThreadPoolExecutor(workers, thread_name_prefix="lidar")
    return _pools[key]


def _worker_data(model: mujoco.MjModel, source: mujoco.MjData, count: int) -> list[mujoco.MjData]:
    """``count`` private ``MjData`` of ``model`` holding the geom and body poses of ``source``
    (all ``mj_multiRay`` reads), for casting on other threads."""
    held_model, datas = _workers.get(id(model), (None, []))
    if held_model is not model or len(datas) < count:
        if len(_workers) >= 4:  # the last few models scanned (a station's two)
            _workers.clear()
        datas = [mujoco.MjData(model) for _ in range(count)]
        _workers[id(model)] = (model, datas)
    datas = datas[:count]
    for data in datas:
        for name in ("geom_xpos", "geom_xmat", "xpos", "xmat", "xipos", "ximat"):
            getattr(data, name)[:] = getattr(source, name)
    return datas

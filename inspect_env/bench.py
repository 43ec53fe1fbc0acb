"""Benchmarks of the simulation core, side by side in one run (``python -m inspect_env bench``).

Figures printed:

* LiDAR rays/s end to end (``Lidar.scan``: transform, raycast, noise, dropout, ground-truth
  labels) on :data:`~inspect_env.lidar.RAY_THREADS` threads and on one, the same scan cast
  against every mesh (``LidarConfig(surfaces="mesh")``), and a bare ``mujoco.mj_multiRay``
  call on the meshes with the same rays;
* the same rays cast by Embree (trimesh + embreex, the ``dev`` extra) on the same (damaged,
  world-frame) meshes, giving what ``Lidar.cast`` gives (hit, distance, normal): the reference
  (target: the scan end to end is at least as fast); the number of rays whose hit differs
  and the largest range difference on the returns both keep;
* ``build_station`` wall time with 3 damage sites (target median <= 150 ms);
* how deep the LiDAR's damage returns lie below the nominal surface, per tier.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import mujoco
import numpy as np
import trimesh

from detector.constants import DAMAGE_TIERS, TIER_CODES
from inspect_env.damage import DamageConfig
from inspect_env.layout import load_layout
from inspect_env.lidar import RAY_THREADS, Lidar, LidarConfig
from inspect_env.station import STATION_GROUP, Station, build_station
from inspect_env.viewpoints import find_view


@dataclass(frozen=True)
class Timing:
    """Seconds per call over repeats: median and the interquartile range."""

    median: float
    q25: float
    q75: float


def time_calls(
    fn: Callable[[], object],
    repeats: int,
    warmup: int = 2,
    clock: Callable[[], float] = time.perf_counter,
) -> Timing:
    """Time ``fn`` ``repeats`` times after ``warmup`` untimed calls (wall time; pass
    ``clock=time.process_time`` for this process's CPU time, which other jobs on the same
    cores disturb far less)."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = clock()
        fn()
        samples.append(clock() - start)
    q25, median, q75 = np.percentile(samples, [25, 50, 75])
    return Timing(float(median), float(q25), float(q75))


def _scan_pose(station: Station) -> None:
    """Point the LiDAR at the habitat's first damage site (a typical inspection view)."""
    site = station.sites[0]
    q = find_view(station, site.center_world, site.normal_world)
    if q is None:
        raise RuntimeError("benchmark: no reachable view of the first damage site")
    station.set_arm(q)


def lidar_figures(station: Station, config: LidarConfig, repeats: int) -> dict[str, float]:
    """Seconds per scan of ``Lidar.scan`` (threaded and one thread; on every mesh), a bare
    ``mj_multiRay`` on the meshes and Embree on the same rays (NaN without embreex), wall
    time; ``*_cpu_s``: CPU time of the one-thread scan and of Embree."""
    lidar, single = Lidar(config), Lidar(config, threads=1)
    mesh = Lidar(replace(config, surfaces="mesh"))
    rng = np.random.default_rng(0)
    origin, rotation = station.sensor_pose()
    vec = (lidar.directions_sensor @ rotation.T).ravel()
    n = config.n_rays
    geomid, dist, normal = np.empty(n, np.int32), np.empty(n), np.empty(3 * n)
    group = np.zeros(6, np.uint8)
    group[STATION_GROUP] = 1

    def bare() -> None:
        mujoco.mj_multiRay(
            station.model,
            station.data,
            origin,
            vec,
            group,
            1,
            -1,
            geomid,
            dist,
            normal,
            n,
            config.max_range,
        )

    embree = _embree_caster(station, origin, vec.reshape(-1, 3), config.max_range)
    calls = {
        "bare_s": bare,
        "scan_s": lambda: lidar.scan(station, rng),
        "scan1_s": lambda: single.scan(station, rng),
        "mesh_s": lambda: mesh.scan(station, rng),
        **({"embree_s": embree} if embree else {}),
    }
    # one thread's CPU time too: a fairer comparison while other jobs share the cores
    cpu = {"scan1_cpu_s": calls["scan1_s"], **({"embree_cpu_s": embree} if embree else {})}
    calls.update(cpu)
    # interleaved in rounds, each in another order, so that machine noise hits all alike
    samples: dict[str, list[float]] = {name: [] for name in calls}
    names = list(calls)
    for k in range(10):
        for name in names[k % len(names) :] + names[: k % len(names)]:
            clock = time.process_time if name in cpu else time.perf_counter
            timing = time_calls(calls[name], max(1, repeats // 10), warmup=1, clock=clock)
            samples[name].append(timing.median)
    out: dict[str, float] = {name: float(np.median(t)) for name, t in samples.items()}
    out.setdefault("embree_s", float("nan"))
    out.setdefault("embree_cpu_s", float("nan"))
    out["rays"] = n
    out["returns"] = len(lidar.scan(station, rng))
    out["differ"] = out["max_dist_mm"] = float("nan")
    if embree:
        hit, dist, normal = embree()
        mine = lidar.cast(station, origin, rotation)
        near = (mine.geom_id >= 0) & (mine.dist <= config.max_range)
        out["differ"] = int(np.count_nonzero(near != hit))
        facing = -np.einsum("ij,ij->i", normal, vec.reshape(-1, 3)) >= np.cos(config.max_incidence)
        both = near & hit & facing  # returns both keep (not grazing)
        out["max_dist_mm"] = 1e3 * float(np.abs(mine.dist - dist)[both].max(initial=0.0))
    return out


def _embree_caster(
    station: Station, origin: np.ndarray, directions: np.ndarray, max_range: float
) -> Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """Embree on the station's world-frame meshes: per ray, whether it hits within range, the
    distance and the normal (what ``Lidar.cast`` returns); None without embreex."""
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError:
        return None
    parts = [
        trimesh.Trimesh(c.to_world(m.vertices), m.faces, process=False)
        for c, m in zip(station.components, station.meshes, strict=True)
    ]
    world = trimesh.util.concatenate(parts)
    assert isinstance(world, trimesh.Trimesh)  # as its parts are
    caster = RayMeshIntersector(world)
    origins = np.repeat(origin[None], len(directions), 0)
    face_normals = world.face_normals

    def cast() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tri, ray, where = caster.intersects_id(
            origins, directions, multiple_hits=False, return_locations=True
        )
        dist = np.full(len(directions), np.inf)
        dist[ray] = np.linalg.norm(where - origin, axis=1)
        normal = np.zeros((len(directions), 3))
        normal[ray] = face_normals[tri]
        return dist <= max_range, dist, normal

    cast()  # builds its BVH, untimed
    return cast


def build_figures(repeats: int, n_sites: int = 3) -> Timing:
    """``build_station`` time on ``gateway-mock`` with new damage each call."""
    layout = load_layout("gateway-mock")
    seeds = iter(range(10_000))
    return time_calls(
        lambda: build_station(layout, DamageConfig(n_sites=n_sites), next(seeds)), repeats
    )


def damage_depth_figures(stations: int = 8) -> dict[str, np.ndarray]:
    """Depth below the nominal surface of the returns on damage, per tier, metres.

    Random stations (layout seeds 100...), 4 sites each, every site viewed once from a
    reachable stand-off with the default (noisy) LiDAR: how visible each tier is.
    """
    from inspect_env.nominal import nominal_depth
    from inspect_env.procedural import random_layout

    rng = np.random.default_rng(0)
    lidar = Lidar(LidarConfig())
    result = {}
    for tier in DAMAGE_TIERS:
        depths = []
        for j in range(stations):
            layout = random_layout(np.random.default_rng(100 + j))
            station = build_station(layout, DamageConfig(n_sites=4, tier=tier), seed=j)
            for site in station.sites:
                q = find_view(station, site.center_world, site.normal_world, (3.0, 2.0, 4.0))
                if q is None:
                    continue
                station.set_arm(q)
                scan = lidar.scan(station, rng)
                depths.append(nominal_depth(station, scan)[scan.site_id >= 0])
        result[tier] = np.concatenate(depths)
    return result


def nominal_ceiling(stations: int = 24, top_k: int = 10) -> dict[str, tuple[float, float]]:
    """Detection with the nominal model (true depth below the CAD surface) on captures.

    Segments of held-out capture stations (``CaptureConfig(seed=2)``, the layout of
    ``inspect_env.captures``) scored by the mean of their ``top_k`` deepest returns: the
    ceiling a learned detector approaches. Returns (AUROC, recall at 5 % FPR) per tier and
    ``"per_point"`` (AUROC, nan).
    """
    from detector.metrics import auroc, tpr_at_fpr
    from inspect_env.captures import CaptureConfig, segments, station_scans
    from inspect_env.nominal import nominal_depth

    config = CaptureConfig(stations=stations, seed=2)
    scores, damaged, tiers, point_scores, point_labels = [], [], [], [], []
    for j in range(stations):
        for station, scan, tier in station_scans(config, j):
            depth = nominal_depth(station, scan)
            for _, mine in segments(config, scan):
                on_damage = scan.site_id[mine] >= 0
                scores.append(np.sort(depth[mine])[-top_k:].mean())
                damaged.append(on_damage.sum() >= config.min_damage_points)
                tiers.append(tier)
                point_scores.append(depth[mine])
                point_labels.append(on_damage)
    s, d, t = np.array(scores), np.array(damaged), np.array(tiers)
    result = {}
    for code, name in enumerate(TIER_CODES):
        if code == 0:
            continue  # "none": the undamaged segments
        keep = ~d | (t == code)
        if (d & (t == code)).any():
            result[name] = (auroc(s[keep], d[keep]), tpr_at_fpr(s[keep], d[keep]))
    result["per_point"] = (
        auroc(np.concatenate(point_scores), np.concatenate(point_labels)),
        float("nan"),
    )
    return result


def run(repeats: int = 50) -> list[str]:
    """Run every benchmark and return the report lines (also printed by the CLI)."""
    lines = ["inspect_env benchmark (gateway-mock, medium damage)"]
    station = build_station(load_layout("gateway-mock"), DamageConfig(n_sites=3), seed=0)
    _scan_pose(station)
    lines.append(
        f"{'LiDAR rays':>10} {'scan rays/s':>12} {'1 thread':>10} {'mesh scan':>10} "
        f"{'bare mesh':>10} {'Embree':>10} {'scan/Embree':>12} {'1 thr/Embree':>12} "
        f"{'hits differ':>12} {'max dr mm':>10}"
    )
    for rows, cols in ((64, 64), (128, 128)):
        f = lidar_figures(station, LidarConfig(rows=rows, cols=cols), repeats)
        lines.append(
            f"{f['rays']:>10d} {f['rays'] / f['scan_s']:>12,.0f} "
            f"{f['rays'] / f['scan1_s']:>10,.0f} {f['rays'] / f['mesh_s']:>10,.0f} "
            f"{f['rays'] / f['bare_s']:>10,.0f} {f['rays'] / f['embree_s']:>10,.0f} "
            f"{f['embree_s'] / f['scan_s']:>12.2f} {f['embree_s'] / f['scan1_s']:>12.2f} "
            f"{f['differ']:>12.0f} {f['max_dist_mm']:>10.2f}"
        )
        lines.append(
            f"{'':>10} CPU time, one thread: scan {f['rays'] / f['scan1_cpu_s']:,.0f} rays/s, "
            f"Embree {f['rays'] / f['embree_cpu_s']:,.0f} rays/s, scan/Embree "
            f"{f['embree_cpu_s'] / f['scan1_cpu_s']:.2f}"
        )
    lines.append(
        f"  scan: Lidar.scan end to end on {RAY_THREADS} threads (exact shapes, meshes near "
        "damage); mesh scan: the same on every mesh; bare mesh: one mj_multiRay on the meshes; "
        "Embree: trimesh + embreex on the meshes"
    )
    build = build_figures(max(5, repeats // 3))
    lines.append(
        f"build_station, 3 damage sites: median {build.median * 1e3:.0f} ms "
        f"(IQR {build.q25 * 1e3:.0f}-{build.q75 * 1e3:.0f} ms)"
    )
    lines.append("depth of damage returns below nominal (default LiDAR, 8 random stations):")
    for tier, depth in damage_depth_figures().items():
        p10, p50, p90 = 1000 * np.percentile(depth, [10, 50, 90])
        lines.append(
            f"  {tier:<6} {len(depth):>5} returns: median {p50:.1f} mm "
            f"(10th-90th percentile {p10:.1f}-{p90:.1f} mm)"
        )
    lines.append("nominal-model ceiling on held-out capture segments (top-10 depth):")
    for name, (area, recall) in nominal_ceiling().items():
        extra = "" if name == "per_point" else f", recall at 5% FPR {recall:.1%}"
        lines.append(f"  {name:<9} AUROC {area:.4f}{extra}")
    return lines

"""Benchmarks of the simulation core, side by side in one run (``python -m inspect_env bench``).

Figures printed:

* LiDAR rays/s end to end (``Lidar.scan``: transform, raycast, noise, dropout, ground-truth
  labels) against a bare ``mujoco.mj_multiRay`` call on the same model and rays (target >= 0.8);
* the same rays cast with trimesh's ray caster on the same (damaged, world-frame) meshes
  (target: the LiDAR is faster);
* ``build_station`` wall time with 3 damage sites (target median <= 150 ms);
* how deep the LiDAR's damage returns lie below the nominal surface, per tier.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

from inspect_env.damage import DamageConfig
from inspect_env.layout import load_layout
from inspect_env.lidar import Lidar, LidarConfig
from inspect_env.station import STATION_GROUP, Station, build_station
from inspect_env.viewpoints import find_view

TRIMESH_RAYS = 128
"""Rays given to trimesh's (embree-less) ray caster; its time is scaled to the full scan."""


@dataclass(frozen=True)
class Timing:
    """Seconds per call over repeats: median and the interquartile range."""

    median: float
    q25: float
    q75: float


def time_calls(fn: Callable[[], object], repeats: int, warmup: int = 2) -> Timing:
    """Time ``fn`` ``repeats`` times after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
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
    """Rays/s of ``Lidar.scan``, a bare ``mj_multiRay`` and trimesh on the same rays."""
    lidar = Lidar(config)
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

    # interleave the two so that machine noise hits both alike
    bare_t, scan_t = [], []
    for _ in range(5):
        bare_t.append(time_calls(bare, max(1, repeats // 5)).median)
        scan_t.append(time_calls(lambda: lidar.scan(station, rng), max(1, repeats // 5)).median)
    bare_s, scan_s = float(np.median(bare_t)), float(np.median(scan_t))

    world = trimesh.util.concatenate(
        [
            trimesh.Trimesh(c.to_world(m.vertices), m.faces, process=False)
            for c, m in zip(station.components, station.meshes, strict=True)
        ]
    )
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(world)
    caster.intersects_first(origin[None], vec.reshape(-1, 3)[:1])  # builds its tree, untimed
    # trimesh's caster needs memory per ray-triangle candidate (about 1 GB for 256 rays here),
    # so it gets an evenly spread subset of the same rays and is compared per ray
    subset = np.linspace(0, n - 1, TRIMESH_RAYS).astype(int)
    origins = np.repeat(origin[None], len(subset), 0)
    directions = vec.reshape(-1, 3)[subset]
    tri_s = time_calls(
        lambda: caster.intersects_location(origins, directions, multiple_hits=False),
        3,
        warmup=1,
    ).median * (n / len(subset))
    return {
        "rays": n,
        "scan_s": scan_s,
        "bare_s": bare_s,
        "trimesh_s": tri_s,
        "returns": len(lidar.scan(station, rng)),
    }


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
    for tier in ("easy", "medium", "hard"):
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
    for code, name in ((1, "easy"), (2, "medium"), (3, "hard")):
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
        f"{'LiDAR rays':>12} {'scan rays/s':>12} {'bare rays/s':>12} {'ratio':>6} "
        f"{'trimesh rays/s':>15} {'x trimesh':>10}"
    )
    for rows, cols in ((64, 64), (128, 128)):
        f = lidar_figures(station, LidarConfig(rows=rows, cols=cols), repeats)
        lines.append(
            f"{f['rays']:>12d} {f['rays'] / f['scan_s']:>12,.0f} {f['rays'] / f['bare_s']:>12,.0f} "
            f"{f['bare_s'] / f['scan_s']:>6.2f} {f['rays'] / f['trimesh_s']:>15,.0f} "
            f"{f['trimesh_s'] / f['scan_s']:>10.1f}"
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

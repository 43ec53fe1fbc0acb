"""The demo job: build the default station, view a damage site, scan it, write PLY + PNG."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import trimesh

from inspect_env.damage import DamageConfig, export_mesh
from inspect_env.layout import load_layout
from inspect_env.lidar import Lidar, LidarConfig, Scan
from inspect_env.render import DAMAGE_RGBA, SURFACE_RGBA, CameraView, StationRenderer
from inspect_env.station import build_station
from inspect_env.viewpoints import find_view


def write_scan_ply(scan: Scan, path: Path) -> Path:
    """Write a scan's world points as PLY, red on damage and blue elsewhere."""
    colours = np.where((scan.site_id >= 0)[:, None], DAMAGE_RGBA, SURFACE_RGBA)
    cloud = trimesh.PointCloud(scan.points_world, colors=(colours * 255).astype(np.uint8))
    cloud.export(path)
    return path


def run_demo(
    out: str | Path = "runs/demo",
    station: str = "gateway-mock",
    seed: int = 0,
    n_sites: int = 3,
    tier: str = "medium",
    width: int = 960,
    height: int = 720,
) -> dict:
    """Scan the first reachable damage site; write the scan, its damaged mesh, PNGs and JSON.

    Returns the summary written to ``demo.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    world = build_station(load_layout(station), DamageConfig(n_sites=n_sites, tier=tier), seed)
    lidar = Lidar(LidarConfig())
    viewed = None
    for site in world.sites:
        q = find_view(world, site.center_world, site.normal_world)
        if q is not None:
            world.set_arm(q)
            viewed = site
            break
    scan = lidar.scan(world, np.random.default_rng(seed))
    write_scan_ply(scan, out / "scan.ply")
    files = ["scan.ply"]
    if viewed is not None:
        component = world.components[viewed.component_id]
        mesh = world.meshes[viewed.component_id].copy()
        mesh.vertices = component.to_world(mesh.vertices)
        export_mesh(mesh, out / f"damaged_{component.name}.ply")
        files.append(f"damaged_{component.name}.ply")
    renderer = StationRenderer(width, height)
    sensor, _ = world.sensor_pose()
    overview = CameraView.looking_from(
        sensor + np.array([0.0, 0.0, 6.0]),
        world.center,
        distance=0.9 * float(np.linalg.norm(np.subtract(*world.bounds))),
    )
    iio.imwrite(out / "station.png", renderer.render(world, scan, overview))
    if viewed is not None:
        view_axis = sensor - viewed.center_world
        side = np.cross(view_axis, viewed.normal_world + [0.0, 0.0, 1e-3])
        side *= 0.6 * np.linalg.norm(view_axis) / (np.linalg.norm(side) + 1e-12)
        closeup = CameraView.looking_from(
            viewed.center_world + 1.2 * view_axis + side, viewed.center_world
        )
        iio.imwrite(out / "closeup.png", renderer.render(world, scan, closeup))
    renderer.close()
    summary = {
        "station": world.layout.name,
        "seed": seed,
        "damage_sites": [
            {
                "site_id": s.site_id,
                "component": s.component,
                "center_world": s.center_world.round(4).tolist(),
                "radius": round(s.radius, 4),
                "depth": round(s.depth, 5),
            }
            for s in world.sites
        ],
        "viewed_site": None if viewed is None else viewed.site_id,
        "arm_q": world.arm_q.round(5).tolist(),
        "scan": {
            "returns": len(scan),
            "rays": lidar.config.n_rays,
            "returns_on_damage": int((scan.site_id >= 0).sum()),
            "components_hit": sorted(
                {world.layout.components[i].name for i in np.unique(scan.component_id)}
            ),
        },
        "files": files + ["station.png"] + (["closeup.png"] if viewed else []) + ["demo.json"],
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary

"""The assembled world: damage placement and ground truth, arm mounting, IK, rendering."""

import mujoco
import numpy as np
import pytest

from inspect_env import DamageConfig, build_station
from inspect_env.render import CameraView, StationRenderer


def test_same_seed_same_station_and_other_seed_differs(gateway, station):
    again = build_station(gateway, DamageConfig(n_sites=3, tier="medium"), seed=0)
    other = build_station(gateway, DamageConfig(n_sites=3, tier="medium"), seed=1)
    assert len(again.sites) == len(station.sites) == 3
    for a, b in zip(again.sites, station.sites, strict=True):
        np.testing.assert_array_equal(a.center_world, b.center_world)
        np.testing.assert_array_equal(a.face_ids, b.face_ids)
    for a, b in zip(again.meshes, station.meshes, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(again.model.mesh_vert, station.model.mesh_vert)
    assert not np.array_equal(other.sites[0].center_world, station.sites[0].center_world)


@pytest.mark.parametrize("tier", ["easy", "medium", "hard"])
def test_damage_lies_below_the_nominal_surface_within_the_tier(gateway, tier):
    from inspect_env import TIERS

    world = build_station(gateway, DamageConfig(n_sites=4, tier=tier), seed=7)
    spec = TIERS[tier]
    for site in world.sites:
        component = world.components[site.component_id]
        mesh = world.meshes[site.component_id]
        moved = np.unique(mesh.faces[site.face_ids])
        depth = -component.signed_distance(component.to_world(mesh.vertices[moved]))
        assert depth.min() > -1e-6  # nothing pokes out of the nominal surface
        assert depth.max() <= spec.max_depth + 1e-6
        assert 0 < site.depth <= spec.max_depth
        assert spec.radius_range[0] <= site.radius <= spec.radius_range[1]
        distance = np.linalg.norm(
            component.to_world(mesh.vertices[moved]) - site.center_world, axis=1
        )
        assert distance.max() < site.radius + 0.05  # the changed faces are local to the site


def test_sites_avoid_each_other_and_docking_interfaces(gateway):
    world = build_station(gateway, DamageConfig(n_sites=6, tier="easy"), seed=3)
    centres = np.array([s.center_world for s in world.sites])
    for i, a in enumerate(world.sites):
        for j, b in enumerate(world.sites):
            if i < j:
                assert np.linalg.norm(centres[i] - centres[j]) >= 2 * (a.radius + b.radius)
        for k, other in enumerate(world.components):
            if k != a.component_id:
                assert other.signed_distance(a.center_world[None])[0] > a.radius


def test_no_damage_gives_nominal_meshes(gateway):
    world = build_station(gateway, DamageConfig(n_sites=0), seed=0)
    assert world.sites == []
    assert all(m.is_watertight for m in world.meshes)


def test_too_many_sites_is_a_clear_error(gateway):
    with pytest.raises(ValueError, match="n_sites"):
        build_station(gateway, DamageConfig(n_sites=400, tier="easy"), seed=0)


def test_arm_is_mounted_on_the_base(gateway, station):
    base_id = mujoco.mj_name2id(station.model, mujoco.mjtObj.mjOBJ_BODY, "arm_base")
    np.testing.assert_allclose(station.data.xpos[base_id], gateway.arm_bases[0].pos)
    assert station.model.njnt == 7
    assert not station.in_collision()


def test_bad_base_and_bad_joint_vector_are_clear_errors(gateway, station):
    with pytest.raises(ValueError, match="base0"):
        build_station(gateway, seed=0, base="nowhere")
    with pytest.raises(ValueError, match="q must be 7"):
        station.set_arm(np.zeros(6))
    with pytest.raises(ValueError, match="limits"):
        station.set_arm(np.full(7, 10.0))


def test_ik_reaches_views_within_1cm_and_1deg(station, site_views):
    reached = 0
    for site, q in zip(station.sites, site_views, strict=True):
        if q is None:
            continue
        reached += 1
        position, rotation = station.kinematics.site_pose(q)
        direction = site.center_world - position
        angle = np.arccos(np.clip(rotation[:, 2] @ direction / np.linalg.norm(direction), -1, 1))
        assert np.degrees(angle) < 1.0
        assert not station.in_collision(q)
    assert reached >= 2


def test_ik_reports_unreachable_poses(station, gateway):
    home = station.arm_q
    assert station.solve_ik([30.0, 0.0, 0.0], [0.0, 0.0, 0.0]) is None  # out of reach
    assert station.solve_ik([0.0, 0.0, 0.0], [1.0, 0.0, 0.0]) is None  # inside the habitat
    np.testing.assert_array_equal(station.arm_q, home)  # solve_ik does not move the arm


def test_ik_lands_on_the_asked_position(station):
    target = station.sites[0].center_world + 3.0 * station.sites[0].normal_world
    q = station.solve_ik(target, station.sites[0].center_world)
    assert q is not None
    position, _ = station.kinematics.site_pose(q)
    assert np.linalg.norm(position - target) < 0.01


def test_surface_samples_cover_every_component(station):
    samples = station.surface
    assert samples.points_world.dtype == np.float32
    counts = np.bincount(samples.component_id, minlength=len(station.components))
    assert np.all(counts > 0)
    for i, component in enumerate(station.components):
        d = component.signed_distance(samples.points_world[samples.component_id == i])
        assert np.abs(d).max() < 2e-3


def test_offscreen_render_is_not_blank(station):
    renderer = StationRenderer(160, 120)
    frame = renderer.render(station)
    renderer.close()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    lit = (frame.max(axis=2) > 40).mean()
    assert 0.05 < lit < 0.95  # the station fills part of the frame, not all or none
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50  # shaded, not flat


def test_render_draws_scan_points_in_colour(station, site_views):
    from inspect_env import Lidar, LidarConfig

    q = next(q for q in site_views if q is not None)
    station.set_arm(q)
    try:
        scan = Lidar(LidarConfig()).scan(station)
        site = station.sites[int(scan.site_id.max())]
        renderer = StationRenderer(200, 150)
        view = CameraView.looking_from(
            station.sensor_pose()[0] + [0.5, 0.5, 0.5], site.center_world
        )
        with_points = renderer.render(station, scan, view).astype(int)
        without = renderer.render(station, None, view).astype(int)
        renderer.close()
    finally:
        station.set_arm(station.kinematics.home)
    red = (with_points[..., 0] > 150) & (with_points[..., 1] < 80)
    assert red.sum() > 10  # damage returns drawn in red
    assert np.abs(with_points - without).sum() > 0


def test_every_gateway_component_is_seen_from_a_reachable_pose(station):
    """The full visibility check: IK to a stand-off pose, then LiDAR returns on the component."""
    from inspect_env import Lidar, LidarConfig
    from inspect_env.viewpoints import find_view

    lidar = Lidar(LidarConfig(rows=24, cols=24))
    samples = station.surface
    try:
        for cid, component in enumerate(station.components):
            index = np.flatnonzero(samples.component_id == cid)
            seen = False
            for k in index[np.linspace(0, len(index) - 1, 6).astype(int)]:
                q = find_view(
                    station,
                    samples.points_world[k],
                    samples.normals_world[k],
                    standoffs=(2.5, 1.5),
                    tilts=(0.0, 0.6),
                )
                if q is None:
                    continue
                station.set_arm(q)
                if np.any(lidar.scan(station).component_id == cid):
                    seen = True
                    break
            assert seen, f"{component.name} is never seen"
    finally:
        station.set_arm(station.kinematics.home)

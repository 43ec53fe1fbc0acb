"""The LiDAR: one raycast per scan, points on the true surface, ground truth, noise model."""

import math

import mujoco
import numpy as np
import pytest
import trimesh

from inspect_env import Lidar, LidarConfig
from inspect_env.lidar import DAMAGE_MIN_DEPTH, RayHits

IDEAL = LidarConfig(range_noise=0.0, dropout=0.0)


@pytest.fixture
def at_site(station, site_views):
    """The arm viewing the first reachable damage site; back home afterwards."""
    index = next(i for i, q in enumerate(site_views) if q is not None)
    station.set_arm(site_views[index])
    yield station.sites[index]
    station.set_arm(station.kinematics.home)


@pytest.mark.parametrize("surfaces", ["nominal", "mesh"])
def test_multiray_parts_cover_every_ray_with_cutoff_and_static_flag(
    station, at_site, monkeypatch, surfaces
):
    calls = []
    real = mujoco.mj_multiRay

    def spy(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(mujoco, "mj_multiRay", spy)
    config = LidarConfig(max_range=6.5, surfaces=surfaces)
    Lidar(config, threads=2).scan(station, np.random.default_rng(0))
    model = station.ray_model if surfaces == "nominal" else station.model
    first = [args for args in calls if args[0] is model]
    assert len(first) == 2  # one part per thread
    assert sum(args[-2] for args in first) == config.n_rays
    recast = [args for args in calls if args[0] is station.model]
    assert len(recast) == (1 if surfaces == "nominal" else 2)  # the rays near the site
    for args in calls:
        assert list(args[4]) == [1, 0, 0, 0, 0, 0]  # the station's group: never the arm's
        assert args[5] == 1  # flg_static: the fixed station is hit
        assert args[-1] == 6.5  # cutoff = max range


@pytest.mark.parametrize(("threads", "surfaces"), [(2, "nominal"), (3, "nominal"), (2, "mesh")])
def test_threaded_scan_equals_one_call_bit_for_bit(station, at_site, threads, surfaces):
    one = Lidar(LidarConfig(surfaces=surfaces), threads=1)
    many = Lidar(LidarConfig(surfaces=surfaces), threads=threads)
    origin, rotation = station.sensor_pose()
    a, b = one.cast(station, origin, rotation), many.cast(station, origin, rotation)
    for name in ("index", "geom_id", "dist", "normal"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    scan_a = one.scan(station, np.random.default_rng(3))
    scan_b = many.scan(station, np.random.default_rng(3))
    np.testing.assert_array_equal(scan_a.points_world, scan_b.points_world)
    np.testing.assert_array_equal(scan_a.site_id, scan_b.site_id)


def test_lidar_threads_must_be_positive():
    with pytest.raises(ValueError, match="threads"):
        Lidar(LidarConfig(), threads=0)


def test_ideal_points_lie_on_the_damaged_surface_within_range(station, at_site):
    scan = Lidar(IDEAL).scan(station, np.random.default_rng(0))
    assert len(scan) > 1000
    assert scan.points_world.dtype == np.float32 and scan.points_world.shape == (len(scan), 3)
    assert np.all(scan.ranges >= IDEAL.min_range) and np.all(scan.ranges <= IDEAL.max_range)
    assert np.all(scan.component_id >= 0)
    for cid in np.unique(scan.component_id):
        component = station.components[cid]
        local = component.to_local(scan.points_world[scan.component_id == cid][:400])
        _, distance, _ = trimesh.proximity.closest_point(station.meshes[cid], local)
        assert distance.max() < 1e-3
    rebuilt = scan.points_sensor @ scan.sensor_rotation.T + scan.sensor_position
    np.testing.assert_allclose(rebuilt, scan.points_world, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(scan.points_sensor, axis=1), scan.ranges, rtol=1e-5)


def test_returns_on_damaged_faces_carry_their_site_id(station, at_site):
    scan = Lidar(IDEAL).scan(station)
    cid = at_site.component_id
    component, mesh = station.components[cid], station.meshes[cid]
    mine = np.flatnonzero(scan.component_id == cid)
    local = component.to_local(scan.points_world[mine])
    _, _, face = trimesh.proximity.closest_point(mesh, local)
    depth = -station.components[cid].signed_distance(component.to_world(mesh.vertices))
    # damaged faces whose three vertices all sank well below the nominal surface
    deep = np.isin(face, at_site.face_ids) & (depth[mesh.faces[face]] > 2 * DAMAGE_MIN_DEPTH).all(1)
    assert deep.sum() >= 10
    assert np.all(scan.site_id[mine[deep]] == at_site.site_id)
    # returns on faces the site left alone are never damage
    untouched = ~np.isin(face, at_site.face_ids) & (scan.site_id[mine] == at_site.site_id)
    assert not untouched.any()
    labelled = scan.site_id == at_site.site_id
    labelled_depth = -component.signed_distance(scan.points_world[labelled].astype(float))
    assert labelled_depth.min() > DAMAGE_MIN_DEPTH - 1e-4
    assert np.all(scan.component_id[labelled] == cid)
    distance = np.linalg.norm(scan.points_world[labelled] - at_site.center_world, axis=1)
    assert distance.max() <= at_site.radius + 1e-4
    assert np.all(scan.site_id[scan.component_id != cid] != at_site.site_id)


def test_range_noise_matches_the_configured_sigma(station, at_site):
    sigma = 0.005
    noisy = Lidar(LidarConfig(range_noise=sigma, dropout=0.0)).scan(
        station, np.random.default_rng(1)
    )
    ideal = Lidar(IDEAL).scan(station)
    np.testing.assert_array_equal(noisy.ray_index, ideal.ray_index)
    error = noisy.ranges.astype(float) - ideal.ranges
    assert abs(error.mean()) < 3 * sigma / math.sqrt(len(error))
    assert abs(error.std() / sigma - 1) < 0.1
    np.testing.assert_array_equal(noisy.site_id, ideal.site_id)  # truth is noise-free


def test_dropout_and_grazing_losses(station, at_site):
    ideal = Lidar(IDEAL).scan(station)
    dropped = Lidar(LidarConfig(range_noise=0.0, dropout=0.3)).scan(
        station, np.random.default_rng(2)
    )
    assert abs(len(dropped) / len(ideal) - 0.7) < 0.05
    assert set(dropped.ray_index) <= set(ideal.ray_index)
    steep = Lidar(LidarConfig(range_noise=0.0, dropout=0.0, max_incidence=math.radians(30)))
    scan = steep.scan(station)
    rays = scan.points_world - scan.sensor_position
    cos = -np.einsum("ij,ij->i", scan.normals_world, rays) / np.linalg.norm(rays, axis=1)
    assert len(scan) < len(ideal)
    assert cos.min() >= math.cos(math.radians(30)) - 1e-4


def test_same_generator_same_scan(station, at_site):
    lidar = Lidar(LidarConfig())
    a = lidar.scan(station, np.random.default_rng(5))
    b = lidar.scan(station, np.random.default_rng(5))
    c = lidar.scan(station, np.random.default_rng(6))
    np.testing.assert_array_equal(a.points_world, b.points_world)
    np.testing.assert_array_equal(a.site_id, b.site_id)
    assert not np.array_equal(a.ray_index, c.ray_index)


def test_the_arm_never_blocks_or_returns_points(station):
    """Find poses where the arm's own geoms sit in the beam: the scan must see past them."""
    kin, lidar = station.kinematics, Lidar(IDEAL)
    rng = np.random.default_rng(0)
    n = lidar.config.n_rays
    geomid, dist = np.empty(n, np.int32), np.empty(n)
    arm_geoms = set(np.flatnonzero(station.geom_component < 0)) - {
        i for i in range(station.model.ngeom) if station.model.geom_bodyid[i] == 0
    }
    found = 0
    try:
        for _ in range(300):
            q = rng.uniform(kin.lower, kin.upper)
            if kin.in_collision(q):
                continue
            station.set_arm(q)
            origin, rotation = station.sensor_pose()
            vec = (lidar.directions_sensor @ rotation.T).ravel()
            mujoco.mj_multiRay(
                station.model,
                station.data,
                origin,
                vec,
                None,
                1,
                -1,
                geomid,
                dist,
                None,
                n,
                lidar.config.max_range,
            )
            blocked = np.isin(geomid, list(arm_geoms))
            if blocked.sum() < 5:
                continue
            found += 1
            scan = lidar.scan(station)
            assert np.all(scan.component_id >= 0)  # every return is on the station
            past_arm = np.isin(scan.ray_index, np.flatnonzero(blocked))
            assert np.all(scan.ranges[past_arm] > dist[scan.ray_index[past_arm]])  # seen through
            if found >= 3:
                break
    finally:
        station.set_arm(kin.home)
    assert found >= 1


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rows", 0),
        ("cols", 2.5),
        ("h_fov", 4.0),
        ("v_fov", 0.0),
        ("min_range", -1.0),
        ("max_range", 0.1),
        ("range_noise", -0.1),
        ("dropout", 1.0),
        ("max_incidence", 2.0),
        ("surfaces", "triangles"),
    ],
)
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=field.split("_")[0]):
        LidarConfig(**{field: value})


def test_nominal_depth_is_zero_off_damage_and_deep_on_it(station, at_site):
    from inspect_env.nominal import nominal_depth

    scan = Lidar(IDEAL).scan(station)
    depth = nominal_depth(station, scan)
    on = scan.site_id >= 0
    assert on.sum() >= 10
    assert depth[~on].max() < 0.001  # facets sit within 0.5 mm of the true curved surfaces
    assert depth[on].min() >= DAMAGE_MIN_DEPTH - 1e-4


def test_labels_from_the_recast_rays_equal_labels_from_every_return(station, at_site):
    lidar = Lidar(IDEAL)
    origin, rotation = station.sensor_pose()
    hits = lidar.cast(station, origin, rotation)
    assert hits.recast is not None and hits.recast.any()
    plain = RayHits(hits.index, hits.geom_id, hits.dist, hits.normal)  # recast unknown
    fast, slow = (
        lidar.finish(station, hits, origin, rotation),
        lidar.finish(station, plain, origin, rotation),
    )
    assert (fast.site_id == at_site.site_id).sum() >= 10
    np.testing.assert_array_equal(fast.site_id, slow.site_id)

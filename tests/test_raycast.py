"""Ray casting on exact shapes with the meshes near damage, against the all-mesh reference."""

import mujoco
import numpy as np
import pytest

from inspect_env import DamageConfig, LidarConfig, build_station, load_layout
from inspect_env.layout import layout_from_dict
from inspect_env.raycast import cast_rays, near_damage
from inspect_env.shapes import SAGITTA

KEEP = ("habitat", "thruster_nozzle", "logistics_block", "sensor_mast")


@pytest.fixture(scope="module")
def small():
    """Four components, one of each shape (cylinder, cone, cube, pyramid), two damage sites."""
    data = load_layout("gateway-mock").to_dict()
    data["name"] = "four-shapes"
    data["components"] = [c for c in data["components"] if c["name"] in KEEP]
    return build_station(layout_from_dict(data), DamageConfig(n_sites=2), seed=3)


def _rays(station, rng, per_view=1500):
    """Views from all round the station at 7 m and from 2.5 m off each damage site, each a
    cone of random rays about the line of sight: (origin, directions) pairs."""
    center = station.center
    around = rng.normal(size=(10, 3))
    views = [(center + 7.0 * a / np.linalg.norm(a), center) for a in around]
    views += [(s.center_world + 2.5 * s.normal_world, s.center_world) for s in station.sites]
    out = []
    for origin, target in views:
        axis = (target - origin) / np.linalg.norm(target - origin)
        d = axis + 0.45 * rng.normal(size=(per_view, 3))
        out.append((origin, d / np.linalg.norm(d, axis=1, keepdims=True)))
    return out


def test_the_ray_model_holds_each_component_s_exact_shape_alone(small):
    model = small.ray_model
    assert model.ngeom == len(small.components) and model.nbody == 1  # no arm
    assert build_station(small.layout, seed=1).ray_model is model  # one per layout
    types = {"cube": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}
    for i, component in enumerate(small.components):
        assert model.geom_type[i] == types.get(component.shape, mujoco.mjtGeom.mjGEOM_MESH)
        assert model.geom_contype[i] == model.geom_conaffinity[i] == 0
        assert model.geom_rgba[i, 3] > 0  # MuJoCo's rays skip transparent geoms
        if component.shape in types:  # (MuJoCo moves a mesh geom to the mesh's centroid)
            np.testing.assert_allclose(small.ray_data.geom_xpos[i], component.pos, atol=1e-9)


def test_exact_hits_match_the_meshes_within_the_tessellation(small):
    rng = np.random.default_rng(0)
    shapes = np.array([c.shape for c in small.components])
    total = differ = 0
    for origin, directions in _rays(small, rng):
        exact = cast_rays(small, origin, directions, 8.0, "nominal")
        mesh = cast_rays(small, origin, directions, 8.0, "mesh")
        total += len(directions)
        differ += np.count_nonzero(exact.geom_id != mesh.geom_id)  # silhouettes only
        same = (exact.geom_id == mesh.geom_id) & (mesh.geom_id >= 0)
        incidence = -np.einsum("ij,ij->i", mesh.normal, directions)
        facing = same & (incidence > np.cos(np.radians(80)))
        error = np.abs(exact.dist - mesh.dist)[facing]
        shape = shapes[small.geom_component[mesh.geom_id[facing]]]
        curved = shape == "cylinder"
        assert np.all(error[curved] <= SAGITTA / incidence[facing][curved] + 1e-6)
        assert np.all(error[~curved] < 1e-6)  # boxes are exact, the others the same mesh
        np.testing.assert_array_equal(exact.dist[mesh.geom_id < 0], -1.0)
    assert differ / total < 0.005


def test_rays_at_damage_see_the_damaged_mesh_bit_for_bit(small):
    rng = np.random.default_rng(1)
    for site in small.sites:
        origin = site.center_world + 1.0 * site.normal_world  # clear of others out to 1 m
        d = -site.normal_world + 0.8 * site.radius * _unit_disc(rng, 3000, site.normal_world)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        exact = cast_rays(small, origin, d, 8.0, "nominal")
        mesh = cast_rays(small, origin, d, 8.0, "mesh")
        assert np.all(small.geom_component[exact.geom_id] == site.component_id)
        component = small.geom_component[exact.geom_id]
        assert len(near_damage(small, component, origin, d, exact.dist)) == len(d)
        for name in ("geom_id", "dist", "normal"):  # the reference's hits, crater and all
            np.testing.assert_array_equal(getattr(exact, name), getattr(mesh, name))


def _unit_disc(rng, n, normal):
    """``n`` points uniform in the unit disc perpendicular to ``normal``."""
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    r, a = np.sqrt(rng.random(n)), rng.uniform(0, 2 * np.pi, n)
    return (r * np.cos(a))[:, None] * u + (r * np.sin(a))[:, None] * v


@pytest.mark.parametrize("threads", [2, 3])
def test_exact_cast_is_the_same_bit_for_bit_on_any_thread_count(small, threads):
    rng = np.random.default_rng(2)
    origin, directions = _rays(small, rng, per_view=7000)[-1]  # a site in view: recasts too
    one = cast_rays(small, origin, directions, 8.0, "nominal", threads=1)
    many = cast_rays(small, origin, directions, 8.0, "nominal", threads=threads)
    for name in ("geom_id", "dist", "normal"):
        np.testing.assert_array_equal(getattr(one, name), getattr(many, name))


def test_bad_surfaces_and_threads_are_refused(small):
    origin, directions = np.zeros(3), np.array([[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="surfaces.*nominal.*mesh"):
        cast_rays(small, origin, directions, 8.0, "smooth")
    with pytest.raises(ValueError, match="threads"):
        cast_rays(small, origin, directions, 8.0, "nominal", threads=0)


def test_the_benchmark_s_embree_reference_agrees_with_the_scan(station, site_views):
    pytest.importorskip("embreex")
    from inspect_env.bench import lidar_figures

    station.set_arm(next(q for q in site_views if q is not None))
    try:
        f = lidar_figures(station, LidarConfig(rows=32, cols=32), repeats=10)
    finally:
        station.set_arm(station.kinematics.home)
    assert f["returns"] > 500 and f["differ"] <= 2  # silhouette rays at most
    assert f["max_dist_mm"] < 1e3 * SAGITTA / np.cos(np.radians(80))  # the tessellation
    assert all(f[k] > 0 for k in ("scan_s", "scan1_s", "mesh_s", "embree_s", "scan1_cpu_s"))

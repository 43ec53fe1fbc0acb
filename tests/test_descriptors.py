"""Metric shape descriptors: planes are planar, cylinders curve one way, metres are kept."""

import json
from pathlib import Path

import numpy as np
import pytest

from detector.descriptors import (
    N_DESCRIPTORS,
    NAMES,
    DescriptorConfig,
    descriptors,
    descriptors_batch,
    field_of_view_cuts,
)

GOLDEN = Path(__file__).parent / "data" / "descriptors_golden.json"

NOISE = 0.0015  # the simulated LiDAR's range noise, metres


def _d(points: np.ndarray) -> dict[str, float]:
    return dict(zip(NAMES, descriptors(points).tolist(), strict=True))


def _noisy(rng, points):
    return (points + rng.normal(0, NOISE, points.shape)).astype(np.float32)


def cube_face(rng, side=1.0, n=1500):
    xy = rng.uniform(-side / 2, side / 2, (n, 2))
    return _noisy(rng, np.c_[xy, np.full(n, 3.0)])


def cylinder(rng, radius=1.5, n=1500):
    """A 1.2 rad arc of a cylinder's side, axis along y, bulging towards the sensor."""
    theta = rng.uniform(-0.6, 0.6, n)
    return _noisy(
        rng, np.c_[radius * np.sin(theta), rng.uniform(-1, 1, n), 4.5 - radius * np.cos(theta)]
    )


def cube_corner(rng, side=1.0, n=1500):
    """Three faces of a cube seen from a corner."""
    parts = []
    for axis in range(3):
        face = rng.uniform(0, side, (n // 3, 3))
        face[:, axis] = 0.0
        parts.append(face)
    points = np.concatenate(parts) - side / 2
    rotation = np.linalg.qr(np.array([[1.0, 1, 1], [1, -1, 0], [1, 1, -2]]).T)[0]
    return _noisy(rng, points @ rotation.T + [0, 0, 4.0])


def test_a_cube_face_is_planar_and_keeps_its_metres():
    rng = np.random.default_rng(0)
    d = _d(cube_face(rng, side=1.0))
    assert d["planar_share"] > 0.9 and d["patch_flat_share"] == 1.0
    assert d["face_share_0"] > 0.9
    assert abs(d["patch_curvature_max_q50"]) < 0.25
    assert d["quadric_rms"] < 2 * NOISE
    assert d["face_long"] == pytest.approx(1.0, abs=0.02)  # metres, not unit size
    assert d["face_short"] == pytest.approx(1.0, abs=0.02)
    assert d["face_fill"] > 0.95  # a square fills its bounding rectangle
    big = _d(cube_face(rng, side=2.0))
    assert big["face_long"] == pytest.approx(2.0, abs=0.04)
    assert big["sigma_0"] == pytest.approx(2 * d["sigma_0"], rel=0.05)


def test_a_cylinder_curves_in_one_direction_at_its_radius():
    rng = np.random.default_rng(1)
    d = _d(cylinder(rng, radius=1.5))
    assert d["patch_curvature_max_q50"] == pytest.approx(1 / 1.5, rel=0.15)
    assert d["patch_curvature_min_q50"] < 0.15
    assert d["patch_cylindrical_share"] > 0.8 and d["patch_flat_share"] < 0.2
    # bulging towards the sensor: the principal frame's z faces it, the surface bends away
    assert d["curvature_min"] == pytest.approx(-1 / 1.5, rel=0.15)
    assert d["normal_tensor_2"] < 0.01  # the normals span a plane


def test_a_cube_corner_has_three_orthogonal_faces():
    d = _d(cube_corner(np.random.default_rng(2)))
    shares = [d[f"face_share_{i}"] for i in range(3)]
    assert min(shares) > 0.2 and sum(shares) > 0.75  # points on the edges belong to none
    for name in ("face_angle_01", "face_angle_02", "face_angle_12"):
        assert d[name] == pytest.approx(np.pi / 2, abs=0.1)


def test_descriptors_ignore_point_order_and_are_finite_on_tiny_clouds():
    rng = np.random.default_rng(3)
    points = cylinder(rng, n=3000)  # above max_points: subsampled
    np.testing.assert_array_equal(descriptors(points), descriptors(rng.permutation(points)))
    tiny = descriptors(cube_face(rng, n=16))
    assert tiny.shape == (N_DESCRIPTORS,) and np.isfinite(tiny).all()
    line = np.c_[np.linspace(0, 1, 20), np.zeros(20), np.full(20, 3.0)].astype(np.float32)
    assert np.isfinite(descriptors(line)).all()  # degenerate: no hull, no curvature


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((20, 2), np.float32), r"points must be an \(N, 3\) array"),
        (np.zeros((20, 3), np.int64), "points must be floats"),
        (np.zeros((5, 3), np.float32), "at least 16 points"),
        (np.full((20, 3), np.nan, np.float32), "NaN or infinity"),
    ],
)
def test_bad_clouds_are_refused_naming_the_field(points, message):
    with pytest.raises(ValueError, match=message):
        descriptors(points)


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="DescriptorConfig.neighbours"):
        DescriptorConfig(neighbours=2)
    with pytest.raises(ValueError, match="DescriptorConfig.face_angle_deg"):
        DescriptorConfig(face_angle_deg=float("nan"))


def test_a_triangle_tapers_and_half_fills_its_rectangle_a_strip_does_not():
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 1, (4000, 2))
    uv = uv[uv.sum(axis=1) < 1]  # a right triangle of legs 1 m (a pyramid's face, roughly)
    triangle = _d(_noisy(rng, np.c_[uv, np.full(len(uv), 3.0)]))
    strip = _d(
        _noisy(
            rng,
            np.c_[
                rng.uniform(-0.3, 0.3, (1500, 1)),
                rng.uniform(-1, 1, (1500, 1)),
                np.full((1500, 1), 3.0),
            ],
        )
    )
    assert triangle["face_fill"] == pytest.approx(0.5, abs=0.05)
    assert triangle["taper_3"] < 0.75 < 0.9 < strip["taper_3"]
    assert min(strip[f"taper_{i}"] for i in range(4)) > 0.9


def _golden_clouds() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(json.loads(GOLDEN.read_text())["seed"])
    return {
        "cube_face": cube_face(rng, n=900),
        "cylinder": cylinder(rng, n=3000),
        "cube_corner": cube_corner(rng, n=1500),
        "tiny": cube_face(rng, n=24),
    }


def test_descriptors_keep_the_values_the_shipped_shape_head_was_trained_on():
    expected = json.loads(GOLDEN.read_text())["clouds"]
    for name, cloud in _golden_clouds().items():
        got = dict(zip(NAMES, descriptors(cloud).tolist(), strict=True))
        for key, value in expected[name].items():
            assert got[key] == pytest.approx(value, rel=1e-5, abs=1e-7), (name, key)


def test_a_batch_of_mixed_sizes_gives_each_cloud_its_own_descriptors():
    rng = np.random.default_rng(4)
    clouds = [
        *_golden_clouds().values(),
        cylinder(rng, radius=0.8, n=700),  # subsampled to 512 with the cylinder and the corner
        cube_face(rng, n=24),  # the same size as "tiny": computed together
    ]
    batch = descriptors_batch(clouds)
    assert batch.shape == (len(clouds), N_DESCRIPTORS)
    for row, cloud in zip(batch, clouds, strict=True):
        np.testing.assert_allclose(row, descriptors(cloud), rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="cloud 1: points contain NaN"):
        descriptors_batch([clouds[0], np.full((20, 3), np.nan, np.float32)])


def _raster_on_plane(keep) -> np.ndarray:
    """Returns of a 128 x 128, 40 degree raster on the plane z = 3 m, those ``keep`` (x, y)."""
    from inspect_env.lidar import LidarConfig

    rays = LidarConfig(rows=128, cols=128).ray_directions()
    hits = rays * (3.0 / rays[:, 2:3])
    return hits[keep(hits[:, 0], hits[:, 1])].astype(np.float32)


def test_field_of_view_cuts_tell_the_raster_edge_from_the_surface_outline():
    filling = field_of_view_cuts(_raster_on_plane(lambda x, y: np.ones_like(x, dtype=bool)))
    np.testing.assert_allclose(filling, 1.0, atol=0.02)  # all four sides are the raster's edge
    inside = field_of_view_cuts(_raster_on_plane(lambda x, y: x**2 + y**2 < 0.6**2))
    assert inside.max() < 0.25  # a disc within the view: its own outline (about 0.18) all round
    cut = field_of_view_cuts(_raster_on_plane(lambda x, y: (x - 0.8) ** 2 + y**2 < 0.6**2))
    assert cut[0] > 0.6 and cut[1:].max() < 0.25  # the same disc at the right edge of the view
    np.testing.assert_array_equal(cut, -np.sort(-cut))  # largest first

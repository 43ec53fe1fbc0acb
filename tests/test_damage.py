"""Tests of the crater-field damage model (inspect_env.damage)."""

import numpy as np
import pytest
import trimesh

from inspect_env.damage import (
    CELL_EDGE_FRACTION,
    TIERS,
    Crater,
    DamageConfig,
    DamagedMesh,
    SubdivisionLimitError,
    damage_mesh,
    damage_whole_object,
    sample_crater,
    site_falloff,
)

# --------------------------------------------------------------------------- test meshes


def grid_box(extents: tuple[float, float, float], edge: float) -> trimesh.Trimesh:
    """Closed box centred at the origin, each face a grid of ~``edge`` squares split in two."""
    half = np.asarray(extents, dtype=float) / 2
    vertices, faces, offset = [], [], 0
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        na, nb = (max(1, int(np.ceil(2 * half[i] / edge))) for i in (a, b))
        for sign in (-1.0, 1.0):
            s, t = np.meshgrid(
                np.linspace(-1, 1, na + 1), np.linspace(-1, 1, nb + 1), indexing="ij"
            )
            v = np.zeros((s.size, 3))
            v[:, axis] = sign * half[axis]
            v[:, a], v[:, b] = s.ravel() * half[a], t.ravel() * half[b]
            i, j = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
            q = (i * (nb + 1) + j).ravel()
            f = np.concatenate(
                [np.stack([q, q + nb + 1, q + nb + 2], 1), np.stack([q, q + nb + 2, q + 1], 1)]
            )
            if sign < 0:
                f = f[:, ::-1]
            vertices.append(v)
            faces.append(f + offset)
            offset += len(v)
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces))  # merges seams
    assert mesh.is_watertight and mesh.volume > 0
    return mesh


def revolved_cylinder(radius: float, length: float, n_seg: int, n_rows: int) -> trimesh.Trimesh:
    """Closed cylinder along z: side grid of ``n_rows`` rings, fan caps."""
    angles = np.linspace(0, 2 * np.pi, n_seg, endpoint=False)
    z = np.linspace(-length / 2, length / 2, n_rows + 1)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], 1)
    side = np.concatenate([np.column_stack([ring, np.full(n_seg, zz)]) for zz in z])
    vertices = np.concatenate([side, [[0, 0, -length / 2], [0, 0, length / 2]]])
    bottom, top = len(side), len(side) + 1
    faces = []
    for r in range(n_rows):
        for k in range(n_seg):
            a, b = r * n_seg + k, r * n_seg + (k + 1) % n_seg
            faces += [[a, b, b + n_seg], [a, b + n_seg, a + n_seg]]
    for k in range(n_seg):
        faces.append([bottom, (k + 1) % n_seg, k])
        faces.append([top, n_rows * n_seg + k, n_rows * n_seg + (k + 1) % n_seg])
    mesh = trimesh.Trimesh(vertices, np.asarray(faces))
    assert mesh.is_watertight and mesh.volume > 0
    return mesh


def box_sdf(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(points) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


BOX_HALF = np.array([1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def box() -> trimesh.Trimesh:
    return grid_box((2.0, 2.0, 2.0), 0.1)  # 4,800 faces, ~10 cm triangles


def medium_crater(center=(0.1, -0.2, 1.0), normal=(0, 0, 1), seed: int = 7, **kw) -> Crater:
    params = dict(
        radius=0.15,
        depth_scale=0.025,
        cell_size=0.045,
        randomness=0.5,
        ramp_position=0.6,
        seed=seed,
    )
    params.update(kw)
    return Crater(center=np.asarray(center, float), normal=np.asarray(normal, float), **params)


def unique_edge_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def assert_closed_where_moved(result: DamagedMesh) -> None:
    """T-junction edges (used by one face only) must have both ends unmoved, so no cracks."""
    edges, counts = unique_edge_counts(np.asarray(result.mesh.faces))
    assert counts.max() <= 2
    single = edges[counts == 1]
    assert np.all(result.vertex_displacement[single] == 0)


def displaced_faces(result: DamagedMesh) -> np.ndarray:
    return (result.vertex_displacement[np.asarray(result.mesh.faces)] > 0).any(axis=1)


# --------------------------------------------------------------------------- determinism


def test_same_seed_is_bit_identical_and_other_seed_differs(box):
    config = DamageConfig(tier="medium")

    def build(seed: int) -> trimesh.Trimesh:
        crater = sample_crater(np.random.default_rng(seed), [0.3, 0.1, 1.0], [0, 0, 1], config)
        return damage_mesh(box, [crater]).mesh

    a, b, c = build(11), build(11), build(12)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert a.vertices.tobytes() == b.vertices.tobytes()
    assert not (a.vertices.shape == c.vertices.shape and np.array_equal(a.vertices, c.vertices))


def test_input_mesh_untouched_and_original_vertices_first(box):
    before = box.vertices.copy()
    result = damage_mesh(box, [medium_crater()])
    assert np.array_equal(box.vertices, before)
    assert result.mesh is not box
    n = len(before)
    assert np.array_equal(result.nominal_vertices[:n], before)
    moved = result.vertex_displacement[:n] > 0
    assert moved.any()
    assert np.array_equal(result.mesh.vertices[:n][~moved], before[~moved])


def test_no_craters_returns_copy(box):
    result = damage_mesh(box, [])
    assert result.mesh is not box
    assert np.array_equal(result.mesh.vertices, box.vertices)
    assert np.array_equal(result.mesh.faces, box.faces)
    assert result.face_site.dtype == np.int32 and np.all(result.face_site == -1)
    assert np.all(result.vertex_displacement == 0) and result.max_depths.shape == (0,)


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("tier", sorted(TIERS))
@pytest.mark.parametrize("center", [(0.2, -0.3, 1.0), (0.97, 0.1, 1.0), (1.0, 0.98, 0.95)])
def test_displaced_vertices_stay_inside_the_box(box, tier, center):
    rng = np.random.default_rng(3)
    # the last two sites straddle a box edge / corner: edge vertices move along diagonal normals
    normal = np.array([0.0, 0.0, 1.0]) if center[2] == 1.0 else np.array([1.0, 0.0, 0.0])
    crater = sample_crater(rng, center, normal, DamageConfig(tier=tier))
    assert crater.depth_scale <= TIERS[tier].max_depth
    result = damage_mesh(box, [crater])
    assert np.all(box_sdf(np.asarray(result.mesh.vertices), BOX_HALF) <= 1e-9)
    assert np.all(result.vertex_displacement >= 0)
    assert result.vertex_displacement.max() <= crater.depth_scale * (1 + 1e-12)
    assert 0 < result.max_depths[0] == result.vertex_displacement.max()
    # nominal vertices are on the nominal surface and moved along their unit normals
    assert np.all(np.abs(box_sdf(result.nominal_vertices, BOX_HALF)) <= 1e-12)
    expected = result.nominal_vertices - result.vertex_displacement[:, None] * result.vertex_normals
    assert np.array_equal(result.mesh.vertices, expected)
    assert np.allclose(np.linalg.norm(result.vertex_normals, axis=1), 1.0)
    assert_closed_where_moved(result)


@pytest.mark.parametrize("seed", range(5))
def test_crater_has_real_depth(box, seed):
    crater = medium_crater(seed=seed)
    result = damage_mesh(box, [crater])
    assert result.max_depths[0] > 0.3 * crater.depth_scale
    # pits, not a smooth dimple: displacement / (depth_scale * falloff) is the Voronoi ramp,
    # which must swing from near 0 (between pits) to near 1 (pit floors)
    in_region = crater.region_mask(result.nominal_vertices, result.vertex_normals)
    r = np.linalg.norm(result.nominal_vertices[in_region] - crater.center, axis=1)
    inner = r < 0.7 * crater.radius
    falloff = site_falloff(r[inner] / crater.radius)
    ramp = result.vertex_displacement[in_region][inner] / (crater.depth_scale * falloff)
    assert ramp.max() > 0.8 and ramp.min() < 0.2


def test_sampled_sites_have_depth_on_average(box):
    config = DamageConfig(tier="easy")
    ratios = []
    for seed in range(8):
        crater = sample_crater(np.random.default_rng(seed), [0.0, 0.0, 1.0], [0, 0, 1], config)
        ratios.append(damage_mesh(box, [crater]).max_depths[0] / crater.depth_scale)
    assert np.median(ratios) > 0.3


def test_cylinder_side_site_dents_inward():
    cylinder = revolved_cylinder(0.5, 1.0, n_seg=64, n_rows=20)
    crater = medium_crater(center=(0.5, 0.0, 0.05), normal=(1, 0, 0), radius=0.12, cell_size=0.04)
    result = damage_mesh(cylinder, [crater])
    v = np.asarray(result.mesh.vertices)
    assert np.all(np.hypot(v[:, 0], v[:, 1]) <= 0.5 + 1e-9)
    assert np.all(np.abs(v[:, 2]) <= 0.5 + 1e-9)
    moved = result.vertex_displacement > 0
    radial = np.hypot(v[moved, 0], v[moved, 1])
    assert radial.min() < 0.5 - 0.3 * crater.depth_scale
    assert result.max_depths[0] > 0.3 * crater.depth_scale
    assert_closed_where_moved(result)


def test_refined_region_edges_are_at_most_a_quarter_cell(box):
    crater = medium_crater()
    result = damage_mesh(box, [crater])
    tri = result.nominal_vertices[np.asarray(result.mesh.faces)]
    longest = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(axis=1)
    centroid = tri.mean(axis=1)
    reaching = np.linalg.norm(centroid - crater.center, axis=1) < crater.radius + longest
    facing = (result.vertex_normals[np.asarray(result.mesh.faces)] @ crater.normal > -0.5).any(1)
    limit = crater.cell_size * CELL_EDGE_FRACTION * (1 + 1e-9)
    assert np.all(longest[reaching & facing] <= limit)
    assert np.all(longest[displaced_faces(result)] <= limit)
    assert len(result.mesh.faces) > len(box.faces)
    assert longest.max() > 4 * limit  # far away the mesh kept its coarse faces


def test_outside_region_vertices_unchanged(box):
    crater = medium_crater(center=(0.6, 0.6, 1.0))
    result = damage_mesh(box, [crater])
    mask = crater.region_mask(result.nominal_vertices, result.vertex_normals)
    assert np.all(result.vertex_displacement[~mask] == 0)
    assert np.array_equal(result.mesh.vertices[~mask], result.nominal_vertices[~mask])
    # region_mask agrees with the displacement the mesh got
    assert np.all(mask[result.vertex_displacement > 0])
    r = np.linalg.norm(result.nominal_vertices - crater.center, axis=1)
    assert np.all(result.vertex_displacement[r >= crater.radius] == 0)


def test_face_site_labels_exactly_the_displaced_faces(box):
    craters = [
        medium_crater(center=(-0.5, -0.5, 1.0), seed=1),
        medium_crater(center=(0.0, 1.0, 0.3), normal=(0, 1, 0), seed=2, radius=0.18),
    ]
    result = damage_mesh(box, craters)
    faces = np.asarray(result.mesh.faces)
    assert result.face_site.shape == (len(faces),) and result.face_site.dtype == np.int32
    assert np.array_equal(result.face_site >= 0, displaced_faces(result))
    for k, crater in enumerate(craters):
        labelled = faces[result.face_site == k]
        assert len(labelled) > 0
        moved = labelled[result.vertex_displacement[labelled] > 0]
        assert np.all(
            crater.region_mask(result.nominal_vertices[moved], result.vertex_normals[moved])
        )
        assert result.max_depths[k] == pytest.approx(
            result.vertex_displacement[np.unique(labelled)].max()
        )
    assert_closed_where_moved(result)


def test_thin_panel_back_face_is_not_displaced():
    panel = grid_box((1.0, 1.0, 0.1), 0.05)  # thicker than a medium site is deep (50 mm)
    crater = medium_crater(center=(0.0, 0.0, 0.05), radius=0.15, seed=3)
    result = damage_mesh(panel, [crater])
    nominal = result.nominal_vertices
    back = nominal[:, 2] < 0
    near_back = back & (np.linalg.norm(nominal - crater.center, axis=1) < crater.radius)
    assert near_back.sum() > 10  # the back face is inside the ball: only the side rule saves it
    assert np.all(result.vertex_displacement[back] == 0)
    assert np.array_equal(result.mesh.vertices[back], nominal[back])
    assert not crater.region_mask(nominal[near_back], result.vertex_normals[near_back]).any()
    assert (result.vertex_displacement[~back] > 0).any()
    assert np.all(result.mesh.vertices[:, 2] >= -0.05 - 1e-12)


def test_region_mask_agrees_with_displacement_on_random_points():
    rng = np.random.default_rng(0)
    crater = medium_crater(center=(0.0, 0.0, 1.0), radius=0.2)
    points = np.column_stack([rng.uniform(-0.3, 0.3, (5000, 2)), np.ones(5000)])
    normals = np.tile([0.0, 0.0, 1.0], (5000, 1))
    normals[::3] = [0.0, 0.0, -1.0]  # back-facing points fail the side rule
    mask = crater.region_mask(points, normals)
    disp = crater.displacement(points, normals)
    assert mask.dtype == bool and mask.shape == (5000,)
    assert np.all(mask[disp > 0]) and np.all(disp[~mask] == 0)
    assert not mask[::3].any()
    assert (disp > 0).sum() > 100 and np.all(disp <= crater.depth_scale)


def test_falloff_bounds_the_displacement_and_seed_changes_the_pattern(box):
    crater = medium_crater(center=(0.0, 0.0, 1.0), radius=0.2)
    result = damage_mesh(box, [crater])
    r = np.linalg.norm(result.nominal_vertices - crater.center, axis=1)
    falloff = site_falloff(r / crater.radius)
    assert np.all(result.vertex_displacement <= crater.depth_scale * falloff * (1 + 1e-12))
    rim = (r > 0.95 * crater.radius) & (r < crater.radius)
    assert rim.sum() > 50 and result.vertex_displacement[rim].max() < 0.04 * crater.depth_scale
    other = medium_crater(center=(0.0, 0.0, 1.0), radius=0.2, seed=crater.seed + 1)
    points, normals = result.nominal_vertices, result.vertex_normals
    assert not np.array_equal(
        other.displacement(points, normals), crater.displacement(points, normals)
    )


def test_overlapping_sites_take_the_larger_displacement_and_stay_closed(box):
    a = medium_crater(center=(0.0, 0.0, 1.0), seed=4, cell_size=0.06)
    b = medium_crater(center=(0.12, 0.0, 1.0), seed=5, cell_size=0.02)
    result = damage_mesh(box, [a, b])
    nominal, normals = result.nominal_vertices, result.vertex_normals
    expected = np.maximum(a.displacement(nominal, normals), b.displacement(nominal, normals))
    assert np.array_equal(result.vertex_displacement, expected)
    assert np.unique(result.mesh.vertices, axis=0).shape[0] == len(result.mesh.vertices)
    assert_closed_where_moved(result)
    assert set(np.unique(result.face_site)) == {-1, 0, 1}


def test_face_cap_raises_a_clear_error(box):
    with pytest.raises(SubdivisionLimitError, match="max_faces"):
        damage_mesh(box, [medium_crater()], max_faces=6000)
    assert issubclass(SubdivisionLimitError, ValueError)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"tier": "extreme"}, "tier"),
        ({"n_sites": -1}, "n_sites"),
        ({"n_sites": (3, 1)}, "n_sites"),
        ({"n_sites": 1.5}, "n_sites"),
        ({"randomness": (0.9, 0.4)}, "randomness"),
        ({"value": (0.2, 1.5)}, "value"),
        ({"ramp_position": (0.0, 0.5)}, "ramp_position"),
        ({"cell_fraction": (0.5, 0.2)}, "cell_fraction"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DamageConfig(**kwargs)


def test_bad_tier_lists_allowed_values():
    with pytest.raises(ValueError, match="easy.*hard.*medium"):
        DamageConfig(tier="Medium")


def test_config_sampling_stays_in_range():
    config = DamageConfig(n_sites=(1, 3), tier="hard")
    assert config.tier_spec is TIERS["hard"]
    rng = np.random.default_rng(5)
    counts = {config.sample_n_sites(rng) for _ in range(200)}
    assert counts == {1, 2, 3}
    assert DamageConfig(n_sites=2).sample_n_sites(rng) == 2
    spec = TIERS["hard"]
    for _ in range(50):
        c = sample_crater(rng, [0, 0, 1], [0, 0, 2], config)
        assert spec.radius_range[0] <= c.radius <= spec.radius_range[1]
        lo, hi = config.cell_fraction
        assert lo * c.radius <= c.cell_size <= hi * c.radius
        assert 0.35 <= c.randomness <= 1.0 and 0.2 <= c.ramp_position <= 0.8
        assert 0.1 * spec.max_depth <= c.depth_scale <= 0.95 * spec.max_depth
        assert np.allclose(c.normal, [0, 0, 1])


def test_crater_validation():
    with pytest.raises(ValueError, match="normal"):
        medium_crater(normal=(0, 0, 0))
    with pytest.raises(ValueError, match="radius"):
        medium_crater(radius=-1.0)
    with pytest.raises(ValueError, match="ramp_position"):
        medium_crater(ramp_position=0.0)


# --------------------------------------------------------------------------- whole object


def test_whole_object_mode_damages_all_over_and_is_deterministic():
    cube = grid_box((1.0, 1.0, 1.0), 0.1)
    config = DamageConfig()
    result, crater = damage_whole_object(
        cube, np.random.default_rng(2), config, cell_fraction=(0.1, 0.15)
    )
    again, _ = damage_whole_object(
        cube, np.random.default_rng(2), config, cell_fraction=(0.1, 0.15)
    )
    other, _ = damage_whole_object(
        cube, np.random.default_rng(3), config, cell_fraction=(0.1, 0.15)
    )
    assert crater.whole_object
    assert np.array_equal(result.mesh.vertices, again.mesh.vertices)
    assert np.array_equal(result.mesh.faces, again.mesh.faces)
    assert not (
        len(other.mesh.vertices) == len(result.mesh.vertices)
        and np.array_equal(other.mesh.vertices, result.mesh.vertices)
    )
    diagonal = np.sqrt(3.0)
    assert crater.depth_scale <= 0.02 * diagonal
    nominal = result.nominal_vertices
    moved = result.vertex_displacement > 0
    # every one of the six faces carries pits, in several separate places
    for axis in range(3):
        for sign in (-1, 1):
            on_face = np.abs(nominal[:, axis] - sign * 0.5) < 1e-12
            assert moved[on_face].sum() > 20, (axis, sign)
    assert 0.01 < moved.mean() < 0.99
    assert result.mesh.is_watertight  # the whole mesh is refined uniformly
    assert np.all(box_sdf(np.asarray(result.mesh.vertices), np.full(3, 0.5)) <= 1e-9)
    tri = nominal[np.asarray(result.mesh.faces)]
    longest = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(axis=1)
    assert longest.max() <= crater.cell_size * CELL_EDGE_FRACTION * (1 + 1e-9)
    assert np.array_equal(result.face_site >= 0, displaced_faces(result))

"""Layout schema: loading, validation errors that name the field, procedural stations."""

import copy
import hashlib
import json

import numpy as np
import pytest

from inspect_env import layout_from_dict, load_layout, random_layout, shipped_layouts
from inspect_env.layout import (
    ARM_REACH,
    VIEW_STANDOFFS,
    is_viewable,
    parse_component,
    surface_points,
)
from inspect_env.shapes import EDGE, SHAPES, primitive_mesh, signed_distance


def gateway_dict():
    from inspect_env.layout import STATIONS_DIR

    return json.loads((STATIONS_DIR / "gateway-mock.json").read_text())


def test_gateway_mock_is_shipped_and_gateway_like(gateway):
    assert "gateway-mock" in shipped_layouts()
    assert len(gateway.components) >= 8
    assert {c.shape for c in gateway.components} == set(SHAPES)
    assert len(gateway.arm_bases) >= 1


def test_round_trip_through_json(gateway, tmp_path):
    path = gateway.save(tmp_path / "copy.json")
    again = load_layout(path)
    assert again.component_names == gateway.component_names
    for a, b in zip(again.components, gateway.components, strict=True):
        np.testing.assert_allclose(a.pos, b.pos)
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-12)


def test_euler_is_intrinsic_xyz():
    data = gateway_dict()
    habitat = layout_from_dict(data).components[0]
    # euler [0, pi/2, 0]: the cylinder's local z (its axis) lies along world x
    np.testing.assert_allclose(habitat.rotation @ [0, 0, 1], [1, 0, 0], atol=1e-4)


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda d: d["components"][0].update(shape="sphere"), ["habitat", "shape", "cone"]),
        (lambda d: d["components"][1].update(size=[1.5, -3.0]), ["power_module", "size"]),
        (lambda d: d["components"][2].update(size=[0.6]), ["thruster_nozzle", "got [0.6]"]),
        (lambda d: d["components"][2].update(size=[[0.6, 1.0]]), ["thruster_nozzle", "size"]),
        (lambda d: d["components"][3].pop("pos"), ["refuel_module", "pos"]),
        (lambda d: d["components"][4].pop("shape"), ["comm_antenna", "shape"]),
        (lambda d: d.pop("arm_bases"), ["arm_bases"]),
        (lambda d: d["components"][5].update(pos=[0.5, 0.5, 0.0]), ["airlock", "pos", "inside"]),
        (lambda d: d["components"][6].update(pos=[40.0, 0.0, 0.0]), ["logistics_block", "view"]),
        (lambda d: d["components"][7].update(name="habitat"), ["habitat", "name"]),
        (lambda d: d["components"][0].update(quat=[0, 0, 0, 0]), ["habitat", "quat"]),
        (
            lambda d: (
                d["components"][0].update(quat=[0, 0, 0, 0]) or d["components"][0].pop("euler")
            ),
            ["habitat", "'quat'", "zero length"],
        ),
        (
            lambda d: d["components"][0].update(eular=[0, 0, 0]),
            ["habitat", "unknown field 'eular'", "allowed: name, shape, size, pos, euler, quat"],
        ),
        (lambda d: d["arm_bases"][0].update(eular=[0, 0, 0]), ["base0", "'eular'", "allowed"]),
        (lambda d: d.update(comment="x"), ["layout", "'comment'", "components, arm_bases"]),
        (lambda d: d["components"][1].update(size="big"), ["power_module", "'size'", "big"]),
        (lambda d: d["components"][1].update(size=[1.5, "big"]), ["power_module", "'size'"]),
        (lambda d: d["components"][2].update(pos=[0, "x", 0]), ["thruster_nozzle", "'pos'"]),
        (lambda d: d["components"][0].update(euler={"x": 1}), ["habitat", "'euler'"]),
        (lambda d: d["arm_bases"][0].update(quat="up"), ["arm base", "'quat'"]),
        (lambda d: d["arm_bases"][0].update(pos=[0.5, 0.0, 0.0]), ["base0", "'pos'", "inside"]),
        (lambda d: d["arm_bases"][0].update(euler=[3.1416, 0, 0]), ["base0", "euler", "into"]),
        (lambda d: d["arm_bases"][0].update(euler=[2.0, 0, 0]), ["base0", "into", "habitat"]),
    ],
)
def test_bad_layouts_name_the_component_and_field(mutate, words):
    data = copy.deepcopy(gateway_dict())
    mutate(data)
    with pytest.raises(ValueError) as error:
        layout_from_dict(data)
    for word in words:
        assert word in str(error.value)
    assert "np." not in str(error.value)  # plain numbers, not numpy reprs


def test_unknown_station_name_lists_the_shipped_ones():
    with pytest.raises(ValueError, match="gateway-mock"):
        load_layout("no-such-station")


def test_docked_components_are_not_overlaps():
    data = gateway_dict()
    layout_from_dict(data)  # habitat and power module share an end face: legal


@pytest.mark.parametrize("shape", SHAPES)
def test_meshes_are_closed_and_match_the_exact_distance(shape):
    size = {
        "cone": [0.8, 1.5],
        "cube": [2.0, 1.0, 0.5],
        "cylinder": [1.6, 3.0],
        "pyramid": [1.0, 1.2],
    }[shape]
    mesh = primitive_mesh(shape, size)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    samples = mesh.sample(500, seed=0)
    assert np.abs(signed_distance(shape, size, samples)).max() < 1e-3  # facets within sagitta
    assert signed_distance(shape, size, np.zeros((1, 3)))[0] < 0
    assert signed_distance(shape, size, np.array([[0.0, 0.0, 5.0]]))[0] > 3.0


@pytest.mark.parametrize("shape", SHAPES)
def test_meshes_are_wound_outward_at_any_size(shape):
    rng = np.random.default_rng(0)
    for edge in (0.1, EDGE, 1.0):
        for _ in range(8):
            size = rng.uniform(0.05, 6.0, 3 if shape == "cube" else 2)
            mesh = primitive_mesh(shape, size, edge)
            assert mesh.is_watertight and mesh.is_winding_consistent, (size, edge)
            assert mesh.volume > 0, (size, edge)  # outward, not inward


def test_pyramid_distance_matches_trimesh():
    import trimesh

    mesh = primitive_mesh("pyramid", [1.0, 1.2])
    points = np.random.default_rng(0).uniform(-1.5, 1.5, (2000, 3))
    reference = -trimesh.proximity.signed_distance(mesh, points)
    np.testing.assert_allclose(signed_distance("pyramid", [1.0, 1.2], points), reference, atol=1e-6)


def test_random_layouts_are_valid_deterministic_and_varied():
    a = random_layout(np.random.default_rng(3))
    b = random_layout(np.random.default_rng(3))
    c = random_layout(np.random.default_rng(4))
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != c.to_dict()
    assert 6 <= len(a.components) <= 10
    layout_from_dict(a.to_dict())  # passes the same validation as a hand-written layout
    with pytest.raises(ValueError, match="n_components"):
        random_layout(np.random.default_rng(0), n_components=(5, 2))


def _layouts_digest(seeds: range) -> str:
    """Digest of the layouts of ``seeds``, quaternions to 9 decimals: numpy's trigonometry
    differs in the last bit between CPUs (AVX-512 or not), and so do the full-precision
    quaternions; the draw's decisions and every other field do not."""
    digest = hashlib.sha256()
    for seed in seeds:
        layout = random_layout(np.random.default_rng(seed)).to_dict()
        for component in layout["components"]:
            component["quat"] = [round(q, 9) for q in component["quat"]]
        digest.update(json.dumps(layout, sort_keys=True).encode())
    return digest.hexdigest()


def test_random_layouts_are_those_of_earlier_releases():
    # the draw is only ever made faster: seeds 0-5 give the layouts they always gave
    assert (
        _layouts_digest(range(6))
        == "316671b494b833f6eee95e0f73fad7cb0caf29389b3cda95c14b7340f39130e1"
    )


def test_random_layouts_do_not_hinge_on_the_last_bit(monkeypatch):
    # one ulp more from every sine, cosine and arctan2 (what another CPU may give) draws the
    # same stations: no accept/reject decision of the draw sits on a rounding boundary
    expected = _layouts_digest(range(3))
    for name in ("sin", "cos", "arctan2"):
        exact = getattr(np, name)
        monkeypatch.setattr(np, name, lambda *a, _f=exact, **k: np.nextafter(_f(*a, **k), np.inf))
    assert _layouts_digest(range(3)) == expected


def test_clear_of_is_the_signed_distance_test():
    layout = random_layout(np.random.default_rng(1))
    rng = np.random.default_rng(0)
    for component in layout.components:
        points = component.pos + rng.normal(0.0, 2.0, (2000, 3))
        for margin in (0.0, 0.4):
            want = component.signed_distance(points) > margin
            assert (component.clear_of(points, margin) == want).all()


def _viewable_one_probe_at_a_time(component, components, bases, seed):
    """is_viewable as first written: each probe against each component in turn."""
    points, normals = surface_points(component, 300, seed=seed)
    for standoff in VIEW_STANDOFFS:
        eye = points + standoff * normals
        near = np.linalg.norm(eye[:, None] - bases[None], axis=2).min(1) <= ARM_REACH
        if not near.any():
            continue
        eye, target = eye[near], points[near]
        clear = np.ones(len(eye), dtype=bool)
        for t in np.linspace(0.1, 0.95, 8):
            probe = eye + t * (target - eye)
            for other in components:
                clear[clear] &= other.signed_distance(probe[clear]) > 0.0
        if clear.any():
            return True
    return False


def test_is_viewable_agrees_with_the_probe_by_probe_test():
    data = random_layout(np.random.default_rng(2)).to_dict()
    bases = np.array([b["pos"] for b in data["arm_bases"]], dtype=float)
    answers = []
    for shift in (0.0, 0.7, -0.7, 7.5, 9.0):  # parts moved about, some out of reach
        entries = [data["components"][0]] + [
            dict(entry, pos=[x + shift for x in entry["pos"]]) for entry in data["components"][1:]
        ]
        parts = [parse_component(entry) for entry in entries]
        for i, component in enumerate(parts):
            want = _viewable_one_probe_at_a_time(component, parts, bases, seed=i + 1)
            assert is_viewable(component, parts, bases, seed=i + 1) == want
            answers.append(want)
    assert any(answers) and not all(answers)

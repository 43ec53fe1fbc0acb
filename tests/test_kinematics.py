"""Tests of the arm MJCF and inspect_env.kinematics (forward kinematics, collisions, IK)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import mujoco
import numpy as np
import pytest

from inspect_env.kinematics import (
    ARM_JOINTS,
    ARM_XML,
    HOME_QPOS,
    LIDAR_SITE,
    ArmKinematics,
    IKConfig,
)
from inspect_env.procedural import random_layout
from inspect_env.station import build_station

# A tilted mount, so that frame mistakes show up: base +z (mount normal) is not world +z.
BASE_POS = np.array([1.0, -2.0, 3.0])
_BASE_QUAT = np.zeros(4)
mujoco.mju_axisAngle2Quat(_BASE_QUAT, np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0), 0.7)
BASE_QUAT = _BASE_QUAT
BASE_ROT = np.zeros(9)
mujoco.mju_quat2Mat(BASE_ROT, BASE_QUAT)
BASE_ROT = BASE_ROT.reshape(3, 3)

# Obstacle: a 1 m mesh cube in the base frame, to the side of the home pose.
OBSTACLE_CENTER_BASE = np.array([2.5, 0.0, 2.0])
OBSTACLE_HALF = 0.5


def to_world(p_base: np.ndarray | list[float]) -> np.ndarray:
    return BASE_POS + BASE_ROT @ np.asarray(p_base, dtype=float)


def add_mesh_box(
    spec: mujoco.MjSpec, name: str, center_base: np.ndarray | list[float], half: np.ndarray
) -> None:
    """Box-shaped mesh geom (group 0, collides), placed in the arm base frame.

    Station components are meshes; a mesh also avoids relying on the box-piercing patch in
    ArmKinematics (tested separately in test_boom_piercing_a_primitive_box_is_detected).
    """
    hx, hy, hz = half
    verts = np.array(list(itertools.product([-hx, hx], [-hy, hy], [-hz, hz])), dtype=float)
    mesh = spec.add_mesh()
    mesh.name = f"{name}_mesh"
    mesh.uservert = verts.ravel()
    geom = spec.worldbody.add_geom()
    geom.name = name
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = mesh.name
    geom.pos = to_world(center_base)
    geom.quat = BASE_QUAT


def build_model(*, floor: bool = True, obstacle: bool = False) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_file(str(ARM_XML))
    base = spec.body("arm_base")
    base.pos = BASE_POS
    base.quat = BASE_QUAT
    if floor:  # flat mount surface: the slab z in [-1, 0] of the base frame
        add_mesh_box(spec, "floor", [0.0, 0.0, -0.5], np.array([20.0, 20.0, 0.5]))
    if obstacle:
        add_mesh_box(spec, "obstacle", OBSTACLE_CENTER_BASE, np.full(3, OBSTACLE_HALF))
    return spec.compile()


@pytest.fixture(scope="module")
def flat() -> ArmKinematics:
    return ArmKinematics(build_model())


@pytest.fixture(scope="module")
def cluttered() -> ArmKinematics:
    return ArmKinematics(build_model(obstacle=True))


@pytest.fixture(scope="module")
def bare() -> ArmKinematics:
    return ArmKinematics(build_model(floor=False))


def sample_free_configurations(kin: ArmKinematics, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < n:
        q = rng.uniform(kin.lower, kin.upper)
        if not kin.in_collision(q):
            out.append(q)
    return out


def pose_error(kin: ArmKinematics, q: np.ndarray, position: np.ndarray, direction: np.ndarray):
    pos, rot = kin.site_pose(q)
    cos = float(np.clip(rot[:, 2] @ direction / np.linalg.norm(direction), -1.0, 1.0))
    return float(np.linalg.norm(pos - position)), math.acos(cos)


# ----------------------------------------------------------------------------- model structure
def test_model_has_seven_limited_hinges_in_chain_order_and_lidar_site() -> None:
    model = build_model(floor=False)
    assert model.njnt == 7 and model.nq == 7 and model.nv == 7
    assert np.allclose(model.opt.gravity, 0.0)
    base = model.body("arm_base").id
    assert model.body_jntnum[base] == 0
    parent_body = base
    for name in ARM_JOINTS:
        joint = model.joint(name)
        assert joint.type[0] == mujoco.mjtJoint.mjJNT_HINGE
        assert joint.limited[0]
        lo, hi = joint.range
        assert lo < 0.0 < hi
        body = int(joint.bodyid[0])
        assert model.body_parentid[body] == parent_body, f"{name} out of chain order"
        parent_body = body
    site = model.site(LIDAR_SITE)
    assert site.bodyid[0] == parent_body  # the LiDAR rides on the last link

    kin = ArmKinematics(model)
    ranges = np.array([model.joint(n).range for n in ARM_JOINTS])
    np.testing.assert_allclose(kin.lower, ranges[:, 0])
    np.testing.assert_allclose(kin.upper, ranges[:, 1])
    assert kin.qpos_indices.shape == (7,) and kin.dof_indices.shape == (7,)
    assert np.all((kin.home >= kin.lower) & (kin.home <= kin.upper))
    np.testing.assert_allclose(kin.home, HOME_QPOS)


def test_collision_geom_conventions_and_mount_clearance() -> None:
    model = mujoco.MjSpec.from_file(str(ARM_XML)).compile()  # base at the origin, identity
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    n_collision = 0
    for g in range(model.ngeom):
        collides = model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0
        assert model.geom_margin[g] == pytest.approx(0.05)
        if not collides:
            assert model.geom_group[g] == 2
            continue
        n_collision += 1
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert model.geom_group[g] == 1
        assert model.geom_contype[g] == 1 and model.geom_conaffinity[g] == 1
        radius, half_length = model.geom_size[g, :2]
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
        lowest = data.geom_xpos[g][2] - abs(axis[2]) * half_length - radius
        assert lowest >= 0.25, model.geom(g).name
        assert model.geom_bodyid[g] != model.body("arm_base").id
    assert n_collision >= 10


def test_reach_is_about_8_5_m_and_boresight_follows_the_mount_normal(flat: ArmKinematics) -> None:
    position, rotation = flat.site_pose(np.zeros(7))
    reach = float(np.linalg.norm(position - flat.shoulder_position))
    assert 8.0 <= reach <= 9.0
    assert flat.max_reach == pytest.approx(reach)
    np.testing.assert_allclose(flat.shoulder_position, to_world([0, 0, 0.3]), atol=1e-9)
    # Straight arm: the boresight is the mount normal (base +z).
    np.testing.assert_allclose(rotation[:, 2], BASE_ROT[:, 2], atol=1e-9)
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)


def test_lidar_frame_at_home(flat: ArmKinematics) -> None:
    position, rotation = flat.site_pose(flat.home)
    x_axis, y_axis, z_axis = (BASE_ROT.T @ rotation).T  # in the base frame
    np.testing.assert_allclose(z_axis, [1, 0, 0], atol=1e-9)  # looks along base +x
    np.testing.assert_allclose(x_axis, [0, 1, 0], atol=1e-9)  # horizontal scan axis
    np.testing.assert_allclose(y_axis, [0, 0, 1], atol=1e-9)  # vertical scan axis, up
    p_base = BASE_ROT.T @ (position - BASE_POS)
    assert 5.0 < p_base[0] < 6.5 and 1.5 < p_base[2] < 3.0


def test_site_pose_does_not_touch_the_input() -> None:
    kin = ArmKinematics(build_model(floor=False))
    q = np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6, -0.7])
    q_copy = q.copy()
    pos1, rot1 = kin.site_pose(q)
    pos1[:] = 0.0  # returned arrays are copies
    pos2, rot2 = kin.site_pose(q)
    assert np.array_equal(q, q_copy)
    assert not np.allclose(pos2, 0.0)
    np.testing.assert_array_equal(rot1, rot2)


# ----------------------------------------------------------------------------- collisions
def test_home_and_straight_are_collision_free_on_a_flat_mount(flat: ArmKinematics) -> None:
    assert not flat.in_collision(flat.home)
    assert not flat.in_collision(np.zeros(7))
    assert flat.collision_pairs(flat.home) == []


def test_arm_folded_into_the_obstacle_is_detected(cluttered: ArmKinematics) -> None:
    assert not cluttered.in_collision(cluttered.home)
    # Tilt the upper boom straight through the cube: both ends of the boom end up outside it.
    pitch_joint_base = np.array([0.0, 0.0, 0.9])
    to_center = OBSTACLE_CENTER_BASE - pitch_joint_base
    q = np.zeros(7)
    q[2] = math.atan2(to_center[0], to_center[2])
    pairs = cluttered.collision_pairs(q)
    assert cluttered.in_collision(q)
    assert ("arm_upper_boom", "obstacle") in {tuple(sorted(p[:2])) for p in pairs}
    # The same pose with the shoulder rolled away from the cube is free.
    q[0] = math.pi
    assert not cluttered.in_collision(q)


def test_clearance_not_only_penetration_counts() -> None:
    # Straight arm along the base normal; the cube moved next to the upper boom at distances
    # just inside and just outside the 5 cm clearance.
    for gap, expected in ((0.03, True), (0.08, False)):
        spec = mujoco.MjSpec.from_file(str(ARM_XML))
        spec.body("arm_base").pos = BASE_POS
        spec.body("arm_base").quat = BASE_QUAT
        add_mesh_box(spec, "obstacle", [0.11 + gap + 0.5, 0.0, 2.5], np.full(3, 0.5))
        kin = ArmKinematics(spec.compile())
        assert kin.in_collision(np.zeros(7)) is expected, gap


def test_self_collision_elbow_folded_back_on_the_shoulder(bare: ArmKinematics) -> None:
    elbow = bare.upper[3]
    folded = np.array([0.0, 0.0, math.pi / 2, elbow, math.pi / 2, 0.0, 0.0])
    pairs = bare.collision_pairs(folded)
    assert bare.in_collision(folded)
    assert pairs and all(a.startswith("arm_") and b.startswith("arm_") for a, b, _ in pairs)
    assert any("shoulder" in a or "shoulder" in b for a, b, _ in pairs)
    # Folded elbow with a straight wrist clears the shoulder.
    assert not bare.in_collision(np.array([0.0, 0.0, math.pi / 2, elbow, 0.0, 0.0, 0.0]))


def test_self_collision_wrist_folded_onto_the_lower_boom(bare: ArmKinematics) -> None:
    q = np.zeros(7)
    q[4] = bare.upper[4]
    pairs = bare.collision_pairs(q)
    assert any("lower_boom" in a or "lower_boom" in b for a, b, _ in pairs)


def test_adjacent_links_and_welded_base_never_count() -> None:
    # A collision capsule on arm_base that sinks into the floor: the base is welded to the world,
    # so MuJoCo never tests it against station geoms. Adjacent links overlap at every pose.
    spec = mujoco.MjSpec.from_file(str(ARM_XML))
    spec.body("arm_base").pos = BASE_POS
    spec.body("arm_base").quat = BASE_QUAT
    post = spec.body("arm_base").add_geom()
    post.type = mujoco.mjtGeom.mjGEOM_CAPSULE
    post.size = [0.2, 0, 0]
    post.fromto = [0, 0, -0.3, 0, 0, 0.1]
    post.margin = 0.05
    add_mesh_box(spec, "floor", [0.0, 0.0, -0.5], np.array([20.0, 20.0, 0.5]))
    kin = ArmKinematics(spec.compile())
    assert not kin.in_collision(kin.home)
    assert not kin.in_collision(np.zeros(7))


def test_first_moving_link_against_the_station_counts() -> None:
    # The shoulder-roll link's parent is welded to the world; its station contacts still count.
    spec = mujoco.MjSpec.from_file(str(ARM_XML))
    spec.body("arm_base").pos = BASE_POS
    spec.body("arm_base").quat = BASE_QUAT
    add_mesh_box(spec, "collar", [0.0, 0.2, 0.36], np.array([0.1, 0.1, 0.04]))
    kin = ArmKinematics(spec.compile())
    pairs = kin.collision_pairs(kin.home)
    assert {tuple(sorted(p[:2])) for p in pairs} == {("arm_shoulder_roll_housing", "collar")}


def _model_with_box(primitive: bool, center_base: list[float], half: list[float]):
    spec = mujoco.MjSpec.from_file(str(ARM_XML))
    spec.body("arm_base").pos = BASE_POS
    spec.body("arm_base").quat = BASE_QUAT
    if primitive:
        geom = spec.worldbody.add_geom()
        geom.name = "obstacle"
        geom.type = mujoco.mjtGeom.mjGEOM_BOX
        geom.size = half
        geom.pos = to_world(center_base)
        geom.quat = BASE_QUAT
    else:
        add_mesh_box(spec, "obstacle", center_base, np.asarray(half))
    return spec.compile()


def test_boom_piercing_a_primitive_box_is_detected() -> None:
    # MuJoCo's box-capsule collider can miss a capsule through a box with both ends outside
    # (it does for this slab across the straight upper boom in MuJoCo 4.0.1); ArmKinematics
    # closes that gap.
    slab = ArmKinematics(_model_with_box(True, [0.0, 0.0, 2.5], [3.0, 3.0, 0.5]))
    assert slab.in_collision(np.zeros(7))
    assert ("arm_upper_boom", "obstacle") in {p[:2] for p in slab.collision_pairs(np.zeros(7))}
    # Primitive boxes and box meshes then give the same answers.
    wall = [1.5, 0.3, 1.0]
    primitive = ArmKinematics(_model_with_box(True, list(OBSTACLE_CENTER_BASE), wall))
    mesh = ArmKinematics(_model_with_box(False, list(OBSTACLE_CENTER_BASE), wall))
    rng = np.random.default_rng(8)
    for _ in range(300):
        q = rng.uniform(mesh.lower, mesh.upper)
        assert primitive.in_collision(q) == mesh.in_collision(q)


def test_batched_collision_check_equals_one_at_a_time() -> None:
    # in_collision_many (one MuJoCo pass per row, the piercing test batched and limited to the
    # pairs whose capsule can reach its box) must say what in_collision says, row by row.
    slab = ArmKinematics(_model_with_box(True, [0.0, 0.0, 2.5], [3.0, 3.0, 0.5]))
    station = build_station(random_layout(np.random.default_rng(2)))  # has primitive boxes
    for kin in (slab, station.kinematics):
        rng = np.random.default_rng(5)
        far = rng.uniform(kin.lower, kin.upper, (150, 7))
        near_home = kin.home + rng.uniform(0.0, 0.4, (150, 1)) * (far - kin.home)
        qs = np.vstack([np.zeros((1, 7)), far, near_home])
        batched = kin.in_collision_many(qs)
        assert batched.tolist() == [kin.in_collision(q) for q in qs]
        assert 0 < batched.sum() < len(qs)


def test_wrist_reach_rejects_only_poses_no_configuration_has(cluttered: ArmKinematics) -> None:
    rng = np.random.default_rng(4)
    poses = [cluttered.site_pose(rng.uniform(cluttered.lower, cluttered.upper)) for _ in range(300)]
    positions = np.array([p for p, _ in poses])
    boresights = np.array([r[:, 2] for _, r in poses])
    assert cluttered.wrist_reachable(positions, boresights).all()  # every reached pose passes
    # 7.9 m from the shoulder (in max_reach), looking back at it: the wrist would be 8.45 m out
    out = cluttered.shoulder_position + 7.9 * boresights
    assert not cluttered.wrist_reachable(out, -boresights).any()
    assert all(
        cluttered.solve_ik(p, -d) is None for p, d in zip(out[:5], boresights[:5], strict=True)
    )


def test_collision_check_matches_a_full_forward_pass(cluttered: ArmKinematics) -> None:
    # mj_kinematics + mj_collision must find the same contacts as mj_forward.
    model = cluttered.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(cluttered.lower, cluttered.upper)
        data.qpos[cluttered.qpos_indices] = q
        mujoco.mj_forward(model, data)
        full = sorted(
            (int(c.geom[0]), int(c.geom[1]), round(float(c.dist), 9))
            for c in data.contact[: data.ncon]
        )
        kin_data = cluttered._data
        cluttered._set_q(q)
        mujoco.mj_collision(model, kin_data)
        mine = sorted(
            (int(c.geom[0]), int(c.geom[1]), round(float(c.dist), 9))
            for c in kin_data.contact[: kin_data.ncon]
        )
        assert full == mine


# ----------------------------------------------------------------------------- IK
def test_ik_reaches_sampled_poses(cluttered: ArmKinematics) -> None:
    configurations = sample_free_configurations(cluttered, 20, seed=11)
    solved = 0
    for q_true in configurations:
        position, rotation = cluttered.site_pose(q_true)
        direction = rotation[:, 2]
        q = cluttered.solve_ik(position, direction)  # starts from home, not from q_true
        if q is None:
            continue
        solved += 1
        assert q.shape == (7,) and q.dtype == np.float64
        assert np.all(q >= cluttered.lower) and np.all(q <= cluttered.upper)
        assert not cluttered.in_collision(q)
        dist, angle = pose_error(cluttered, q, position, direction)
        assert dist <= 0.01 and angle <= math.radians(1.0)
    assert solved >= 18


def test_ik_from_a_nearby_start_converges_locally(cluttered: ArmKinematics) -> None:
    rng = np.random.default_rng(4)
    for q_true in sample_free_configurations(cluttered, 5, seed=12):
        position, rotation = cluttered.site_pose(q_true)
        q_init = np.clip(q_true + rng.normal(0.0, 0.1, 7), cluttered.lower, cluttered.upper)
        q = cluttered.solve_ik(position, rotation[:, 2], q_init=q_init)
        assert q is not None
        dist, angle = pose_error(cluttered, q, position, rotation[:, 2])
        assert dist <= cluttered.config.position_tolerance + 1e-12
        assert angle <= cluttered.config.angle_tolerance + 1e-12


def test_ik_direction_need_not_be_unit_and_roll_is_free(flat: ArmKinematics) -> None:
    target = to_world([4.0, 1.0, 3.0])
    direction = BASE_ROT @ np.array([0.0, 0.0, -3.0])  # look down at the mount, length 3
    q = flat.solve_ik(target, direction)
    assert q is not None
    dist, angle = pose_error(flat, q, target, direction)
    assert dist <= 0.005 and angle <= math.radians(0.5)


def test_target_20_m_away_returns_none(flat: ArmKinematics) -> None:
    assert flat.solve_ik(to_world([20.0, 0.0, 1.0]), BASE_ROT[:, 0]) is None


def test_target_inside_the_obstacle_returns_none(cluttered: ArmKinematics) -> None:
    center = to_world(OBSTACLE_CENTER_BASE)
    for direction in (BASE_ROT[:, 0], -BASE_ROT[:, 2]):
        assert cluttered.solve_ik(center, direction) is None
    # Without the obstacle the same pose is reachable, so None above is due to the collision.
    assert ArmKinematics(build_model()).solve_ik(center, BASE_ROT[:, 0]) is not None


def test_target_whose_only_solutions_touch_the_mount_returns_none(flat: ArmKinematics) -> None:
    down = -BASE_ROT[:, 2]
    # The sensor head would sit within the clearance of the mount surface.
    assert flat.solve_ik(to_world([4.0, 0.0, 0.02]), down) is None
    # 1 m higher it is fine.
    assert flat.solve_ik(to_world([4.0, 0.0, 1.0]), down) is not None


def test_solve_ik_is_deterministic_and_ignores_other_mjdata(cluttered: ArmKinematics) -> None:
    q_true = sample_free_configurations(cluttered, 1, seed=21)[0]
    position, rotation = cluttered.site_pose(q_true)
    first = cluttered.solve_ik(position, rotation[:, 2])
    assert first is not None

    # Scramble the solver's own state and a foreign MjData; neither may matter.
    cluttered.site_pose(np.full(7, 0.9))
    other = mujoco.MjData(cluttered.model)
    other.qpos[:] = np.random.default_rng(0).uniform(cluttered.lower, cluttered.upper)
    mujoco.mj_forward(cluttered.model, other)
    other_qpos = other.qpos.copy()
    second = cluttered.solve_ik(position, rotation[:, 2])
    assert second is not None and np.array_equal(first, second)
    assert np.array_equal(other.qpos, other_qpos)

    fresh = ArmKinematics(cluttered.model)
    assert np.array_equal(fresh.solve_ik(position, rotation[:, 2]), first)

    # A target that needs the random restarts is deterministic too.
    unreachable = to_world(OBSTACLE_CENTER_BASE)
    assert cluttered.solve_ik(unreachable, BASE_ROT[:, 0]) is None


def test_solve_ik_rejects_bad_arguments(flat: ArmKinematics) -> None:
    with pytest.raises(ValueError, match="position"):
        flat.solve_ik([1.0, 2.0], [0, 0, 1])
    with pytest.raises(ValueError, match="direction"):
        flat.solve_ik([1.0, 2.0, 3.0], [0, 0, 0])
    with pytest.raises(ValueError, match="q"):
        flat.solve_ik([1.0, 2.0, 3.0], [0, 0, 1], q_init=np.zeros(6))


# ----------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("restarts", -1),
        ("restarts", 2.5),
        ("max_iterations", 0),
        ("damping", 0.0),
        ("damping", float("nan")),
        ("position_tolerance", -0.001),
        ("angle_tolerance", 0.0),
        ("angle_tolerance", 4.0),
        ("clearance", -0.01),
        ("seed", -3),
        ("seed", True),
        ("orientation_weight", 0.0),
        ("max_step", -1.0),
    ],
)
def test_ik_config_validation_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        IKConfig(**{field: value})


def test_ik_config_is_frozen_and_clearance_bounded_by_the_margin() -> None:
    config = IKConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.restarts = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="clearance"):
        ArmKinematics(build_model(floor=False), IKConfig(clearance=0.2))
    assert ArmKinematics(build_model(floor=False), IKConfig(clearance=0.0)).config.clearance == 0.0

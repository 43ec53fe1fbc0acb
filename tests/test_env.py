"""InspectStation-v1: API checks, determinism, pickling, vector envs, rewards, termination."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import inspect_env  # noqa: F401  (registers the env)
from inspect_env import InspectStationConfig, InspectStationEnv, LidarConfig

FAST = {"detector": "oracle", "n_viewpoints": 24, "lidar": LidarConfig(rows=32, cols=32)}
"""A small library and raster: same code paths, a fraction of the cost."""

MODES = [(a, o) for a in ("viewpoint", "joint") for o in ("state", "pointcloud", "map")]


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("action_mode,obs_mode", MODES)
def test_gymnasium_and_sb3_checkers_pass(action_mode, obs_mode):
    env = gym.make(
        "InspectStation-v1", action_mode=action_mode, obs_mode=obs_mode, scan_budget=4, **FAST
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*unconventional shape.*")  # (N, 3) cloud
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped)
    env.close()


def test_default_library_has_at_least_64_viewpoints_on_gateway():
    env = InspectStationEnv(detector="oracle")
    assert env.action_space.n == len(env.unwrapped.viewpoints) >= 64
    assert env.visibility.shape == (env.action_space.n, len(env.sample_component))
    assert {v.standoff for v in env.viewpoints} == set(env.config.viewpoint_standoffs)
    assert all(v.duplicate_of < 0 for v in env.viewpoints)
    assert set(env.component_names) == {v.component for v in env.viewpoints}


@pytest.mark.parametrize("action_mode", ["viewpoint", "joint"])
def test_same_seed_same_episode_other_seed_differs(action_mode):
    def rollout(seed):
        env = gym.make("InspectStation-v1", action_mode=action_mode, scan_budget=50, **FAST)
        env.action_space.seed(123)
        out = [env.reset(seed=seed)]
        for _ in range(50):
            out.append(env.step(env.action_space.sample()))
        return out

    first, again, other = rollout(7), rollout(7), rollout(8)
    assert _equal(first, again)
    assert not _equal(first, other)


def test_env_pickles_mid_episode():
    env = gym.make("InspectStation-v1", **FAST)
    env.reset(seed=3)
    env.step(2)
    clone = pickle.loads(pickle.dumps(env))
    for action in (5, 11, 0):
        assert _equal(env.step(action), clone.step(action))


def test_async_vector_env_steps_and_renders():
    # forkserver (SB3's SubprocVecEnv default): a plain fork after this test process made an
    # EGL context in earlier tests hangs the workers' first render in the inherited EGL state.
    envs = gym.vector.AsyncVectorEnv(
        [
            lambda: gym.make(
                "InspectStation-v1",
                render_mode="rgb_array",
                render_width=64,
                render_height=48,
                **FAST,
            )
        ]
        * 2,
        context="forkserver",
    )
    envs.reset(seed=0)
    obs, reward, terminated, truncated, info = envs.step(np.array([1, 2]))
    frames = envs.render()
    envs.close()
    assert obs["qpos"].shape == (2, 7) and reward.shape == (2,)
    assert len(frames) == 2 and frames[0].shape == (48, 64, 3) and frames[0].std() > 0


@pytest.mark.parametrize("action_mode", ["viewpoint", "joint"])
def test_500_random_actions_never_crash(action_mode):
    env = gym.make("InspectStation-v1", action_mode=action_mode, scan_budget=25, **FAST)
    env.action_space.seed(0)
    env.reset(seed=0)
    statuses = set()
    for _ in range(500):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        statuses.add(info["status"])
        if terminated or truncated:
            env.reset()
    assert statuses >= {"running", "budget"}


@pytest.mark.parametrize(
    "action_mode,action",
    [
        ("viewpoint", 24),
        ("viewpoint", -1),
        ("viewpoint", 1.5),
        ("joint", np.full(7, np.nan)),
        ("joint", np.full(7, 1.5)),
        ("joint", np.zeros(6)),
    ],
)
def test_bad_actions_raise_clear_errors(action_mode, action):
    env = InspectStationEnv(action_mode=action_mode, **FAST)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be"):
        env.step(action)


def test_reward_is_the_sum_of_its_terms_and_info_has_the_contract_keys():
    env = InspectStationEnv(damage_sites=3, scan_budget=30, **FAST)
    _, info0 = env.reset(seed=1)
    keys = {
        "reward_components", "status", "coverage", "found_sites", "total_sites",
        "false_alarms", "component_scores", "segments", "new_found", "new_false_alarms",
        "viewpoint", "sensor_pose", "joint_travel", "motion_time", "collided",
    }  # fmt: skip
    assert keys <= info0.keys() and info0["found_sites"] == 0
    for k in range(24):
        _, reward, terminated, truncated, info = env.step(k)
        assert keys <= info.keys()
        assert set(info["reward_components"]) == {
            "found", "false_alarm", "motion", "scan", "collision"
        }  # fmt: skip
        assert reward == pytest.approx(sum(info["reward_components"].values()))
        assert info["reward_components"]["found"] == len(info["new_found"]) * 1.0
        if terminated or truncated:
            break
    assert info["coverage"] > 0 and info["total_sites"] == 3


def test_oracle_finds_every_site_it_scans():
    env = InspectStationEnv(damage_sites=3, damage_tier="easy", scan_budget=24, **FAST)
    env.reset(seed=4)
    samples = env.station.surface.points_world
    near_sites = [
        k
        for site in env.station.sites
        for k in np.flatnonzero(
            env.visibility[:, np.linalg.norm(samples - site.center_world, axis=1) < 0.3].any(1)
        )
    ]
    assert near_sites, "no library viewpoint sees a damage site"
    found_any = False
    for k in dict.fromkeys(near_sites):
        _, _, terminated, _, info = env.step(k)
        scan = env.last_scan
        counts = np.bincount(scan.site_id[scan.site_id >= 0], minlength=3)
        for sid in np.flatnonzero(counts >= env.config.min_site_returns):
            assert sid in env.found_site_ids("segment")
            assert sid in env.found_site_ids("map")  # fused oracle labels find it too
            found_any = True
        assert info["false_alarms"] == 0
        if terminated:
            assert info["status"] == "all_found"
            break
    assert found_any


def test_no_damage_means_nothing_found_and_budget_ends_it():
    env = InspectStationEnv(damage_sites=0, scan_budget=6, **FAST)
    env.reset(seed=0)
    for k in range(6):
        _, _, terminated, truncated, info = env.step(k)
        assert info["found_sites"] == 0 and info["total_sites"] == 0 and not terminated
    assert truncated and info["status"] == "budget"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_joint_mode_refuses_colliding_moves_and_pays_for_them():
    env = InspectStationEnv(action_mode="joint", joint_step=1.0, scan_budget=60, **FAST)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(60):
        before = env.station.arm_q
        _, _, _, _, info = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        if info["collided"]:
            assert np.array_equal(env.station.arm_q, before)
            assert info["reward_components"]["collision"] == -env.config.reward_collision
            assert info["motion_time"] == 0.0
            return
    pytest.fail("no refused move in 60 large random joint moves")


def test_observation_has_no_ground_truth_and_fixed_spaces_on_random_stations():
    env = InspectStationEnv(station="random", **{**FAST, "n_viewpoints": 8})
    space = env.observation_space
    obs, _ = env.reset(seed=0)
    assert space.contains(obs)
    n_first = int(obs["component_mask"].sum())
    obs, _ = env.reset(seed=1)
    assert env.observation_space is space and space.contains(obs)
    assert set(obs) == {
        "qpos", "coverage", "max_score", "flagged", "component_mask", "visited", "scans_left",
        "map_seen", "max_evidence", "open_detections",
    }  # fmt: skip
    assert n_first >= 2 and int(obs["component_mask"].sum()) >= 2


def test_map_observation_space_is_fixed_across_random_resets_and_steps():
    env = InspectStationEnv(station="random", obs_mode="map", **{**FAST, "n_viewpoints": 8})
    space = env.observation_space
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        assert env.observation_space is space and space.contains(obs)
        assert obs["candidates_mask"].sum() == 0  # an empty map has no candidate
        for k in range(4):
            obs, *_ = env.step(k)
            assert space.contains(obs)
    assert obs["candidates"].shape == (env.config.evidence.candidates, 6)


@pytest.mark.parametrize(
    "field,value,allowed",
    [
        ("station", "nowhere", "gateway-mock"),
        ("detector", "magic", "oracle"),
        ("station", "no/such.json", "(no such file: no/such.json); allowed: a shipped layout"),
        ("detector", "missing.pt", "(no such file: missing.pt); allowed: pointnet"),
        ("second_look", "missing.pt", "(no such file: missing.pt); allowed: None"),
        ("action_mode", "teleport", "joint"),
        ("obs_mode", "pixels", "pointcloud"),
        ("finding", "vote", "segment"),
        ("evidence", {"resolution": 0.0}, "> 0"),
        ("evidence", {"match_tolerance": float("nan")}, "finite"),
        ("evidence", {"cell_threshold": -1.0}, "> 0"),
        ("evidence", {"detection_evidence": float("inf")}, "finite"),
        ("evidence", {"registration": "yes"}, "True or False"),
        ("evidence", {"shape": "ball"}, "no option 'shape'; allowed: resolution"),
        ("damage_tier", "extreme", "medium"),
        ("damage_sites", -1, ">= 0"),
        ("scan_budget", 0, ">= 1"),
        ("detector_threads", 0, ">= 1"),
        ("detector_resamples", 0, ">= 1"),
        ("detector_resample_gate", float("nan"), "finite number"),
        ("evidence", {"peak_evidence": 0.0}, "> 0"),
        ("viewpoint_standoffs", (), "0.5, 8"),
        ("viewpoint_standoffs", 3.5, "sequence"),
    ],
)
def test_bad_config_values_name_the_field_and_allowed_values(field, value, allowed):
    with pytest.raises(ValueError, match=field) as error:
        InspectStationConfig(**{field: value})
    assert allowed in str(error.value)
    if value in ("nowhere", "magic"):  # a name, not a path
        assert "no such file" not in str(error.value)


def test_unknown_option_and_gym_make_kwargs():
    with pytest.raises(ValueError, match="no option 'colour'"):
        gym.make("InspectStation-v1", colour="red", **FAST)
    for name, value, allowed in (("evidence", {"resolutio": 0.02}, "resolution"),
                                 ("lidar", {"rowz": 64}, "rows, cols")):  # fmt: skip
        with pytest.raises(ValueError) as error:
            gym.make("InspectStation-v1", **{**FAST, name: value})
        message = str(error.value)
        assert f"InspectStationConfig.{name} has no option {next(iter(value))!r}" in message
        assert allowed in message.split("; allowed: ")[1]
    env = gym.make("InspectStation-v1", scan_budget=7, lidar={"rows": 32, "cols": 32},
                   detector="oracle", n_viewpoints=24)  # fmt: skip
    assert env.unwrapped.config.scan_budget == 7
    assert env.unwrapped.config.lidar.n_rays == 1024


@pytest.mark.parametrize("finding", ["segment", "map"])
def test_findable_sites_are_what_scanning_every_viewpoint_finds(finding):
    lidar = LidarConfig(rows=64, cols=64, dropout=0.0)  # dropout alone could lose a find
    env = InspectStationEnv(
        **{**FAST, "lidar": lidar},
        damage_sites=4,
        scan_budget=24,
        min_site_returns=5,
        finding=finding,
    )
    obs, _ = env.reset(seed=3)
    findable = env.findable_sites()
    after, _ = env.reset(seed=3)
    assert _equal(obs, after)
    assert _equal(env.findable_sites(), findable)  # deterministic
    q = env.station.arm_q.copy()
    env.findable_sites()
    assert np.array_equal(env.station.arm_q, q)  # the arm is put back
    found = []
    for k in range(24):
        *_, terminated, truncated, info = env.step(k)
        found += [site["site_id"] for site in info["new_found"]]
        if terminated or truncated:
            break
    found.sort()
    assert 0 < len(findable) < 4  # this draw has a site no viewpoint puts 5 returns on
    assert found == sorted(findable.tolist())
    env.close()


# (found sites, false alarms, reward) after each scan of viewpoints 0, 8, 16, ... on gateway-mock
# (3 easy sites, reset seed 5), recorded with InspectStation-v0 before the evidence map existed
# (commit 0e7382f), when the LiDAR cast on the meshes: the segment rule must keep giving them
# (with lidar surfaces="mesh"; the shipped detector sees the exact cylinders differently). The
# "pointnet" row is the shipped detector's since 2026-12-17 (one model for single scans and
# fused clouds): the same until the 11th scan, then one false alarm later.
V0_EPISODES = {
    "oracle": [
        [0, 0, -0.144284903],
        [0, 0, -0.153709654],
        [0, 0, -0.125688656],
        [0, 0, -0.181929524],
        [0, 0, -0.249194417],
        [0, 0, -0.202107427],
        [0, 0, -0.031944047],
        [0, 0, -0.070230461],
        [0, 0, -0.2040202],
        [0, 0, -0.211637237],
        [2, 0, 1.813863708],
        [2, 0, -0.165702509],
    ],
    "pointnet": [
        [0, 0, -0.144284903],
        [0, 0, -0.153709654],
        [0, 0, -0.125688656],
        [0, 1, -0.431929524],
        [0, 1, -0.249194417],
        [0, 1, -0.202107427],
        [0, 1, -0.031944047],
        [0, 1, -0.070230461],
        [0, 1, -0.2040202],
        [0, 1, -0.211637237],
        [2, 1, 1.813863708],
        [2, 3, -0.665702509],
    ],
}
V0_EPISODES["nominal"] = V0_EPISODES["oracle"]  # the same: neither raised a false alarm


@pytest.mark.filterwarnings("ignore:.*InspectStation-v0 is out of date")
@pytest.mark.parametrize("detector", sorted(V0_EPISODES))
def test_segment_rule_reproduces_v0(detector):
    env = gym.make(
        "InspectStation-v0",
        detector=detector,
        scan_budget=12,
        damage_sites=3,
        damage_tier="easy",
        lidar={"surfaces": "mesh"},
    )
    assert env.unwrapped.config.finding == "segment"
    env.reset(seed=5)
    rows = []
    for k in range(0, 96, 8):
        _, reward, terminated, truncated, info = env.step(k)
        rows.append([info["found_sites"], info["false_alarms"], round(float(reward), 9)])
        if terminated or truncated:
            break
    assert rows == V0_EPISODES[detector]
    env.close()

"""Faults and bad input in the env's reset and step (issue 15): every case fails cleanly."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from inspect_env.env.environment import InspectStationEnv
from tests.fakes import FakeDetector

FAST = {"detector": "oracle", "lidar": {"rows": 32, "cols": 32}, "n_viewpoints": 12}


def _episode(detector, actions, retry_failed: bool):
    env = InspectStationEnv(**{**FAST, "detector": detector}, scan_budget=len(actions))
    obs, _ = env.reset(seed=3)
    for a in actions:
        try:
            obs, reward, *_ = env.step(a)
        except RuntimeError as error:
            assert "detector fault" in str(error)
            before = (
                env.station.arm_q.copy(),
                env.scans_taken,
                env.coverage,
                len(env.evidence_map),
            )
            assert retry_failed
            obs, reward, *_ = env.step(a)  # the same step again, from the same state
            assert before[1] == env.scans_taken - 1
    return obs, env


def test_a_step_whose_detector_raises_changes_nothing_and_can_be_retried():
    actions = [1, 4, 7, 2]
    clean_obs, clean = _episode(FakeDetector(), actions, retry_failed=False)
    obs, env = _episode(FakeDetector(fail_on=3), actions, retry_failed=True)
    assert all(np.array_equal(obs[k], clean_obs[k]) for k in obs)
    assert env.scans_taken == clean.scans_taken == len(actions)
    assert len(env.evidence_map) == len(clean.evidence_map)
    np.testing.assert_array_equal(env.last_scan.points_world, clean.last_scan.points_world)


def test_failed_step_leaves_arm_counters_and_map_as_they_were():
    env = InspectStationEnv(**{**FAST, "detector": FakeDetector(fail_on=2)}, scan_budget=5)
    env.reset(seed=0)
    env.step(1)
    q, scans, coverage, cells = (
        env.station.arm_q.copy(),
        env.scans_taken,
        env.coverage,
        len(env.evidence_map),
    )
    visited = env._observation()["visited"].copy()
    with pytest.raises(RuntimeError, match="detector fault"):
        env.step(5)
    np.testing.assert_array_equal(env.station.arm_q, q)
    assert (env.scans_taken, env.coverage, len(env.evidence_map)) == (scans, coverage, cells)
    np.testing.assert_array_equal(env._observation()["visited"], visited)


def test_bad_episode_seeds_and_actions_are_refused_by_name():
    env = InspectStationEnv(**FAST, scan_budget=3)
    for seed in (1.5, "7", True, -1):
        with pytest.raises(ValueError, match="episode_seed"):
            env.reset(options={"episode_seed": seed})
    env.reset(seed=0)
    for action in (True, 1.0, 2 + 0j, np.array([1, 2])):
        with pytest.raises(ValueError, match="action"):
            env.step(action)
    joint = InspectStationEnv(**FAST, action_mode="joint", scan_budget=3)
    joint.reset(seed=0)
    for action in (np.zeros(7, complex), np.zeros(7, bool)):
        with pytest.raises(ValueError, match="real joint deltas"):
            joint.step(action)


def test_human_mode_fails_at_first_render_on_a_headless_machine(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = InspectStationEnv(**FAST, render_mode="human")  # constructing it is fine
    with pytest.raises(RuntimeError, match="needs a display.*rgb_array"):
        env.reset(seed=0)  # human mode renders on reset, as Gymnasium's MuJoCo envs do


def test_gymnasium_check_env_with_its_default_arguments(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    env = gym.make("InspectStation-v1", scan_budget=4, **FAST)
    check_env(env.unwrapped)
    env.close()


def test_an_old_stations_meshes_are_freed_within_a_round_of_resets():
    """Trimesh meshes sit in reference cycles: the env's periodic full collection frees the
    meshes of earlier episodes' stations (automatic collections are off here)."""
    import gc
    import weakref

    from inspect_env.env.heap import RESETS_PER_COLLECTION

    env = InspectStationEnv(**FAST)
    gc.collect()
    gc.disable()
    try:
        env.reset(seed=0)
        first = weakref.ref(env.station.meshes[0])
        for _ in range(RESETS_PER_COLLECTION - 2):
            env.reset()
        assert first() is not None  # a cycle: refcounting alone does not free it
        env.reset()  # the 16th reset collects
        assert first() is None
    finally:
        gc.enable()
        env.close()


def test_the_heap_is_trimmed_with_each_collection_not_at_every_reset(monkeypatch):
    """A trim hands back pages the next steps fault in again: the env trims only with its
    periodic full collection."""
    from inspect_env.env import heap

    trims: list[int] = []
    monkeypatch.setattr(heap, "trim_heap", lambda: trims.append(env._resets))
    env = InspectStationEnv(**FAST)
    try:
        for _ in range(2 * heap.RESETS_PER_COLLECTION):
            env.reset(seed=0)
    finally:
        env.close()
    assert trims == [heap.RESETS_PER_COLLECTION, 2 * heap.RESETS_PER_COLLECTION]


def test_soak_reports_resident_memory_and_its_growth():
    from inspect_env.env.soak import resident_bytes, run, trim_heap

    trim_heap()
    assert resident_bytes() > 10 * 2**20
    lines = list(run(steps=40, warmup=10))
    assert lines[-1].startswith("growth from step 10 to step 40:") and lines[-1].endswith("%")
    assert sum("resident" in line for line in lines) >= 4
    with pytest.raises(ValueError, match="warmup"):
        next(run(steps=10, warmup=10))

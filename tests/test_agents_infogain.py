"""The information-gain planner: exploration like greedy, and a second look at candidates."""

import gymnasium as gym
import numpy as np
import pytest

import inspect_env  # noqa: F401
from agents.episode import run_episode
from agents.policies import GreedyPolicy, InfoGainPolicy


@pytest.fixture(scope="module")
def env():
    env = gym.make("InspectStation-v1", detector="nominal", scan_budget=6)
    yield env
    env.close()


def _plant_candidate(env, evidence_per_return: float) -> int:
    """Put evidence on a dense 8 cm patch of surface around a visible sample; return it."""
    policy = InfoGainPolicy()
    policy.reset(env, seed=0)
    g = policy.geometry
    centre = int(np.flatnonzero(g.visibility.any(axis=0))[0])
    normal = g.sample_normals[centre]
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = np.meshgrid(np.linspace(-0.04, 0.04, 9), np.linspace(-0.04, 0.04, 9))
    points = g.sample_positions[centre] + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    env.unwrapped.evidence_map.add_scan(
        points,
        np.full(len(points), g.sample_component[centre], np.int32),
        np.full(len(points), evidence_per_return),
    )
    return centre


def test_with_an_empty_map_it_explores_like_greedy(env):
    obs, _ = env.reset(seed=1)
    greedy, infogain = GreedyPolicy(), InfoGainPolicy(lookahead=1)
    greedy.reset(env, seed=1)
    infogain.reset(env, seed=1)
    visited = infogain.visited(obs)
    assert not infogain.relook_gain().any()
    assert infogain.choose(obs, visited) == greedy.choose(obs, visited)


def test_a_candidate_draws_a_second_look_from_views_that_see_it(env):
    obs, _ = env.reset(seed=1)
    evidence_map = env.unwrapped.evidence_map
    # below the reporting threshold: a candidate, not a detection
    centre = _plant_candidate(env, 0.5 * evidence_map.cell_threshold)
    assert not evidence_map.detections
    (candidate,) = evidence_map.candidates(4)
    policy = InfoGainPolicy(relook_weight=1e6)
    policy.reset(env, seed=1)
    gain = policy.relook_gain()
    g = policy.geometry
    around = (g.sample_component == g.sample_component[centre]) & (
        np.linalg.norm(g.sample_positions - candidate.center_world, axis=1)
        <= policy.candidate_radius
    )
    sees = g.visibility[:, around].any(axis=1)
    assert (gain[sees] > 0).any()
    assert not gain[~sees].any(), "a view that sees none of the candidate gains nothing"
    choice = policy.choose(obs, policy.visited(obs))
    assert sees[choice]


def test_a_reported_detection_is_not_worth_a_second_look(env):
    env.reset(seed=1)
    evidence_map = env.unwrapped.evidence_map
    _plant_candidate(env, 2.0 * evidence_map.detection_evidence)
    assert evidence_map.detections, "strong evidence is reported"
    assert all(c.id >= 0 for c in evidence_map.candidates(16)), "every cluster is reported"
    policy = InfoGainPolicy()
    policy.reset(env, seed=1)
    assert not policy.relook_gain().any()


def test_lookahead_runs_full_episodes_deterministically(env):
    a = run_episode(env, InfoGainPolicy(lookahead=2, beam=4), seed=2)
    b = run_episode(env, InfoGainPolicy(lookahead=2, beam=4), seed=2)
    assert [s.action for s in a.steps] == [s.action for s in b.steps]
    views = [s.viewpoint for s in a.steps]
    assert len(set(views)) == len(views)


@pytest.mark.parametrize(
    ("field", "value"),
    [("site_density", 0.0), ("relook_weight", -1.0), ("lookahead", 3), ("beam", 0)],
)
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        InfoGainPolicy(**{field: value})

"""The information-gain planner: exploration like greedy, and a second look at candidates."""

import gymnasium as gym
import numpy as np
import pytest

import inspect_env  # noqa: F401
from agents.episode import run_episode
from agents.policies import GreedyPolicy, InfoGainPolicy
from agents.policies.base import Geometry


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


def test_with_an_empty_map_and_greedys_resolution_it_explores_like_greedy(env):
    obs, _ = env.reset(seed=1)
    greedy = GreedyPolicy()
    infogain = InfoGainPolicy(
        lookahead=1, travel_scale=15.0, resolution="standoff", resolve_standoff=3.5
    )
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


def _two_views_of_two_samples(resolution: str) -> InfoGainPolicy:
    """A planner on a hand-made geometry: views 2 m and 4 m above the origin, looking down at a
    sample there facing them and at one beside it tilted by 60 degrees; the far view sees only
    the first."""
    tilt = np.radians(60.0)
    policy = InfoGainPolicy(resolve_standoff=2.0, power=2.0, resolution=resolution)
    policy.geometry = Geometry(
        qpos=np.zeros((2, 7)),
        standoff=np.array([2.0, 4.0]),
        component=np.zeros(2, np.int64),
        visibility=np.array([[True, True], [True, False]]),
        sample_component=np.zeros(2, np.int64),
        joint_speeds=np.ones(7),
        component_names=("panel",),
        valid=np.ones(2, bool),
        n_actions=2,
        positions=np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]]),
        sample_positions=np.zeros((2, 3)),
        sample_normals=np.array([[0.0, 0.0, 1.0], [np.sin(tilt), 0.0, np.cos(tilt)]]),
    )
    policy._prepare_views()
    return policy


def test_density_resolution_falls_with_range_squared_and_incidence():
    policy = _two_views_of_two_samples("density")
    views = policy.view_resolution()
    np.testing.assert_allclose(views, [[1.0, 0.5], [0.25, 0.0]])  # head on, 60 deg; 2x range
    standoff = _two_views_of_two_samples("standoff").view_resolution()
    np.testing.assert_allclose(standoff, [[1.0, 1.0], [0.25, 0.0]])  # greedy: the view's range


def test_density_views_add_up_where_standoff_views_keep_the_best():
    density, standoff = (_two_views_of_two_samples(r) for r in ("density", "standoff"))
    both = np.array([True, True])
    np.testing.assert_allclose(density.resolved(both), [1.0, 0.5])  # 1 + 0.25, capped at 1
    np.testing.assert_allclose(density.add_view(np.array([0.5, 0.25]), 1), [0.75, 0.25])
    np.testing.assert_allclose(standoff.add_view(np.array([0.5, 0.25]), 1), [0.5, 0.25])
    # once the near view was taken, the far one adds nothing (the facing sample is resolved);
    # another near look would still add half of the tilted one
    after_near = density.resolved(np.array([True, False]))
    np.testing.assert_allclose(density.explore_gain(after_near), [0.5, 0.0])
    np.testing.assert_allclose(density.explore_gain(np.zeros(2)), [1.5, 0.25])


def test_a_detection_power_favours_views_that_complete_a_sample():
    linear = _two_views_of_two_samples("density")
    convex = _two_views_of_two_samples("density")
    convex.detection_power = 2.0
    np.testing.assert_allclose(convex.explore_gain(np.zeros(2)), [1.0 + 0.25, 0.0625])
    # from half resolved, the near view completes the facing sample (1 - 0.25) and takes the
    # tilted one from 0 to 0.5 (0.25); the far one adds 0.75^2 - 0.5^2 to the first
    half = np.array([0.5, 0.0])
    np.testing.assert_allclose(convex.explore_gain(half), [0.75 + 0.25, 0.3125])
    np.testing.assert_allclose(linear.explore_gain(half), [0.5 + 0.5, 0.25])


def test_the_standoff_model_is_greedys(env):
    obs, _ = env.reset(seed=1)
    greedy = GreedyPolicy()
    infogain = InfoGainPolicy(resolution="standoff", resolve_standoff=greedy.resolve_standoff)
    greedy.reset(env, seed=1)
    infogain.reset(env, seed=1)
    g = infogain.geometry
    visited = np.zeros(g.n_viewpoints, bool)
    visited[np.flatnonzero(g.valid)[:3]] = True
    resolved = greedy.resolved(visited)
    np.testing.assert_allclose(infogain.resolved(visited), resolved)
    expected = (g.visibility * np.maximum(0.0, greedy.quality()[:, None] - resolved)).sum(1)
    np.testing.assert_allclose(infogain.explore_gain(resolved), expected)


@pytest.mark.parametrize("resolution", ["standoff", "density"])
def test_both_resolution_models_run_full_episodes_deterministically(env, resolution):
    a = run_episode(env, InfoGainPolicy(resolution=resolution), seed=3)
    b = run_episode(env, InfoGainPolicy(resolution=resolution), seed=3)
    assert [s.action for s in a.steps] == [s.action for s in b.steps]
    views = [s.viewpoint for s in a.steps]
    assert len(set(views)) == len(views)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("site_density", 0.0),
        ("relook_weight", -1.0),
        ("lookahead", 3),
        ("beam", 0),
        ("resolution", "area"),
        ("detection_power", 0.0),
    ],
)
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        InfoGainPolicy(**{field: value})


def test_the_standoff_variant_has_the_earlier_settings_and_takes_overrides():
    from agents.policies import make_policy
    from agents.policies.infogain import STANDOFF_SETTINGS

    policy = make_policy("infogain-standoff")
    assert policy.name == "infogain-standoff"
    assert {k: getattr(policy, k) for k in STANDOFF_SETTINGS} == STANDOFF_SETTINGS
    assert make_policy("infogain-standoff", relook_weight=2.0).relook_weight == 2.0
    assert make_policy("infogain").resolution == "density"


def test_unset_settings_take_the_ones_tuned_for_the_detector(env):
    """None (the default) for a tuned setting means the env's detector's value at reset:
    the raster scorer's relook weight, the oracle's stand-off, the nominal detector's
    ``infogain-standoff`` settings, :data:`DEFAULTS` for the rest; a value asked for stays."""
    from types import SimpleNamespace

    from agents.policies.infogain import (
        DEFAULTS,
        RASTER_RELOOK_WEIGHT,
        STANDOFF_SETTINGS,
        TUNED,
        default_relook_weight,
        default_resolve_standoff,
        tuned_settings,
    )
    from detector.raster import RasterDetector, RasterNet
    from inspect_env.env.detectors import RasterSegmentDetector

    def of(detector):
        return SimpleNamespace(unwrapped=SimpleNamespace(detector=detector))

    raster = RasterSegmentDetector(RasterDetector(RasterNet(4, separable=True), 0.5))
    oracle_env = gym.make("InspectStation-v1", detector="oracle", scan_budget=6)
    assert tuned_settings(of(object())) == DEFAULTS  # detector.pt, your own
    assert tuned_settings(of(raster)) == {**DEFAULTS, "relook_weight": RASTER_RELOOK_WEIGHT}
    assert tuned_settings(oracle_env) == {**DEFAULTS, "resolve_standoff": 8.0}
    assert tuned_settings(env) == STANDOFF_SETTINGS  # the nominal detector
    assert default_relook_weight(of(raster)) == 0.0 and default_resolve_standoff(oracle_env) == 8.0

    policy, asked = InfoGainPolicy(), InfoGainPolicy(resolve_standoff=6.0, relook_weight=1.5)
    assert {k: getattr(policy, k) for k in TUNED} == DEFAULTS  # before any reset
    for p in (policy, asked):
        p.reset(env, seed=0)
    assert {k: getattr(policy, k) for k in TUNED} == STANDOFF_SETTINGS
    assert (asked.resolve_standoff, asked.relook_weight, asked.resolution) == (6.0, 1.5, "standoff")
    policy.reset(oracle_env, seed=0)
    assert {k: getattr(policy, k) for k in TUNED} == {**DEFAULTS, "resolve_standoff": 8.0}
    far = policy.view_resolution()  # the views' table follows the stand-off planned with
    policy.resolve_standoff = DEFAULTS["resolve_standoff"]
    assert (far >= policy.view_resolution()).all() and (far > policy.view_resolution()).any()
    oracle_env.close()

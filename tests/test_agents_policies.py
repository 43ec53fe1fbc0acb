"""Every policy runs full episodes on the default and a random station, in both action modes."""

import gymnasium as gym
import numpy as np
import pytest

import inspect_env  # noqa: F401
from agents.episode import run_episode
from agents.policies import SCRIPTED, ConfirmPolicy, GreedyPolicy, make_policy

BUDGET = 6


@pytest.fixture(scope="module")
def default_env():
    env = gym.make("InspectStation-v1", detector="nominal", scan_budget=BUDGET)
    yield env
    env.close()


@pytest.mark.parametrize("name", sorted(SCRIPTED))
def test_policy_runs_a_full_episode_on_the_default_station(default_env, name):
    record = run_episode(default_env, make_policy(name), seed=3)
    assert record.policy == name
    assert 1 <= record.scans <= BUDGET
    assert record.steps[-1].status in ("all_found", "budget")
    views = [s.viewpoint for s in record.steps]
    assert len(set(views)) == len(views), "a scripted planner never repeats a viewpoint"
    assert all(default_env.action_space.contains(s.action) for s in record.steps)


def test_policies_are_deterministic_under_a_seed(default_env):
    a = run_episode(default_env, make_policy("random"), seed=5)
    b = run_episode(default_env, make_policy("random"), seed=5)
    c = run_episode(default_env, make_policy("random"), seed=6)
    assert [s.action for s in a.steps] == [s.action for s in b.steps]
    assert [s.action for s in a.steps] != [s.action for s in c.steps]


def test_random_takes_every_viewpoint_once_before_repeating_one(default_env):
    """So ``--policies random --budget 96`` is every view of the library once (the bound
    docs/results.md measures a detector with)."""
    policy = make_policy("random")
    obs, _ = default_env.reset(seed=4)
    policy.reset(default_env, seed=4)
    n = default_env.action_space.n
    visited = np.zeros(n, bool)
    chosen = []
    for _ in range(n):
        chosen.append(policy.choose(obs, visited))
        visited[chosen[-1]] = True
    assert sorted(chosen) == list(range(n))
    assert 0 <= policy.choose(obs, visited) < n  # then any view again


def test_greedy_beats_sweep_on_coverage_and_takes_the_largest_gain(default_env):
    greedy = GreedyPolicy()
    g = run_episode(default_env, greedy, seed=1)
    s = run_episode(default_env, make_policy("sweep"), seed=1)
    assert g.coverage_curve()[-1] > s.coverage_curve()[-1]
    obs, _ = default_env.reset(seed=1)
    greedy.reset(default_env, seed=1)
    utility = greedy.utility(obs, greedy.visited(obs))
    assert greedy.act(obs) == int(np.argmax(utility))


@pytest.mark.parametrize("flag_again", [True, False])
def test_confirm_rescans_a_flagged_component_closer(default_env, flag_again):
    """A flagged component is re-scanned next, no farther away, over what the first view saw;
    the re-scan's verdict confirms or dismisses it in the policy's report."""
    env, policy = default_env, ConfirmPolicy()
    obs, _ = env.reset(seed=2)
    policy.reset(env, seed=2)
    first = policy.act(obs)
    obs, *_ = env.step(first)
    u = env.unwrapped
    comp = u.viewpoints[first].component
    c = u.component_names.index(comp)

    def verdict(flag):  # the detector's verdict on one segment (isolates the policy's logic)
        return {
            "segments": [{"component": comp, "n_points": 500, "score": 1.0, "is_damaged": flag}]
        }

    policy.observe(obs, verdict(True))
    second = policy.act(obs)
    assert second != first
    assert u.viewpoints[second].standoff <= u.viewpoints[first].standoff
    target = u.visibility[first] & (u.sample_component == c)
    assert (u.visibility[second] & target).any()
    obs, *_ = env.step(second)
    policy.observe(obs, verdict(flag_again))
    assert (comp in policy.reported()) is flag_again
    third = policy.act(obs)
    assert third == GreedyPolicy.choose(policy, obs, policy.visited(obs))  # back to greedy


def test_policies_run_on_a_random_station_and_in_joint_mode():
    env = gym.make(
        "InspectStation-v1", station="random", detector="oracle", scan_budget=4, n_viewpoints=12
    )
    for name in sorted(SCRIPTED):
        record = run_episode(env, make_policy(name), seed=11)
        assert record.scans >= 1 and record.station.startswith("random")
    env.close()
    joint = gym.make("InspectStation-v1", detector="oracle", action_mode="joint", scan_budget=4)
    record = run_episode(joint, make_policy("greedy"), seed=0)
    assert record.scans == 4
    assert all(joint.action_space.contains(np.asarray(s.action, np.float32)) for s in record.steps)
    assert record.arm_travel > 0
    joint.close()


def test_the_shipped_ppo_policy_runs_full_episodes(default_env):
    """The shipped model fits the env's default spaces, on the default and a random station."""
    policy = make_policy("ppo")
    record = run_episode(default_env, policy, seed=3)
    views = [s.viewpoint for s in record.steps]
    assert 1 <= record.scans <= BUDGET and len(set(views)) == len(views)
    env = gym.make("InspectStation-v1", station="random", detector="oracle", scan_budget=3)
    record = run_episode(env, policy, seed=11)
    assert record.scans == 3 and record.station.startswith("random")
    env.close()


def test_an_unknown_policy_name_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown policy 'gredy' \(did you mean 'greedy'\?\)"):
        make_policy("gredy")
    with pytest.raises(ValueError, match="known policies are random, sweep, greedy.*ppo"):
        make_policy("nonsense")
    with pytest.raises(ValueError, match="model file 'missing.zip' does not exist"):
        make_policy("missing.zip")  # a path is taken as a model file


def test_a_file_that_is_no_saved_model_is_refused_by_name(tmp_path):
    import zipfile

    (tmp_path / "notes.zip").write_text("not a zip")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as archive:
        archive.writestr("hello.txt", "a zip, but not a model")
    for name in ("notes.zip", "other.zip"):
        with pytest.raises(ValueError, match=f"'{tmp_path / name}' is not a model saved by"):
            make_policy(str(tmp_path / name))


def test_a_policy_for_other_spaces_says_which_space_differs():
    from agents.rl_policy import check_spaces

    box = gym.spaces.Box(0.0, 1.0, (3,), np.float32)
    obs = gym.spaces.Dict({"a": box, "b": gym.spaces.MultiBinary(4)})
    check_spaces("p", obs, gym.spaces.Discrete(8), obs, gym.spaces.Discrete(8))  # all agree
    with pytest.raises(ValueError, match=r"action space Discrete\(8\).*has Discrete\(9\)"):
        check_spaces("p", obs, gym.spaces.Discrete(8), obs, gym.spaces.Discrete(9))
    other = gym.spaces.Dict({"a": box, "b": gym.spaces.MultiBinary(5)})
    with pytest.raises(ValueError, match=r"observation 'b' MultiBinary\(4\).*MultiBinary\(5\)"):
        check_spaces("p", obs, gym.spaces.Discrete(8), other, gym.spaces.Discrete(8))
    fewer = gym.spaces.Dict({"a": box})
    with pytest.raises(ValueError, match=r"observation keys \['a', 'b'\].*missing \['b'\]"):
        check_spaces("p", obs, gym.spaces.Discrete(8), fewer, gym.spaces.Discrete(8))


def test_the_shipped_ppo_in_joint_mode_names_itself_and_the_action_mode():
    env = gym.make("InspectStation-v1", detector="oracle", action_mode="joint")
    with pytest.raises(ValueError, match="policy 'ppo' .* needs action_mode='viewpoint'"):
        make_policy("ppo").reset(env)
    env.close()


PLANNER_MODULE = '''
import numpy as np
from agents.policies import ViewpointPlanner


class Nearest(ViewpointPlanner):
    """The unvisited viewpoint nearest in joint space to the arm."""

    name = "nearest"

    def __init__(self, weight=1.0):
        super().__init__()
        self.weight = weight

    def choose(self, obs, visited):
        distance = np.abs(self.geometry.qpos - np.asarray(obs["qpos"])).max(axis=1)
        return int(np.argmin(np.where(visited, np.inf, distance)))


class NotAPolicy:
    def act(self, obs):
        return 0
'''


def test_your_own_planner_by_entry_point(default_env, tmp_path, monkeypatch):
    (tmp_path / "my_planners.py").write_text(PLANNER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    policy = make_policy("my_planners:Nearest", weight=2.0)
    assert policy.weight == 2.0
    record = run_episode(default_env, policy, seed=3)
    assert record.policy == "nearest" and 1 <= record.scans <= BUDGET
    views = [s.viewpoint for s in record.steps]
    assert len(set(views)) == len(views)
    with pytest.raises(ValueError, match="cannot import module 'no_such_module'.*PYTHONPATH"):
        make_policy("no_such_module:Planner")
    with pytest.raises(ValueError, match="module 'my_planners' has no class 'Farthest'"):
        make_policy("my_planners:Farthest")
    with pytest.raises(ValueError, match="a NotAPolicy has no reset, observe"):
        make_policy("my_planners:NotAPolicy")
    with pytest.raises(ValueError, match="or 'module:Class' for your own"):
        make_policy("nearest")

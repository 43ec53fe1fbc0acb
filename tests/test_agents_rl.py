"""Training with stable-baselines3 runs, checkpoints, resumes; the trained policy acts."""

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import inspect_env  # noqa: F401
from agents.episode import run_episode
from agents.features import AVAILABLE, PRIOR_PLANNER, VIEWPOINT_FEATURES, ViewpointFeatures
from agents.policies.infogain import default_settings
from agents.policies.scripted import GreedyPolicy
from agents.rl import AtomicCheckpoint, TrainConfig, latest_checkpoint, train
from agents.rl_policy import SB3Policy

ENV = {"scan_budget": 4}


def _config(tmp_path, algo="ppo", timesteps=128):
    return TrainConfig(
        algo=algo,
        timesteps=timesteps,
        n_envs=1,
        station="gateway-mock",
        detector="oracle",
        out=str(tmp_path / algo),
        eval_freq=64,
        eval_episodes=1,
        checkpoint_freq=64,
        n_steps=64,
        batch_size=32,
        env_kwargs=ENV,
    )


def test_features_mask_visited_viewpoints():
    env = ViewpointFeatures(gym.make("InspectStation-v1", detector="oracle", **ENV))
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["viewpoints"].shape == (env.action_space.n, len(VIEWPOINT_FEATURES))
    obs, *_ = env.step(7)
    assert obs["viewpoints"][7, AVAILABLE] == 0 and obs["viewpoints"][8, AVAILABLE] == 1
    env.close()


def test_nbv_utility_feature_points_at_the_greedy_choice():
    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    features, greedy = ViewpointFeatures(env), GreedyPolicy()
    column = VIEWPOINT_FEATURES.index("nbv_utility")
    obs, _ = env.reset(seed=0)
    features.refresh()
    greedy.reset(env)
    for _ in range(3):
        utility = features.observation(obs)["viewpoints"][:, column]
        choice = greedy.act(obs)
        assert int(np.argmax(utility)) == choice and utility[choice] == pytest.approx(1.0)
        obs, *_ = env.step(choice)
        assert features.observation(obs)["viewpoints"][choice, column] == 0.0  # visited
    env.close()


def test_map_features_follow_the_infogain_planner_and_the_evidence_map():
    from agents.features import FEATURE_PLANNER, GLOBAL_FEATURES
    from agents.policies import InfoGainPolicy

    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    # the settings the shipped policy was trained on, not infogain's defaults
    features, planner = ViewpointFeatures(env), InfoGainPolicy(**FEATURE_PLANNER)
    column = VIEWPOINT_FEATURES.index("ig_utility")
    detections = GLOBAL_FEATURES.index("detections")
    obs, _ = env.reset(seed=0)
    features.refresh()
    planner.reset(env)
    for _ in range(4):
        table = features.observation(obs)
        utility = table["viewpoints"][:, column]
        choice = planner.act(obs)
        assert int(np.argmax(utility)) == choice and utility[choice] == pytest.approx(1.0)
        reported = sum(c.id >= 0 for c in env.unwrapped.evidence_map.candidates(16))
        assert table["global"][detections] == pytest.approx(reported / 4)
        obs, *_ = env.step(choice)
    assert features.observation(obs)["viewpoints"][choice, column] == 0.0  # visited
    env.close()


def test_ppo_trains_checkpoints_and_resumes(tmp_path, torch_one_thread):
    first = _config(tmp_path, timesteps=128)
    final = train(first, progress=False)
    assert latest_checkpoint(tmp_path / "ppo" / "checkpoints").name == "model_128_steps.zip"
    assert (tmp_path / "ppo" / "eval" / "evaluations.npz").exists()
    assert any((tmp_path / "ppo" / "tb").rglob("events.out.tfevents*"))
    from agents.training_curves import read_curves

    curves = read_curves(tmp_path / "ppo")
    assert curves["eval/mean_reward"][-1, 0] == 128  # the evaluation at the last step
    assert (tmp_path / "ppo" / "curves.png").stat().st_size > 0
    # A kill while an old, non-atomic writer wrote a newer checkpoint: a 0-byte file.
    (tmp_path / "ppo" / "checkpoints" / "model_192_steps.zip").write_bytes(b"")
    orphan = tmp_path / "ppo" / "checkpoints" / ".model_192_steps.zip.tmp"  # a kill mid-write
    orphan.write_bytes(b"PK")
    with pytest.warns(RuntimeWarning, match="skipping unreadable checkpoint .*model_192"):
        resumed = train(_config(tmp_path, timesteps=256), progress=False)
    assert latest_checkpoint(tmp_path / "ppo" / "checkpoints").name == "model_256_steps.zip"
    assert not orphan.exists()
    policy = SB3Policy.load(str(resumed))
    assert type(policy.model).__name__ == "PPO" and policy.model.num_timesteps == 256
    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    record = run_episode(env, policy, seed=0)
    views = [s.viewpoint for s in record.steps]
    assert len(set(views)) == len(views)  # visited viewpoints are masked out
    env.close()
    assert final.exists()


def test_checkpoints_are_written_atomically(tmp_path):
    """A save interrupted part-way leaves neither a checkpoint nor a temporary file."""

    class Model:
        num_timesteps = 512
        replay_buffer = None

        def save(self, file):
            file.write(b"PK\x03\x04 half a zip")
            raise KeyboardInterrupt

    callback = AtomicCheckpoint(1, str(tmp_path), name_prefix="model")
    callback.model, callback.n_calls, callback.num_timesteps = Model(), 1, 512
    with pytest.raises(KeyboardInterrupt):
        callback.on_step()
    assert list(tmp_path.iterdir()) == []
    assert latest_checkpoint(tmp_path) is None


def test_dqn_trains_on_the_discrete_mode(tmp_path, torch_one_thread):
    final = train(_config(tmp_path, algo="dqn", timesteps=96), progress=False)
    policy = SB3Policy.load(str(final))
    assert type(policy.model).__name__ == "DQN"
    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    obs, _ = env.reset(seed=1)
    policy.reset(env, seed=1)
    assert env.action_space.contains(np.int64(policy.act(obs)))
    env.close()


def test_ppo_trains_and_acts_in_joint_mode(tmp_path, torch_one_thread):
    config = _config(tmp_path, timesteps=64)
    joint = {**ENV, "action_mode": "joint"}
    final = train(replace(config, arch="mlp", env_kwargs=joint), progress=False)
    policy = SB3Policy.load(str(final))
    env = gym.make("InspectStation-v1", detector="oracle", **joint)
    record = run_episode(env, policy, seed=1)
    assert record.scans == ENV["scan_budget"]
    assert all(env.action_space.contains(np.asarray(s.action, np.float32)) for s in record.steps)
    env.close()


def test_train_config_is_validated():
    with pytest.raises(ValueError, match="algo"):
        TrainConfig(algo="a2c")
    with pytest.raises(ValueError, match="timesteps"):
        TrainConfig(timesteps=0)
    for bad in (0.0, 1.5, -0.9):
        with pytest.raises(ValueError, match=r"TrainConfig.gamma must be in \(0, 1\]"):
            TrainConfig(gamma=bad)


def test_train_cli_passes_env_options(monkeypatch, tmp_path):
    import agents.rl
    from agents.__main__ import main

    seen = {}

    def fake_train(config, progress=True):  # isolates the CLI: real training is tested above
        seen["config"] = config
        return tmp_path / "final.zip"

    monkeypatch.setattr(agents.rl, "train", fake_train)
    argv = ["train", "--timesteps", "64", "--out", str(tmp_path), "--env"]
    assert main([*argv, '{"reward_motion": 0.0005}']) == 0
    assert seen["config"].env_kwargs == {"reward_motion": 0.0005}
    assert seen["config"].timesteps == 64


def test_ppo_warm_start_clones_the_planner(tmp_path, torch_one_thread):
    from agents.imitation import DEMO_SEED, Demonstrations
    from agents.policies import make_policy

    config = replace(
        _config(tmp_path, timesteps=64), bc_planner="greedy", bc_episodes=3, bc_epochs=300
    )
    train(config, progress=False)
    run = tmp_path / "ppo"
    demos = Demonstrations.load(run / "demonstrations.npz")
    assert len(demos.actions) == 3 * ENV["scan_budget"] and demos.planner == "greedy"
    assert demos.viewpoints.shape[0] == demos.returns.shape[0] == len(demos.actions)
    history = __import__("json").loads((run / "bc.json").read_text())
    assert history[-1]["cross_entropy"] < history[0]["cross_entropy"]
    assert history[-1]["agreement"] == pytest.approx(1.0)
    # the cloned policy (before PPO) makes the planner's choices on a demonstration episode
    cloned = SB3Policy.load(str(run / "bc.zip"))
    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    a = run_episode(env, cloned, seed=DEMO_SEED)
    b = run_episode(env, make_policy("greedy"), seed=DEMO_SEED)
    assert [s.viewpoint for s in a.steps] == [s.viewpoint for s in b.steps]
    env.close()
    # a restart reuses the demonstrations instead of collecting again
    before = (run / "demonstrations.npz").stat().st_mtime_ns
    train(replace(config, resume=False, out=str(run)), progress=False)
    assert (run / "demonstrations.npz").stat().st_mtime_ns == before


def test_warm_start_options_are_validated():
    with pytest.raises(ValueError, match="bc_planner.*allowed"):
        TrainConfig(bc_planner="greedyy")
    with pytest.raises(ValueError, match="bc_planner needs algo='ppo'"):
        TrainConfig(bc_planner="greedy", algo="dqn")


def test_discounted_returns():
    from agents.imitation import _discounted

    np.testing.assert_allclose(_discounted(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])


def test_train_cli_passes_the_warm_start(monkeypatch, tmp_path):
    import agents.rl
    from agents.__main__ import main

    seen = {}
    monkeypatch.setattr(agents.rl, "train", lambda c, progress=True: seen.setdefault("c", c))
    argv = ["train", "--out", str(tmp_path), "--bc-planner", "infogain-standoff"]
    assert main([*argv, "--bc-episodes", "7", "--learning-rate", "1e-4", "--gamma", "0.9"]) == 0
    config = seen["c"]
    assert (config.bc_planner, config.bc_episodes, config.learning_rate, config.gamma) == (
        "infogain-standoff",
        7,
        1e-4,
        0.9,
    )
    assert main(["train", "--out", str(tmp_path), "--bc-planner", "nope"]) == 2
    seen.clear()
    assert main(["train", "--out", str(tmp_path), "--prior-scale", "10"]) == 0
    assert seen["c"].prior_scale == 10.0


def test_prior_column_points_at_the_infogain_choice():
    from agents.policies.infogain import InfoGainPolicy

    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    features, planner = ViewpointFeatures(env, prior=True), InfoGainPolicy(**PRIOR_PLANNER)
    assert features.observation_space["viewpoints"].shape[1] == len(VIEWPOINT_FEATURES) + 1
    obs, _ = env.reset(seed=0)
    features.refresh()
    planner.reset(env, seed=0)
    # both of the table's planners read one geometry: its ranges are computed once a reset
    assert features._prior_planner.geometry is features._planner.geometry
    for _ in range(3):
        prior = features.observation(obs)["viewpoints"][:, -1]
        choice = planner.act(obs)
        assert int(np.argmax(prior)) == choice and prior[choice] == pytest.approx(1.0)
        obs, *_ = env.step(choice)
        assert features.observation(obs)["viewpoints"][choice, -1] == 0.0  # visited
    env.close()


def test_residual_ppo_starts_as_the_planner_and_reloads_with_its_prior(tmp_path, torch_one_thread):
    from agents.policies import make_policy

    config = replace(_config(tmp_path, timesteps=64), prior_scale=10.0)
    final = train(config, progress=False)
    policy = SB3Policy.load(str(final))
    assert policy.uses_prior and policy.model.policy.mlp_extractor.prior_scale == 10.0
    # the prior's settings travel with the file: infogain's defaults when it was trained
    assert policy.model.policy.prior_planner == default_settings()
    recorded = json.loads((final.parent / "train.json").read_text())
    assert recorded["prior_planner"] == default_settings()
    env = gym.make("InspectStation-v1", detector="oracle", **ENV)
    a = run_episode(env, policy, seed=5)
    b = run_episode(env, make_policy("infogain"), seed=5)
    # 64 steps barely move the read-out: deterministic, it still makes the planner's choices
    assert [s.viewpoint for s in a.steps] == [s.viewpoint for s in b.steps]
    env.close()
    shipped = SB3Policy.load("ppo")  # residual on infogain too, at a scale of 3
    assert shipped.uses_prior and shipped.model.policy.mlp_extractor.prior_scale == 3.0
    shipped.reset(env)  # its recorded prior settings, or the pinned ones of older files
    expected = shipped.model.policy.prior_planner or PRIOR_PLANNER
    prior = shipped._features._prior_planner
    for name in ("travel_scale", "resolve_standoff", "relook_weight", "lookahead"):
        assert getattr(prior, name) == expected[name]


def test_prior_scale_is_validated():
    with pytest.raises(ValueError, match="prior_scale must be >= 0"):
        TrainConfig(prior_scale=-1.0)
    with pytest.raises(ValueError, match="prior_scale needs algo='ppo'"):
        TrainConfig(prior_scale=5.0, algo="dqn")
    with pytest.raises(ValueError, match="prior_scale and bc_planner exclude each other"):
        TrainConfig(prior_scale=5.0, bc_planner="greedy")
    with pytest.raises(ValueError, match="prior_planner needs prior_scale"):
        TrainConfig(prior_planner={"travel_scale": 60.0})
    with pytest.raises(ValueError, match="prior_planner: .*travel_scal"):
        TrainConfig(prior_scale=3.0, prior_planner={"travel_scal": 60.0})
    resolved = TrainConfig(prior_scale=3.0, prior_planner={"travel_scale": 60.0})
    assert resolved.with_resolved_prior().prior_planner["travel_scale"] == 60.0
    assert TrainConfig().with_resolved_prior().prior_planner == {}  # no residual, no prior


def test_curves_of_a_run_with_no_finished_episode_say_so_without_warnings(tmp_path):
    import warnings

    from agents.training_curves import plot_curves

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib warned of an empty legend
        path = plot_curves(tmp_path)
    assert path.stat().st_size > 0

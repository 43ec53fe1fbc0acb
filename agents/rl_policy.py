"""A trained stable-baselines3 model behind the :class:`agents.policies.Policy` interface."""

from __future__ import annotations

import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np

import assets
from agents.features import VIEWPOINT_FEATURES, ViewpointFeatures
from agents.policies.base import Action, Observation, action_mode

SHIPPED = assets.path("agents", "ppo.zip")
"""The shipped PPO policy (see ``assets/agents/README.md``)."""


class SB3Policy:
    """Acts with a saved PPO or DQN model, deterministically, in either action mode.

    Models trained on :class:`agents.features.ViewpointFeatures` (observation key
    ``"viewpoints"``) get the features computed here, with the planner's prior column when
    their table has it; others act on the raw observation.
    """

    def __init__(self, model, name: str) -> None:
        self.model = model
        self.name = name
        spaces = model.observation_space.spaces
        self.uses_features = "viewpoints" in spaces
        self.uses_prior = (
            self.uses_features and spaces["viewpoints"].shape[-1] == len(VIEWPOINT_FEATURES) + 1
        )
        self._features: ViewpointFeatures | None = None

    @classmethod
    def load(cls, name_or_path: str, device: str = "cpu") -> SB3Policy:
        """``"ppo"`` (the shipped policy) or a path to a ``.zip`` saved by ``agents train``."""
        from stable_baselines3 import DQN, PPO
        from stable_baselines3.common.save_util import load_from_zip_file

        path = SHIPPED if name_or_path == "ppo" else Path(name_or_path)
        if not path.exists():
            raise ValueError(f"policy model file {str(path)!r} does not exist")
        try:
            _, params, _ = load_from_zip_file(path, device=device, load_data=False)
            is_dqn = any(k.startswith("q_net") for k in (params or {}).get("policy", {}))
            model = (DQN if is_dqn else PPO).load(path, device=device)
        except (AssertionError, ValueError, KeyError, OSError, zipfile.BadZipFile) as error:
            reason = str(error).removeprefix("Error: ")
            raise ValueError(
                f"policy model file {str(path)!r} is not a model saved by 'python -m agents "
                f"train' (a PPO or DQN .zip): {reason}"
            ) from None
        return cls(model, "ppo" if name_or_path == "ppo" else path.stem)

    def reset(self, env: gym.Env, seed: int | None = None) -> None:
        """Start an episode of ``env``; ValueError naming the space that differs when the model
        was trained for other observation or action spaces."""
        observation = None
        if self.uses_features:
            if (mode := action_mode(env)) != "viewpoint":
                raise ValueError(
                    f"policy {self.name!r} scores library viewpoints (a feature table per "
                    f"viewpoint): it needs action_mode='viewpoint', got {mode!r}"
                )
            prior_planner = getattr(self.model.policy, "prior_planner", None)
            self._features = ViewpointFeatures(env, self.uses_prior, prior_planner)
            self._features.refresh()
            observation = self._features.observation_space
        check_spaces(
            self.name,
            self.model.observation_space,
            self.model.action_space,
            observation or env.observation_space,
            env.action_space,
        )

    def act(self, obs: Observation) -> Action:
        x = obs
        if self.uses_features:
            assert self._features is not None, "call reset(env) before act(obs)"
            x = self._features.observation(obs)
        action, _ = self.model.predict(x, deterministic=True)
        if isinstance(self.model.action_space, gym.spaces.Box):  # action_mode="joint"
            return np.asarray(action, dtype=self.model.action_space.dtype)
        return int(np.asarray(action).item())

    def observe(self, obs: Observation, info: dict) -> None:
        """Learned policies keep no state between steps."""


def check_spaces(
    name: str,
    model_observation: gym.Space,
    model_action: gym.Space,
    observation: gym.Space,
    action: gym.Space,
) -> None:
    """Raise ValueError saying which space of the environment differs from the model's."""
    if model_action != action:
        raise ValueError(
            f"policy {name!r} was trained for action space {model_action}, the environment has "
            f"{action} (see the env's action_mode and n_viewpoints)"
        )
    if not isinstance(model_observation, gym.spaces.Dict) or not isinstance(
        observation, gym.spaces.Dict
    ):
        if model_observation != observation:
            raise ValueError(
                f"policy {name!r} was trained for observation space {model_observation}, the "
                f"environment has {observation}"
            )
        return
    ours, theirs = set(observation.spaces), set(model_observation.spaces)
    if ours != theirs:
        raise ValueError(
            f"policy {name!r} was trained on observation keys {sorted(theirs)}, the environment "
            f"gives {sorted(ours)} (missing {sorted(theirs - ours)}, extra "
            f"{sorted(ours - theirs)}; see the env's obs_mode)"
        )
    for key in sorted(ours):
        if model_observation[key] != observation[key]:
            raise ValueError(
                f"policy {name!r} was trained for observation {key!r} {model_observation[key]}, "
                f"the environment gives {observation[key]} (see the env's settings: "
                "n_viewpoints, max_components, obs_points, evidence.candidates)"
            )

"""A trained stable-baselines3 model behind the :class:`agents.policies.Policy` interface."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import assets
from agents.features import ViewpointFeatures
from agents.policies.base import Action, Observation

SHIPPED = assets.path("agents", "ppo.zip")
"""The shipped PPO policy (see ``assets/agents/README.md``)."""


class SB3Policy:
    """Acts with a saved PPO or DQN model, deterministically.

    Models trained on :class:`agents.features.ViewpointFeatures` (observation key
    ``"viewpoints"``) get the features computed here; others act on the raw observation.
    """

    def __init__(self, model, name: str) -> None:
        self.model = model
        self.name = name
        self.uses_features = "viewpoints" in model.observation_space.spaces
        self._features: ViewpointFeatures | None = None

    @classmethod
    def load(cls, name_or_path: str, device: str = "cpu") -> SB3Policy:
        """``"ppo"`` (the shipped policy) or a path to a ``.zip`` saved by ``agents train``."""
        from stable_baselines3 import DQN, PPO
        from stable_baselines3.common.save_util import load_from_zip_file

        path = SHIPPED if name_or_path == "ppo" else Path(name_or_path)
        if not path.exists():
            raise ValueError(
                f"policy must be one of random, sweep, greedy, confirm, ppo or a model .zip path; "
                f"{str(path)!r} does not exist"
            )
        _, params, _ = load_from_zip_file(path, device=device, load_data=False)
        is_dqn = any(k.startswith("q_net") for k in (params or {}).get("policy", {}))
        model = (DQN if is_dqn else PPO).load(path, device=device)
        return cls(model, "ppo" if name_or_path == "ppo" else path.stem)

    def reset(self, env: gym.Env, seed: int | None = None) -> None:
        if self.uses_features:
            self._features = ViewpointFeatures(env)
            self._features.refresh()

    def act(self, obs: Observation) -> Action:
        x = self._features.observation(obs) if self.uses_features else obs
        action, _ = self.model.predict(x, deterministic=True)
        return int(np.asarray(action).item())

    def observe(self, obs: Observation, info: dict) -> None:
        """Learned policies keep no state between steps."""

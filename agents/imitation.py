"""Behaviour cloning of a scripted planner, the warm start of PPO (``agents train --bc-planner``).

PPO from scratch needs more episodes than this machine gives it in an hour to learn what the
planners already know. So the actor first imitates a planner: :func:`collect` runs the
planner on training stations and records the feature table the policy sees
(:class:`agents.features.ViewpointFeatures`), the planner's choice and the discounted return
from there; :func:`clone` fits the policy's action distribution to the choices (cross-entropy)
and its value head to the returns (mean squared error). PPO then improves on the planner
from its ranking instead of from a uniform one (kickstarting, as in the NBV and game-playing
literature). The planners see the observation and the layout, never ground truth; so the
demonstrations hold nothing a policy may not see.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.features import ViewpointFeatures
from agents.policies import make_policy
from detector.atomic import atomic_write

DEMO_SEED = 3_000_000
"""Reset seeds of demonstration episodes: ``DEMO_SEED + seed * 100_000 + i`` (apart from the
held-out seeds from 1,000,000 and the validation ones from 2,000,000)."""


@dataclass(frozen=True)
class Demonstrations:
    """A planner's choices with what the policy saw, one row per step."""

    viewpoints: np.ndarray  # (T, K, F) float32: the feature table
    global_features: np.ndarray  # (T, G) float32
    actions: np.ndarray  # (T,) int64: the planner's viewpoint
    returns: np.ndarray  # (T,) float32: discounted return from the step on
    planner: str
    episodes: int

    def save(self, path: Path) -> None:
        """Write atomically (npz)."""

        def write(f: Any) -> None:
            np.savez(
                f,
                viewpoints=self.viewpoints,
                global_features=self.global_features,
                actions=self.actions,
                returns=self.returns,
                planner=np.array(self.planner),
                episodes=np.array(self.episodes),
            )

        atomic_write(Path(path), write)

    @classmethod
    def load(cls, path: Path) -> Demonstrations:
        with np.load(path) as data:
            return cls(
                viewpoints=data["viewpoints"],
                global_features=data["global_features"],
                actions=data["actions"],
                returns=data["returns"],
                planner=str(data["planner"]),
                episodes=int(data["episodes"]),
            )


def collect(
    env: gym.Env, planner: str, episodes: int, gamma: float, seed: int = 0, progress: bool = False
) -> Demonstrations:
    """Run ``planner`` (a scripted policy name) for ``episodes`` on ``env`` (an unwrapped-
    observation ``InspectStation-v1``, viewpoint mode) and record what the policy would see."""
    from tqdm import tqdm

    policy = make_policy(planner)
    features = ViewpointFeatures(env)
    rows: dict[str, list] = {"viewpoints": [], "global": [], "actions": [], "returns": []}
    for i in tqdm(range(episodes), desc=f"demonstrations ({planner})", disable=not progress):
        episode_seed = DEMO_SEED + seed * 100_000 + i
        obs, _ = env.reset(seed=episode_seed)
        features.refresh()
        policy.reset(env, seed=episode_seed)
        rewards: list[float] = []
        done = False
        while not done:
            table = features.observation(obs)
            action = int(policy.act(obs))
            rows["viewpoints"].append(table["viewpoints"])
            rows["global"].append(table["global"])
            rows["actions"].append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            policy.observe(obs, info)
            rewards.append(float(reward))
            done = bool(terminated or truncated)
        rows["returns"] += _discounted(np.array(rewards), gamma).tolist()
    return Demonstrations(
        viewpoints=np.stack(rows["viewpoints"]).astype(np.float32),
        global_features=np.stack(rows["global"]).astype(np.float32),
        actions=np.array(rows["actions"], dtype=np.int64),
        returns=np.array(rows["returns"], dtype=np.float32),
        planner=planner,
        episodes=episodes,
    )


def _discounted(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """Return from each step on: ``G_t = r_t + gamma G_{t+1}``."""
    out = np.zeros(len(rewards))
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def clone(
    model: Any,
    demos: Demonstrations,
    epochs: int = 30,
    batch_size: int = 128,
    learning_rate: float = 1e-3,
    value_weight: float = 0.5,
    seed: int = 0,
) -> list[dict[str, float]]:
    """Fit ``model.policy`` (an SB3 actor-critic) to ``demos`` in place; per epoch the mean
    cross-entropy, value loss and agreement (the policy's most likely action is the
    planner's)."""
    import torch

    policy = model.policy
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(policy.parameters(), lr=learning_rate)
    obs = {
        "viewpoints": torch.from_numpy(demos.viewpoints),
        "global": torch.from_numpy(demos.global_features),
    }
    actions = torch.from_numpy(demos.actions)
    returns = torch.from_numpy(demos.returns)
    n = len(actions)
    history = []
    policy.set_training_mode(True)
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        totals = np.zeros(3)
        for start in range(0, n, batch_size):
            index = order[start : start + batch_size]
            batch = {k: v[index] for k, v in obs.items()}
            values, log_prob, _ = policy.evaluate_actions(batch, actions[index])
            cross_entropy = -log_prob.mean()
            value_loss = torch.nn.functional.mse_loss(values.flatten(), returns[index])
            loss = cross_entropy + value_weight * value_loss
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            optimizer.step()
            with torch.no_grad():
                chosen = policy.get_distribution(batch).distribution.probs.argmax(dim=1)
                agreement = (chosen == actions[index]).float().mean().item()
            totals += len(index) * np.array([cross_entropy.item(), value_loss.item(), agreement])
        cross, value, agree = totals / n
        history.append({"cross_entropy": cross, "value_loss": value, "agreement": agree})
    policy.set_training_mode(False)
    return history

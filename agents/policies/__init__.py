"""Policies with one interface: ``reset(env, seed)``, ``act(obs)``, ``observe(obs, info)``."""

from __future__ import annotations

from agents.policies.base import Geometry, Policy
from agents.policies.infogain import InfoGainPolicy
from agents.policies.planner import ViewpointPlanner
from agents.policies.scripted import ConfirmPolicy, GreedyPolicy, RandomPolicy, SweepPolicy

SCRIPTED: dict[str, type[ViewpointPlanner]] = {
    "random": RandomPolicy,
    "sweep": SweepPolicy,
    "greedy": GreedyPolicy,
    "confirm": ConfirmPolicy,
    "infogain": InfoGainPolicy,
}
"""The scripted planners by name."""


def make_policy(name: str, **kwargs) -> Policy:
    """A policy by name: a scripted planner, or ``"ppo"`` / ``"dqn"`` / a path to an SB3 model.

    ``"ppo"`` loads the shipped policy (``assets/agents/ppo.zip``).
    """
    if name in SCRIPTED:
        return SCRIPTED[name](**kwargs)
    from agents.rl_policy import SB3Policy  # torch is imported only when needed

    return SB3Policy.load(name, **kwargs)


__all__ = [
    "SCRIPTED",
    "ConfirmPolicy",
    "Geometry",
    "GreedyPolicy",
    "InfoGainPolicy",
    "Policy",
    "RandomPolicy",
    "SweepPolicy",
    "ViewpointPlanner",
    "make_policy",
]

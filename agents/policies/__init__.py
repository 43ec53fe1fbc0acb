"""Policies with one interface: ``reset(env, seed)``, ``act(obs)``, ``observe(obs, info)``."""

from __future__ import annotations

import difflib
import os
from pathlib import Path

from agents.policies.base import Geometry, Policy
from agents.policies.infogain import InfoGainPolicy, InfoGainStandoffPolicy
from agents.policies.planner import ViewpointPlanner
from agents.policies.scripted import ConfirmPolicy, GreedyPolicy, RandomPolicy, SweepPolicy

SCRIPTED: dict[str, type[ViewpointPlanner]] = {
    "random": RandomPolicy,
    "sweep": SweepPolicy,
    "greedy": GreedyPolicy,
    "confirm": ConfirmPolicy,
    "infogain": InfoGainPolicy,
    "infogain-standoff": InfoGainStandoffPolicy,
}
"""The scripted planners by name."""


LEARNED = ("ppo",)
"""Names of the shipped learned policies (``"ppo"``: ``assets/agents/ppo.zip``)."""


def make_policy(name: str, **kwargs) -> Policy:
    """A policy by name: a scripted planner (:data:`SCRIPTED`), ``"ppo"`` (the shipped
    policy) or a path to an SB3 model ``.zip`` saved by ``python -m agents train``.

    Raises
    ------
    ValueError
        For a name that is none of these (the message lists the known names).
    """
    if name in SCRIPTED:
        return SCRIPTED[name](**kwargs)
    if name not in LEARNED and not _is_path(name):
        known = [*SCRIPTED, *LEARNED]
        close = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"unknown policy {name!r}{hint}: known policies are {', '.join(known)}, or the path "
            "of a model .zip saved by 'python -m agents train'"
        )
    from agents.rl_policy import SB3Policy  # torch is imported only when needed

    return SB3Policy.load(name, **kwargs)


def _is_path(name: str) -> bool:
    """Whether a policy name is meant as a file: a ``.zip``, a folder in it, or a file there."""
    return name.endswith(".zip") or os.sep in name or "/" in name or Path(name).is_file()


__all__ = [
    "LEARNED",
    "SCRIPTED",
    "ConfirmPolicy",
    "Geometry",
    "GreedyPolicy",
    "InfoGainPolicy",
    "InfoGainStandoffPolicy",
    "Policy",
    "RandomPolicy",
    "SweepPolicy",
    "ViewpointPlanner",
    "make_policy",
]

"""Policies with one interface: ``reset(env, seed)``, ``act(obs)``, ``observe(obs, info)``."""

from __future__ import annotations

import difflib
import importlib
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

KNOWN = (*SCRIPTED, *LEARNED)
"""Every policy known by name (scripted planners, then the shipped learned ones)."""


def make_policy(name: str, **kwargs) -> Policy:
    """A policy by name: a scripted planner (:data:`SCRIPTED`), ``"ppo"`` (the shipped
    policy), a path to an SB3 model ``.zip`` saved by ``python -m agents train``, or your own
    planner as ``"module:attribute"`` (an importable module and a class or factory in it,
    called with ``kwargs``; Gymnasium's entry-point spelling).

    Raises
    ------
    ValueError
        For a name that is none of these (the message lists the known names), and for an
        entry point that cannot be imported or does not give a :class:`Policy`.
    """
    if name in SCRIPTED:
        return SCRIPTED[name](**kwargs)
    if ":" in name and not _is_path(name):
        return _from_entry_point(name, **kwargs)
    if name not in LEARNED and not _is_path(name):
        close = difflib.get_close_matches(name, KNOWN, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"unknown policy {name!r}{hint}: known policies are {', '.join(KNOWN)}, the path "
            "of a model .zip saved by 'python -m agents train', or 'module:Class' for your own"
        )
    from agents.rl_policy import SB3Policy  # torch is imported only when needed

    return SB3Policy.load(name, **kwargs)


_POLICY_METHODS = ("reset", "act", "observe")
"""What an entry point's object must have (:class:`agents.policies.base.Policy`)."""


def _from_entry_point(spec: str, **kwargs) -> Policy:
    """The policy ``module:attribute`` makes (``attribute(**kwargs)``), checked."""
    module_name, _, attribute = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(
            f"policy {spec!r}: cannot import module {module_name!r} ({error}); is its folder on "
            "PYTHONPATH?"
        ) from None
    factory = getattr(module, attribute, None)
    if not callable(factory):
        raise ValueError(f"policy {spec!r}: module {module_name!r} has no class {attribute!r}")
    policy = factory(**kwargs)
    missing = [m for m in _POLICY_METHODS if not callable(getattr(policy, m, None))]
    if missing:
        raise ValueError(
            f"policy {spec!r}: a {type(policy).__name__} has no {', '.join(missing)}; a policy "
            "needs reset(env, seed), act(obs) and observe(obs, info) (agents.policies.Policy; "
            "agents.policies.ViewpointPlanner gives them, subclasses write choose)"
        )
    if not isinstance(getattr(policy, "name", None), str):
        policy.name = spec  # what surveys and reports call it
    return policy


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

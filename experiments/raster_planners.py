"""Planner settings chosen for the raster scorer, as entry points for ``--policies``.

``infogain`` with ``relook_weight=0``, the weight chosen for a raster scorer on the wide
validation pool (``assets/detector/raster.md``, "How the separable network was chosen")::

    python -m agents evaluate --policies experiments.raster_planners:infogain_relook0 \\
        --episodes 30 --stations held-out --seed 0 --detector raster
"""

from __future__ import annotations

from typing import Any

from agents.policies import InfoGainPolicy


def infogain_relook0(**settings: Any) -> InfoGainPolicy:
    """``infogain`` without the relook term (other settings as given, else its defaults)."""
    policy = InfoGainPolicy(**{"relook_weight": 0.0, **settings})
    policy.name = "infogain-relook0"
    return policy

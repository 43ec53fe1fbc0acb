"""``infogain`` with a detector-tuned setting pinned, as entry points for ``--policies``.

``infogain`` takes the settings tuned for the env's detector
(``agents.policies.infogain.tuned_settings``): among them the relook weight (0 with a raster
scorer, 1 with the nominal detector, 4 otherwise) and the resolution stand-off (8 m with the
oracle, 3.5 m with the nominal detector, 4.5 m otherwise). These pin one, so that rows
measured at either value can be rerun with any detector (``assets/detector/raster.md``,
``docs/results.md``)::

    python -m agents evaluate --policies experiments.raster_planners:infogain_relook4 \\
        --episodes 30 --stations held-out --seed 0 --detector raster
    python -m agents evaluate --policies experiments.raster_planners:infogain_resolve45 \\
        --episodes 30 --stations held-out --seed 0 --detector oracle
"""

from __future__ import annotations

from typing import Any

from agents.policies import InfoGainPolicy


def _pinned(name: str, pinned: dict[str, float], settings: dict[str, Any]) -> InfoGainPolicy:
    """``infogain`` named ``name`` with ``pinned`` settings (``settings`` may override them)."""
    policy = InfoGainPolicy(**{**pinned, **settings})
    policy.name = name
    return policy


def infogain_relook0(**settings: Any) -> InfoGainPolicy:
    """``infogain`` without the relook term (other settings as given, else its defaults)."""
    return _pinned("infogain-relook0", {"relook_weight": 0.0}, settings)


def infogain_relook4(**settings: Any) -> InfoGainPolicy:
    """``infogain`` at ``detector.pt``'s relook weight, 4, whatever the detector."""
    return _pinned("infogain-relook4", {"relook_weight": 4.0}, settings)


def infogain_resolve45(**settings: Any) -> InfoGainPolicy:
    """``infogain`` at the learned detectors' resolution stand-off, 4.5 m, whatever the
    detector (the oracle's rows before its own stand-off)."""
    return _pinned("infogain-resolve4.5", {"resolve_standoff": 4.5}, settings)

"""The vocabulary every layer shares: component shapes (the class labels), damage tiers, and
the fewest points the detector scores.

It lives in the lowest layer, so ``detector``, ``inspect_env`` and ``agents`` import the same
names (``inspect_env.shapes.SHAPES``, ``inspect_env.damage.TIERS`` and the dataset format's
``LABELS`` / ``TIERS`` are these).
"""

from __future__ import annotations

from types import MappingProxyType

SHAPES: tuple[str, ...] = ("cone", "cube", "cylinder", "pyramid")
"""Component shapes, which are the detector's class names, in label order (the thesis's
alphabetical map: cone 0, cube 1, cylinder 2, pyramid 3)."""

LABEL_MAP: MappingProxyType[str, int] = MappingProxyType({name: i for i, name in enumerate(SHAPES)})
"""Read-only ``{shape name: label index}``."""

DAMAGE_TIERS: tuple[str, ...] = ("easy", "medium", "hard")
"""Damage size tiers, largest craters first (``inspect_env.damage.TIERS`` holds their sizes)."""

TIER_CODES: tuple[str, ...] = ("none", *DAMAGE_TIERS)
"""A record's ``tier`` code in the dataset format: index into this (0: no damage)."""

MIN_POINTS = 16
"""The learned detector scores clouds of at least this many points (fewer are not scored)."""

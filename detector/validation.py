"""One check shared by the config dataclasses of every layer: float fields must be finite."""

from __future__ import annotations

import math
from dataclasses import fields
from numbers import Real
from typing import Any


def check_finite_fields(config: Any) -> None:
    """Raise ``ValueError`` naming the first float field of dataclass ``config`` that is not finite.

    A field counts as float when its annotation mentions ``float`` (``float``,
    ``float | None``, ``tuple[float, float]``...): its value (each item of a tuple) must be a
    real number, not bool, and finite; ``None`` passes where the annotation allows it.
    """
    for f in fields(config):
        kind = str(f.type)
        if "float" not in kind:
            continue
        value = getattr(config, f.name)
        if value is None and "None" in kind:
            continue
        items = value if isinstance(value, tuple | list) else (value,)
        if not all(
            isinstance(v, Real) and not isinstance(v, bool) and math.isfinite(v) for v in items
        ):
            noun = "finite numbers" if items is value else "a finite number"
            raise ValueError(f"{type(config).__name__}.{f.name} must be {noun}, got {value!r}")

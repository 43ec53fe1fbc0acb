"""Validation of config fields, shared by the config dataclasses of every layer.

Every check raises ``ValueError("<Owner>.<field> must be ..., got <value>")`` so a user sees
which field is wrong and what it allows. It lives in the lowest layer so that ``detector``,
``inspect_env`` and ``agents`` all use the same one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields
from numbers import Integral, Real
from typing import Any, TypeGuard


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


def is_real(value: object) -> TypeGuard[float]:
    """A finite int or float, numpy scalars included (bools are not numbers here); typed as
    a guard for ``float``, which these compare and convert like."""
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))


def check_real(owner: str, name: str, value: object, positive: bool = False) -> None:
    """``value`` is a finite number, > 0 when ``positive`` else >= 0."""
    if not (is_real(value) and (value > 0 if positive else value >= 0)):
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"{owner}.{name} must be a finite number {bound}, got {value!r}")


def check_int(owner: str, name: str, value: object, minimum: int) -> None:
    """``value`` is an integer (not a bool; numpy integers too) >= ``minimum``."""
    if not isinstance(value, Integral) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{owner}.{name} must be an integer >= {minimum}, got {value!r}")


def check_bool(owner: str, name: str, value: object) -> None:
    """``value`` is True or False."""
    if not isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be True or False, got {value!r}")


def check_choice(owner: str, name: str, value: object, allowed: Sequence[str]) -> None:
    """``value`` is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{owner}.{name} is {value!r}; allowed: {', '.join(allowed)}")

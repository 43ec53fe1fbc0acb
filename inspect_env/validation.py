"""Validation of config fields: one error format for every dataclass of the package.

Every check raises ``ValueError("<Owner>.<field> must be ..., got <value>")`` so a user sees
which field is wrong and what it allows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


def is_real(value: object) -> bool:
    """A finite int or float (bools are not numbers here)."""
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def check_real(owner: str, name: str, value: object, positive: bool = False) -> None:
    """``value`` is a finite number, > 0 when ``positive`` else >= 0."""
    if not (is_real(value) and (value > 0 if positive else value >= 0)):
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"{owner}.{name} must be a finite number {bound}, got {value!r}")


def check_int(owner: str, name: str, value: object, minimum: int) -> None:
    """``value`` is an integer (not a bool) >= ``minimum``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{owner}.{name} must be an integer >= {minimum}, got {value!r}")


def check_bool(owner: str, name: str, value: object) -> None:
    """``value`` is True or False."""
    if not isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be True or False, got {value!r}")


def check_choice(owner: str, name: str, value: object, allowed: Sequence[str]) -> None:
    """``value`` is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{owner}.{name} is {value!r}; allowed: {', '.join(allowed)}")

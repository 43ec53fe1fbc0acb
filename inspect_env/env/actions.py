"""The env's actions: the action space of each ``action_mode`` and the checks of an action.

A bad action raises ``ValueError`` saying what an action must be; nothing of the episode has
changed by then.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from inspect_env.env.config import InspectStationConfig
from inspect_env.kinematics import ARM_JOINTS


def action_space(cfg: InspectStationConfig) -> spaces.Discrete | spaces.Box:
    """``Discrete(n_viewpoints)`` for ``action_mode="viewpoint"``; ``Box(-1, 1, (7,))`` joint
    deltas (units of ``joint_step`` radians) for ``"joint"``."""
    if cfg.action_mode == "viewpoint":
        return spaces.Discrete(cfg.n_viewpoints)
    return spaces.Box(-1.0, 1.0, (len(ARM_JOINTS),), np.float32)


def viewpoint_action(action: Any, k: int) -> int:
    """The viewpoint index an action names, checked: an integer in ``[0, k)``."""
    value = np.asarray(action)
    if value.shape not in ((), (1,)) or not np.issubdtype(value.dtype, np.integer):
        raise ValueError(f"action must be an integer viewpoint index in [0, {k}), got {action!r}")
    index = int(value.reshape(()))
    if not 0 <= index < k:
        raise ValueError(f"action must be an integer viewpoint index in [0, {k}), got {index}")
    return index


def joint_action(action: Any) -> np.ndarray:
    """(7,) joint deltas an action names, checked: finite reals in ``[-1, 1]``."""
    raw = np.asarray(action)
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"action must be 7 real joint deltas in [-1, 1], got dtype {raw.dtype} ({action!r})"
        )
    value = raw.astype(np.float64)
    if value.shape != (len(ARM_JOINTS),):
        raise ValueError(f"action must be 7 joint deltas in [-1, 1], got shape {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"action must be finite joint deltas in [-1, 1], got {value.tolist()}")
    if np.any(np.abs(value) > 1.0 + 1e-6):
        raise ValueError(f"action must be joint deltas in [-1, 1], got {value.tolist()}")
    return np.clip(value, -1.0, 1.0)

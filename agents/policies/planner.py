"""A base for planners that choose viewpoints, in either action mode.

Subclasses implement :meth:`ViewpointPlanner.choose` (the next viewpoint index). In
``action_mode="viewpoint"`` that index is the action; in ``action_mode="joint"`` the planner
drives the arm towards the chosen viewpoint's joint vector with the largest joint deltas the
action space allows (a scan is taken after every move) and chooses again on arrival.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.policies.base import Action, Geometry, Observation, action_mode

ARRIVAL_TOLERANCE = 1e-3
"""Largest joint error (rad) at which the arm counts as arrived at a viewpoint (joint mode)."""


class ViewpointPlanner:
    """Shared bookkeeping: geometry, the samples expected to be seen, visited viewpoints."""

    name = "planner"

    def __init__(self) -> None:
        self.geometry: Geometry | None = None
        self.mode = "viewpoint"
        self.rng = np.random.default_rng(0)
        self._target: int | None = None
        self._visited_joint: np.ndarray | None = None
        self._joint_scale: np.ndarray | None = None

    def reset(
        self, env: gym.Env, seed: int | None = None, geometry: Geometry | None = None
    ) -> None:
        """Read the station's geometry (or take ``geometry``, one read from ``env`` since its
        last reset, whose cached arrays are then shared) and clear the episode's state."""
        self.geometry = geometry if geometry is not None else Geometry.from_env(env)
        self.mode = action_mode(env)
        self.rng = np.random.default_rng(seed)
        self._target = None
        self._visited_joint = np.zeros(self.geometry.n_viewpoints, dtype=bool)
        if self.mode == "joint":
            self._joint_scale = joint_delta_scale(env)

    # --- what every planner needs -------------------------------------------------------
    def visited(self, obs: Observation) -> np.ndarray:
        """(K,) bool: viewpoints already scanned from this episode, or repeats of another."""
        g = self._geom
        seen = np.asarray(obs["visited"][: g.n_viewpoints], dtype=bool)
        if self.mode == "joint":
            seen = seen | self._visited_joint
        return seen | ~g.valid

    def expected_seen(self, visited: np.ndarray) -> np.ndarray:
        """(S,) bool: surface samples the visited viewpoints see on the nominal layout."""
        g = self._geom
        use = visited & g.valid
        if not use.any():
            return np.zeros(g.visibility.shape[1], dtype=bool)
        return g.visibility[use].any(axis=0)

    def viewpoint_at(self, obs: Observation) -> int:
        """Index of the library viewpoint the arm stands at now, or -1 when between them."""
        g = self._geom
        err = np.max(np.abs(g.qpos - np.asarray(obs["qpos"], float)[None, :]), axis=1)
        k = int(np.argmin(err))
        return k if err[k] <= ARRIVAL_TOLERANCE else -1

    def observe(self, obs: Observation, info: dict) -> None:
        """Called after every step with its observation and info; planners here ignore it."""

    def choose(self, obs: Observation, visited: np.ndarray) -> int:
        """The next viewpoint to scan from (an index into the library)."""
        raise NotImplementedError

    # --- the action ---------------------------------------------------------------------
    def act(self, obs: Observation) -> Action:
        """The action for ``obs``: a viewpoint index, or joint deltas towards one."""
        if self.mode == "viewpoint":
            return int(self.choose(obs, self.visited(obs)))
        return self._joint_act(obs)

    def _joint_act(self, obs: Observation) -> np.ndarray:
        g = self._geom
        q = np.asarray(obs["qpos"], dtype=float)
        if (
            self._target is not None
            and np.max(np.abs(g.qpos[self._target] - q)) <= ARRIVAL_TOLERANCE
        ):
            assert self._visited_joint is not None  # set by reset()
            self._visited_joint[self._target] = True
            self._target = None
        if self._target is None:
            self._target = int(self.choose(obs, self.visited(obs)))
        delta = (g.qpos[self._target] - q) / self._joint_scale
        return np.clip(delta, -1.0, 1.0).astype(np.float32)

    @property
    def _geom(self) -> Geometry:
        if self.geometry is None:
            raise RuntimeError(f"{self.name}: call reset(env) before act(obs)")
        return self.geometry


def detector_threshold(env: gym.Env) -> float | None:
    """The env's detector flag threshold on segment scores, or None where it has none."""
    base: Any = env.unwrapped
    threshold = base.detector.threshold
    return None if threshold is None else float(threshold)


def joint_delta_scale(env: gym.Env) -> np.ndarray:
    """(7,) radians that an action of 1.0 moves each joint in ``action_mode="joint"``."""
    base: Any = env.unwrapped
    return np.full(7, float(base.config.joint_step))

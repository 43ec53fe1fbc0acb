"""The policy interface and the station geometry a planner may use.

A policy sees the environment's observation plus geometry computed from the layout (the
viewpoint library, its visibility of the station's surface samples, joint speeds); it never
reads damage sites, scan labels or anything else that is ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from inspect_env.env.motion import travel_times
from inspect_env.station import surface_samples

Observation = dict[str, np.ndarray]
Action = int | np.ndarray


@runtime_checkable
class Policy(Protocol):
    """One interface for scripted and learned planners.

    ``reset(env, seed)`` is called after every ``env.reset`` (the station may have changed);
    ``act(obs)`` returns an action in ``env.action_space``; ``observe(obs, info)`` is called
    after every step (a planner may read the detector's verdicts there, never ground truth).
    """

    name: str

    def reset(self, env: gym.Env, seed: int | None = None) -> None: ...

    def act(self, obs: Observation) -> Action: ...

    def observe(self, obs: Observation, info: dict) -> None: ...


@dataclass(frozen=True)
class Geometry:
    """What a planner may know about the station: geometry only, no ground truth.

    Attributes
    ----------
    qpos
        (K, 7) joint vectors of the viewpoint library, radians.
    standoff
        (K,) stand-off distance of each viewpoint, metres.
    component
        (K,) index of the component each viewpoint looks at (into ``component_names``).
    visibility
        (K, S) bool: which surface samples each viewpoint sees on the undamaged layout.
    sample_component
        (S,) component index of each surface sample.
    joint_speeds
        (7,) joint speeds, rad/s.
    component_names
        Names of the station's components, in index order.
    valid
        (K,) bool: False for entries that repeat another (a station with fewer views than K).
    n_actions
        Size of the discrete action space.
    positions
        (K, 3) sensor position of each viewpoint in the world, metres.
    sample_positions, sample_normals
        (S, 3) world position and outward unit normal of each surface sample (undamaged
        layout).
    """

    qpos: np.ndarray
    standoff: np.ndarray
    component: np.ndarray
    visibility: np.ndarray
    sample_component: np.ndarray
    joint_speeds: np.ndarray
    component_names: tuple[str, ...]
    valid: np.ndarray
    n_actions: int
    positions: np.ndarray
    sample_positions: np.ndarray
    sample_normals: np.ndarray

    @property
    def n_viewpoints(self) -> int:
        return len(self.qpos)

    @cached_property
    def view_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, S) range from each viewpoint to each surface sample (metres, at least 1e-6)
        and (K, S) cosine of the incidence there (0 where the sample faces away); computed
        once per geometry, so planners handed the same one share it."""
        ray = self.sample_positions[None, :, :] - self.positions[:, None, :]  # (K, S, 3)
        distance = np.maximum(np.linalg.norm(ray, axis=2), 1e-6)
        facing = -(ray * self.sample_normals[None]).sum(axis=2) / distance
        return distance, np.clip(facing, 0.0, 1.0)

    @classmethod
    def from_env(cls, env: gym.Env) -> Geometry:
        """Read the geometry of the station ``env`` holds now (call after each reset)."""
        base: Any = env.unwrapped
        names = tuple(base.component_names)
        index = {name: i for i, name in enumerate(names)}
        vps = list(base.viewpoints)
        qpos = np.array([vp.qpos for vp in vps], dtype=float).reshape(len(vps), 7)
        n_actions = int(base.config.n_viewpoints)
        surface = surface_samples(base.layout)
        return cls(
            qpos=qpos,
            standoff=np.array([vp.standoff for vp in vps], dtype=float),
            component=np.array([index[vp.component] for vp in vps], dtype=np.int64),
            visibility=np.asarray(base.visibility, dtype=bool)[: len(vps)],
            sample_component=np.asarray(base.sample_component, dtype=np.int64),
            joint_speeds=np.asarray(base.joint_speeds, dtype=float),
            component_names=names,
            valid=np.array([getattr(vp, "duplicate_of", -1) < 0 for vp in vps], dtype=bool),
            n_actions=n_actions,
            positions=np.array([vp.position for vp in vps], dtype=float).reshape(len(vps), 3),
            sample_positions=np.asarray(surface.points_world, dtype=float),
            sample_normals=np.asarray(surface.normals_world, dtype=float),
        )

    def travel_time(self, q: np.ndarray) -> np.ndarray:
        """(K,) joint-space travel time from ``q`` to every viewpoint, seconds: the env's own
        move time (:func:`inspect_env.env.motion.travel_times`, as slow as the slowest joint)."""
        return travel_times(q, self.qpos, self.joint_speeds)


def segment_flagged(segment: dict) -> bool:
    """Whether the detector flagged one of ``info["segments"]`` (its verdict, not the truth)."""
    return bool(segment["is_damaged"])


def action_mode(env: gym.Env) -> str:
    """The env's action mode, ``"viewpoint"`` or ``"joint"``."""
    base: Any = env.unwrapped
    return str(base.config.action_mode)

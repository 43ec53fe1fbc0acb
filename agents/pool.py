"""A fixed pool of procedural training stations, so training pays each library build once.

``station="random"`` builds a new layout (and its viewpoint library, seconds of inverse
kinematics and ray casting) at every reset, which would make reinforcement learning on this
machine crawl. :class:`StationPool` draws each episode's station from ``n`` procedural layouts
made with seeds ``0 .. n-1`` (as the env's ``"random"`` makes them: ``random_layout`` on
``default_rng(seed)``), one env per layout, and a new damage draw every reset. The held-out
stations of the comparison come from seeds the pool never uses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from inspect_env import random_layout

HELD_OUT_SEED = 1_000_000
"""First seed of the held-out stations the comparison uses."""
VALIDATION_SEED = 2_000_000
"""First seed of the stations the periodic evaluation during training uses."""
TUNING_LAYOUTS = 4
"""Validation layouts (seeds from :data:`VALIDATION_SEED`) the experiments tune settings on."""
TUNING_SEED = VALIDATION_SEED + 100
"""Reset seed of the experiments' first tuning episode (apart from training's evaluations):
episode ``i`` runs on layout ``i % TUNING_LAYOUTS`` from reset seed ``TUNING_SEED + i``."""


def pool_layouts(n: int, folder: Path, first_seed: int = 0) -> list[Path]:
    """Write (or reuse) the JSON files of the procedural layouts ``first_seed .. + n - 1``."""
    if n < 1:
        raise ValueError(f"pool size must be >= 1, got {n}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in range(first_seed, first_seed + n):
        path = folder / f"random-{seed}.json"
        if not path.exists():
            random_layout(np.random.default_rng(seed), name=f"random-{seed}").save(path)
        paths.append(path)
    return paths


class StationPool(gym.Env):
    """One ``InspectStation-v1`` per layout path; each reset picks one with the reset's seed.

    ``reset(options={"layout_index": i})`` picks layout ``i`` instead (the comparison uses
    this to give every policy the same stations). ``unwrapped`` is the env of the current
    episode, so geometry-reading code (planners, :class:`agents.features.ViewpointFeatures`)
    sees the station in use.
    """

    def __init__(self, layouts: list[Path], **env_kwargs: Any) -> None:
        import inspect_env  # noqa: F401  (registers the env)

        if not layouts:
            raise ValueError("layouts must not be empty")
        self.layouts = [str(p) for p in layouts]
        self._kwargs = env_kwargs
        self._envs: dict[int, gym.Env] = {}
        self._current = self._env(0)
        self.action_space = self._current.action_space
        self.observation_space = self._current.observation_space
        self._pick = np.random.default_rng()

    def _env(self, i: int) -> gym.Env:
        if i not in self._envs:
            self._envs[i] = gym.make("InspectStation-v1", station=self.layouts[i], **self._kwargs)
        return self._envs[i]

    @property
    def unwrapped(self) -> gym.Env:
        return self._current.unwrapped

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        if seed is not None:
            self._pick = np.random.default_rng(seed)
        i = int(self._pick.integers(len(self.layouts)))
        if "layout_index" in options:
            i = int(options.pop("layout_index"))
            if not 0 <= i < len(self.layouts):
                raise ValueError(f"layout_index must be in [0, {len(self.layouts)}), got {i}")
        self._current = self._env(i)
        inner_seed = int(self._pick.integers(2**31))
        return self._current.reset(seed=inner_seed, options=options or None)

    def step(self, action):
        return self._current.step(action)

    def render(self):
        return self._current.render()

    def close(self) -> None:
        for env in self._envs.values():
            env.close()


def tuning_pool(layouts: str | Path = "runs/layouts", **env_kwargs: Any) -> StationPool:
    """The experiments' validation stations (:data:`TUNING_LAYOUTS`) as one env; never the
    held-out ones. ``env_kwargs`` go to every ``InspectStation-v1``."""
    paths = pool_layouts(TUNING_LAYOUTS, Path(layouts), first_seed=VALIDATION_SEED)
    return StationPool(paths, **env_kwargs)


def tuning_options(i: int) -> dict[str, int]:
    """The reset options of tuning episode ``i`` (its layout)."""
    return {"layout_index": i % TUNING_LAYOUTS}


def start_tuning_episode(env: StationPool, policy: Any, i: int) -> Any:
    """Reset ``env`` and ``policy`` for tuning episode ``i``; returns the first observation."""
    obs, _ = env.reset(seed=TUNING_SEED + i, options=tuning_options(i))
    policy.reset(env, seed=TUNING_SEED + i)
    return obs

"""inspect_env: a 7-DoF arm with a LiDAR around a mock space station, for active inspection.

The simulation core: station layouts (:func:`load_layout`, :func:`random_layout`), damage
synthesis (:class:`DamageConfig`), the arm and the world (:func:`build_station`) and the LiDAR
(:class:`Lidar`, :class:`LidarConfig`). Off-screen rendering uses EGL on headless Linux.

The Gymnasium environment: ``import inspect_env`` registers ``InspectStation-v1``
(:class:`InspectStationEnv`, configured by :class:`InspectStationConfig`), and the deprecated
``InspectStation-v0`` (the same env with the per-scan segment finding rule).
"""

import os
import sys

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first `import mujoco`

from inspect_env.damage import TIERS, DamageConfig  # noqa: E402
from inspect_env.env import InspectStationConfig, InspectStationEnv  # noqa: E402
from inspect_env.kinematics import ARM_JOINTS, IKConfig  # noqa: E402
from inspect_env.layout import Layout, layout_from_dict, load_layout, shipped_layouts  # noqa: E402
from inspect_env.lidar import Lidar, LidarConfig, Scan  # noqa: E402
from inspect_env.procedural import random_layout  # noqa: E402
from inspect_env.station import DamageSite, Station, SurfaceSamples, build_station  # noqa: E402

ENV_ID = "InspectStation-v1"
DEPRECATED_ENV_IDS = {
    "InspectStation-v0": {
        "finding": "segment",
        "reward_motion": 0.005,
        "detector_chunk_points": 0,
        "detector_resamples": 1,
    }
}
"""Older versions still registered, with the defaults that reproduce them."""


def _register() -> None:
    import gymnasium as gym

    for env_id, kwargs in ((ENV_ID, {}), *DEPRECATED_ENV_IDS.items()):
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="inspect_env.env.environment:InspectStationEnv",
                max_episode_steps=None,
                kwargs=kwargs,
            )


_register()

__all__ = [
    "ARM_JOINTS",
    "TIERS",
    "DamageConfig",
    "DamageSite",
    "ENV_ID",
    "InspectStationConfig",
    "InspectStationEnv",
    "IKConfig",
    "Layout",
    "Lidar",
    "LidarConfig",
    "Scan",
    "Station",
    "SurfaceSamples",
    "build_station",
    "layout_from_dict",
    "load_layout",
    "random_layout",
    "shipped_layouts",
]

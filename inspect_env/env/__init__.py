"""``InspectStation-v1``: the Gymnasium environment, its config, viewpoint library, detectors,
rendering, replays and benchmark."""

from inspect_env.env.config import InspectStationConfig
from inspect_env.env.environment import InspectStationEnv

__all__ = ["InspectStationConfig", "InspectStationEnv"]

"""Frames of the environment: the station, the arm, the LiDAR's field of view, the latest scan
coloured by detector score (blue: none, red: full evidence, grey: not scored) and the damage
sites found so far (green spheres). Used by ``render()`` and by replays."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from inspect_env.lidar import LidarConfig
from inspect_env.render import (
    CameraView,
    StationRenderer,
    add_frustum,
    add_spheres,
    score_colours,
)
from inspect_env.station import DamageSite, Station

if TYPE_CHECKING:
    from inspect_env.env.environment import InspectStationEnv

FRUSTUM_LENGTH = 1.5
"""Length of the drawn field of view, metres."""


class EnvFrames:
    """Draws environment frames; the GL context is made on the first frame (picklable before)."""

    def __init__(self, width: int, height: int, view: CameraView | None = None) -> None:
        self.renderer = StationRenderer(width, height, shadows=False)
        self.view = view or CameraView()

    def draw(
        self,
        station: Station,
        lidar: LidarConfig,
        points_world: np.ndarray | None,
        evidence: np.ndarray | None,
        found: Sequence[DamageSite],
    ) -> np.ndarray:
        """A frame (H, W, 3) uint8 of ``station`` as it is now with the given overlays
        (``found``: the damage sites to mark as found)."""
        position, rotation = station.sensor_pose()
        found_centers = np.array([s.center_world for s in found]).reshape(-1, 3)
        found_radii = np.array([s.radius for s in found])

        def overlay(scene) -> None:
            add_frustum(scene, position, rotation, lidar.h_fov, lidar.v_fov, FRUSTUM_LENGTH)
            if len(found_centers):
                add_spheres(scene, found_centers, found_radii)

        rgba = None if points_world is None else score_colours(evidence)
        return self.renderer.render(
            station, None, self.view, rgba, overlay=overlay, points_world=points_world
        )

    def frame(self, env: InspectStationEnv) -> np.ndarray:
        """The environment's current frame."""
        station, scan = env.station, env.last_scan
        return self.draw(
            station,
            env.config.lidar,
            None if scan is None else scan.points_world,
            env.last_point_evidence,
            [station.sites[i] for i in env.found_site_ids()],
        )

    def close(self) -> None:
        self.renderer.close()

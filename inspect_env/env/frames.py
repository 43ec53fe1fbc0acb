"""Frames of the environment: the station, the arm, the LiDAR's field of view, the latest scan
coloured by detector score (blue: none, red: full evidence, grey: not scored), the evidence
map's detections (yellow spheres), the damage sites found so far (green spheres) and a caption.
Used by ``render()`` and by replays."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from inspect_env.lidar import LidarConfig
from inspect_env.render import (
    DETECTION_RGBA,
    CameraView,
    StationRenderer,
    add_caption,
    add_frustum,
    add_spheres,
    score_colours,
)
from inspect_env.station import DamageSite, Station

FRUSTUM_LENGTH = 1.5
"""Length of the drawn field of view, metres."""

MIN_DETECTION_RADIUS = 0.06
"""Smallest drawn radius of a detection, metres (one cell would be invisible)."""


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
        detections: np.ndarray | None = None,
        caption: str | None = None,
    ) -> np.ndarray:
        """A frame (H, W, 3) uint8 of ``station`` as it is now with the given overlays
        (``found``: the damage sites to mark as found; ``detections``: (D, 4) centre and
        extent of the map's detections; ``caption``: a line of text on top)."""
        position, rotation = station.sensor_pose()
        found_centers = np.array([s.center_world for s in found]).reshape(-1, 3)
        found_radii = np.array([s.radius for s in found])
        marks = np.zeros((0, 4)) if detections is None else np.asarray(detections).reshape(-1, 4)

        def overlay(scene) -> None:
            add_frustum(scene, position, rotation, lidar.h_fov, lidar.v_fov, FRUSTUM_LENGTH)
            if len(found_centers):
                add_spheres(scene, found_centers, found_radii)
            if len(marks):
                radii = np.maximum(marks[:, 3], MIN_DETECTION_RADIUS)
                add_spheres(scene, marks[:, :3], radii, DETECTION_RGBA)

        rgba = None
        if points_world is not None:
            assert evidence is not None, "points_world needs its evidence"
            rgba = score_colours(evidence)
        frame = self.renderer.render(
            station, None, self.view, rgba, overlay=overlay, points_world=points_world
        )
        return frame if caption is None else add_caption(frame, caption)

    def close(self) -> None:
        self.renderer.close()


def detection_marks(detections: Sequence[dict]) -> np.ndarray:
    """(D, 4) centre and extent of detections as ``info["detections"]`` gives them."""
    rows = [[*d["center_world"], d["extent"]] for d in detections]
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def caption(
    scan: int, budget: int, found: int, sites: int, detections: int, coverage: float
) -> str:
    """The caption of a frame: where the episode stands."""
    return (
        f"scan {scan} of {budget}  |  sites found {found}/{sites}  |  "
        f"open detections {detections}  |  coverage {100 * coverage:.0f} %"
    )

"""Off-screen rendering of a station, the arm and a LiDAR scan (MuJoCo ``Renderer``).

Headless Linux uses EGL (``MUJOCO_GL=egl``, set on ``import inspect_env`` unless already set).
The GL context is created on the first :meth:`StationRenderer.render` call, not before, so
objects holding a renderer can be pickled or sent to worker processes before they draw.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from inspect_env.lidar import Scan
from inspect_env.station import Station

POINT_RADIUS = 0.035
"""Radius of the spheres that draw scan points, metres."""

DAMAGE_RGBA = np.array([0.95, 0.15, 0.1, 1.0], dtype=np.float32)
SURFACE_RGBA = np.array([0.1, 0.75, 0.95, 1.0], dtype=np.float32)


@dataclass(frozen=True)
class CameraView:
    """A free camera orbiting a point (angles in degrees, like MuJoCo's viewer).

    ``lookat`` defaults to the station's centre and ``distance`` to ``distance_scale`` times
    the station's bounding-box diagonal.
    """

    azimuth: float = 135.0
    elevation: float = -25.0
    distance_scale: float = 0.9
    lookat: tuple[float, float, float] | None = None
    distance: float | None = None

    @classmethod
    def looking_from(
        cls, eye: np.ndarray, target: np.ndarray, distance: float | None = None
    ) -> CameraView:
        """A view of ``target`` from the direction of ``eye`` (default distance: |eye - target|)."""
        forward = np.asarray(target, float) - np.asarray(eye, float)
        azimuth = float(np.degrees(np.arctan2(forward[1], forward[0])))
        elevation = float(np.degrees(np.arcsin(forward[2] / np.linalg.norm(forward))))
        return cls(
            azimuth=azimuth,
            elevation=elevation,
            lookat=tuple(float(t) for t in target),
            distance=float(distance or np.linalg.norm(forward)),
        )


class StationRenderer:
    """Renders RGB frames of a station; the GL context is made lazily on first use."""

    def __init__(self, width: int = 640, height: int = 480, max_points: int = 8192) -> None:
        if width < 16 or height < 16:
            raise ValueError(f"render size must be at least 16 x 16, got {width} x {height}")
        self.width, self.height, self.max_points = width, height, max_points
        self._renderer: mujoco.Renderer | None = None
        self._model: mujoco.MjModel | None = None

    def render(
        self,
        station: Station,
        scan: Scan | None = None,
        view: CameraView | None = None,
        point_rgba: np.ndarray | None = None,
    ) -> np.ndarray:
        """An RGB frame (height, width, 3) uint8 of the station with the arm and ``scan``.

        Scan points are drawn as small spheres: red on damage, blue elsewhere, unless
        ``point_rgba`` (N, 4) gives each point's colour.
        """
        if self._renderer is None or self._model is not station.model:
            self.close()
            self._ensure_framebuffer(station.model)
            self._renderer = mujoco.Renderer(
                station.model, self.height, self.width, max_geom=self.max_points + 2000
            )
            self._model = station.model
        view = view or CameraView()
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        lo, hi = station.bounds
        camera.lookat[:] = (lo + hi) / 2 if view.lookat is None else view.lookat
        camera.distance = (
            view.distance_scale * float(np.linalg.norm(hi - lo))
            if view.distance is None
            else view.distance
        )
        camera.azimuth, camera.elevation = view.azimuth, view.elevation
        self._renderer.update_scene(station.data, camera)
        if scan is not None and len(scan):
            self._draw_points(scan, point_rgba)
        return self._renderer.render()

    def _draw_points(self, scan: Scan, point_rgba: np.ndarray | None) -> None:
        scene = self._renderer.scene
        room = min(len(scan), scene.maxgeom - scene.ngeom, self.max_points)
        keep = np.linspace(0, len(scan) - 1, room).astype(int) if room < len(scan) else None
        points = scan.points_world if keep is None else scan.points_world[keep]
        if point_rgba is None:
            sites = scan.site_id if keep is None else scan.site_id[keep]
            colours = np.where((sites >= 0)[:, None], DAMAGE_RGBA, SURFACE_RGBA)
        else:
            colours = np.asarray(point_rgba, dtype=np.float32)
            colours = colours if keep is None else colours[keep]
        size = np.array([POINT_RADIUS, 0.0, 0.0])
        eye = np.eye(3).ravel()
        for point, rgba in zip(points, colours, strict=True):
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_SPHERE, size, point, eye, rgba)
            scene.ngeom += 1

    @staticmethod
    def _ensure_framebuffer(model: mujoco.MjModel) -> None:
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, 1920)
        model.vis.global_.offheight = max(model.vis.global_.offheight, 1080)

    def close(self) -> None:
        """Release the GL context (a new one is made on the next render)."""
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        self._model = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None
        state["_model"] = None
        return state

"""Off-screen rendering of a station, the arm and a LiDAR scan (MuJoCo ``Renderer``).

Headless Linux uses EGL (``MUJOCO_GL=egl``, set on ``import inspect_env`` unless already set).
The GL context is created on the first :meth:`StationRenderer.render` call, not before, so
objects holding a renderer can be pickled or sent to worker processes before they draw.

A GL context does not survive ``fork``: a child forked after its parent made one would hang in
its first render (the inherited EGL state), so it gets a ``RuntimeError`` instead, saying to start
workers with the ``"forkserver"`` or ``"spawn"`` method.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from detector.validation import check_finite_fields
from inspect_env.lidar import Scan
from inspect_env.station import Station

DAMAGE_RGBA = np.array([0.95, 0.15, 0.1, 1.0], dtype=np.float32)
SURFACE_RGBA = np.array([0.1, 0.75, 0.95, 1.0], dtype=np.float32)

_gl_pid: int | None = None
"""Id of the process that made this process's first GL context (inherited by forked children)."""


def _check_gl_process() -> None:
    """Raise ``RuntimeError`` in a process forked after its parent made a GL context."""
    global _gl_pid
    if _gl_pid is None:
        _gl_pid = os.getpid()
    elif _gl_pid != os.getpid() and os.environ.get("MUJOCO_GL") != "osmesa":
        raise RuntimeError(
            f"this process (pid {os.getpid()}) was forked from process {_gl_pid} after it made "
            f"a GL context ({os.environ.get('MUJOCO_GL', 'default')} backend), which hangs the "
            "first render; start worker processes with the 'forkserver' or 'spawn' start "
            "method instead (e.g. gym.vector.AsyncVectorEnv(..., context='forkserver'), "
            "multiprocessing.get_context('spawn'))"
        )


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

    def __post_init__(self) -> None:
        check_finite_fields(self)

    @classmethod
    def looking_from(
        cls, eye: np.ndarray, target: np.ndarray, distance: float | None = None
    ) -> CameraView:
        """A view of ``target`` from the direction of ``eye`` (default distance: |eye - target|)."""
        forward = np.asarray(target, float) - np.asarray(eye, float)
        azimuth = float(np.degrees(np.arctan2(forward[1], forward[0])))
        elevation = float(np.degrees(np.arcsin(forward[2] / np.linalg.norm(forward))))
        x, y, z = (float(t) for t in target)
        return cls(
            azimuth=azimuth,
            elevation=elevation,
            lookat=(x, y, z),
            distance=float(distance or np.linalg.norm(forward)),
        )


class StationRenderer:
    """Renders RGB frames of a station; the GL context is made lazily on first use."""

    def __init__(
        self, width: int = 640, height: int = 480, max_points: int = 8192, shadows: bool = True
    ) -> None:
        if width < 16 or height < 16:
            raise ValueError(f"render size must be at least 16 x 16, got {width} x {height}")
        self.width, self.height, self.max_points = width, height, max_points
        self.shadows = shadows
        """Shadows and reflections (about 3x the frame time with software OpenGL)."""
        self._renderer: mujoco.Renderer | None = None
        self._model: mujoco.MjModel | None = None

    def render(
        self,
        station: Station,
        scan: Scan | None = None,
        view: CameraView | None = None,
        point_rgba: np.ndarray | None = None,
        overlay: Callable[[mujoco.MjvScene], None] | None = None,
        points_world: np.ndarray | None = None,
    ) -> np.ndarray:
        """An RGB frame (height, width, 3) uint8 of the station with the arm and ``scan``.

        Scan points (or ``points_world`` (N, 3) when given) are splatted into the frame as
        small discs, hidden where the scene is in front of them (depth test against the
        rendered depth): red on damage, blue elsewhere, unless ``point_rgba`` (N, 4) gives
        each point's colour. ``overlay`` may add geoms to the scene (see :func:`add_frustum`,
        :func:`add_spheres`) before it is drawn.
        """
        _check_gl_process()
        if self._renderer is None or self._model is not station.model:
            self.close()
            self._ensure_framebuffer(station.model)
            self._renderer = mujoco.Renderer(station.model, self.height, self.width, max_geom=2000)
            self._model = station.model
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.shadows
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
        renderer = self._renderer
        renderer.update_scene(station.data, camera)
        if overlay is not None:
            overlay(renderer.scene)
        frame = renderer.render()
        if points_world is None and scan is not None:
            points_world = scan.points_world
            if point_rgba is None:
                point_rgba = np.where((scan.site_id >= 0)[:, None], DAMAGE_RGBA, SURFACE_RGBA)
        if points_world is None or len(points_world) == 0:
            return frame
        if point_rgba is None:
            point_rgba = np.broadcast_to(SURFACE_RGBA, (len(points_world), 4))
        renderer.enable_depth_rendering()
        depth = renderer.render()
        renderer.disable_depth_rendering()
        keep = np.linspace(0, len(points_world) - 1, min(len(points_world), self.max_points))
        keep = keep.astype(int)
        return splat_points(
            frame.copy(),
            depth,
            renderer.scene.camera[0],
            np.asarray(points_world, dtype=np.float64)[keep],
            np.asarray(point_rgba, dtype=np.float32)[keep],
        )

    @property
    def scene(self) -> mujoco.MjvScene | None:
        """The scene of the last frame (None before the first render)."""
        return None if self._renderer is None else self._renderer.scene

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


DEPTH_TOLERANCE = 0.05
"""A splatted point shows when it is at most this far behind the rendered surface, metres."""


def splat_points(
    frame: np.ndarray,
    depth: np.ndarray,
    gl_camera: mujoco.MjvGLCamera,
    points_world: np.ndarray,
    rgba: np.ndarray,
    radius_px: int | None = None,
) -> np.ndarray:
    """Draw points (N, 3) into ``frame`` (H, W, 3) as discs of ``radius_px`` pixels (default:
    1 per 240 rows), nearest on top, skipping points hidden behind the ``depth`` (H, W) image
    (metres along the view axis, as ``mujoco.Renderer`` returns it) of camera ``gl_camera``."""
    h, w = depth.shape
    pos = np.asarray(gl_camera.pos, dtype=np.float64)
    forward = np.asarray(gl_camera.forward, dtype=np.float64)
    up = np.asarray(gl_camera.up, dtype=np.float64)
    right = np.cross(forward, up)
    near = gl_camera.frustum_near
    d = points_world - pos
    z = d @ forward
    front = z > near
    d, z, rgba = d[front], z[front], rgba[front]
    bottom, top = gl_camera.frustum_bottom, gl_camera.frustum_top
    half_w = (top - bottom) / 2 * w / h
    center = gl_camera.frustum_center
    xn, yn = (d @ right) * near / z, (d @ up) * near / z
    col = ((xn - (center - half_w)) / (2 * half_w) * w).astype(int)
    row = ((1 - (yn - bottom) / (top - bottom)) * h).astype(int)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    col, row, z, rgba = col[inside], row[inside], z[inside], rgba[inside]
    shown = z <= depth[row, col] + DEPTH_TOLERANCE
    col, row, z, rgba = col[shown], row[shown], z[shown], rgba[shown]
    order = np.argsort(-z)  # far first, so nearer points are drawn over them
    col, row = col[order], row[order]
    colour = (np.clip(rgba[order, :3], 0, 1) * 255).astype(np.uint8)
    r = max(1, h // 240) if radius_px is None else radius_px
    for dr in range(-r, r + 1):
        for dc in range(-r, r + 1):
            if dr * dr + dc * dc > r * r + r:
                continue
            rr, cc = np.clip(row + dr, 0, h - 1), np.clip(col + dc, 0, w - 1)
            frame[rr, cc] = colour
    return frame


FRUSTUM_RGBA = np.array([1.0, 0.85, 0.2, 0.9], dtype=np.float32)
FOUND_RGBA = np.array([0.2, 0.95, 0.3, 0.45], dtype=np.float32)


def add_frustum(
    scene: mujoco.MjvScene,
    position: np.ndarray,
    rotation: np.ndarray,
    h_fov: float,
    v_fov: float,
    length: float,
    rgba: np.ndarray = FRUSTUM_RGBA,
) -> None:
    """Draw a sensor's field of view: lines from ``position`` to the corners at ``length``
    metres along the boresight (sensor +z; ``rotation`` is sensor -> world) and the far rim."""
    tx, ty = np.tan(h_fov / 2), np.tan(v_fov / 2)
    corners_sensor = np.array([[tx, ty, 1.0], [-tx, ty, 1.0], [-tx, -ty, 1.0], [tx, -ty, 1.0]])
    corners = position + length * corners_sensor @ np.asarray(rotation).T
    segments = [(position, c) for c in corners]
    segments += [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    for start, end in segments:
        geom = _add_geom(scene, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3), rgba)
        if geom is None:
            return
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, 3.0, start, end)


def add_spheres(
    scene: mujoco.MjvScene, centers: np.ndarray, radii: np.ndarray, rgba: np.ndarray = FOUND_RGBA
) -> None:
    """Draw translucent spheres (e.g. found damage sites) at ``centers`` (M, 3)."""
    for center, radius in zip(np.asarray(centers), np.asarray(radii), strict=True):
        size = np.array([radius, 0.0, 0.0])
        if _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, size, center, rgba) is None:
            return


def _add_geom(
    scene: mujoco.MjvScene, kind: int, size: np.ndarray, pos: np.ndarray, rgba: np.ndarray
) -> mujoco.MjvGeom | None:
    """Initialise the scene's next free geom (unrotated); None when the scene is full."""
    if scene.ngeom >= scene.maxgeom:
        return None
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, kind, size, pos, np.eye(3).ravel(), rgba)
    scene.ngeom += 1
    return geom


def score_colours(evidence: np.ndarray) -> np.ndarray:
    """RGBA (N, 4) for damage evidence in [0, 1] (blue -> yellow -> red); NaN (unscored) grey."""
    e = np.clip(np.nan_to_num(np.asarray(evidence, dtype=np.float32), nan=0.0), 0.0, 1.0)
    rgba = np.empty((len(e), 4), dtype=np.float32)
    rgba[:, 0] = np.clip(2 * e, 0, 1) * 0.95 + 0.05
    rgba[:, 1] = np.where(e < 0.5, 0.45 + 0.5 * e, 1.4 - 1.3 * e)
    rgba[:, 2] = np.clip(1 - 2 * e, 0, 1) * 0.9
    rgba[:, 3] = 1.0
    rgba[np.isnan(evidence)] = (0.55, 0.55, 0.55, 1.0)
    return rgba


DETECTION_RGBA = np.array([1.0, 0.85, 0.1, 0.45], dtype=np.float32)
"""Colour of the evidence map's detections in frames (translucent yellow)."""


CAPTION_MIN_HEIGHT = 160
"""Frames lower than this (pixels) get no caption: the text would cover the scene."""


def add_caption(frame: np.ndarray, text: str) -> np.ndarray:
    """``frame`` (H, W, 3) uint8 with ``text`` written on a dark band along its top
    (unchanged when the frame is lower than :data:`CAPTION_MIN_HEIGHT`)."""
    from PIL import Image, ImageDraw, ImageFont

    if frame.shape[0] < CAPTION_MIN_HEIGHT:
        return frame
    image = Image.fromarray(frame)
    size = frame.shape[0] // 30
    font = ImageFont.load_default(size=size)
    draw = ImageDraw.Draw(image)
    draw.rectangle((0, 0, frame.shape[1], int(size * 1.6)), fill=(20, 20, 28))
    draw.text((int(size * 0.5), int(size * 0.25)), text, fill=(240, 240, 240), font=font)
    return np.asarray(image)

"""The viewpoint library of a layout: reachable, collision-free sensor poses around its
components, what each one sees, and the moves between them.

:func:`build_library` finds the poses (:mod:`inspect_env.env.viewpoint_search`); everything
else is computed on first use and kept:

- **Scans.** A viewpoint's ideal scan of the undamaged station (no noise, no dropout) gives
  its raw ray hits (in viewpoint mode the environment reuses them and recasts only the rays
  that land near damage, :mod:`inspect_env.env.scanning`), the samples each ray sees
  (:mod:`inspect_env.env.coverage`) and so its row of ``visibility`` (K, S). A viewpoint is
  scanned when the environment first scans from it or when ``visibility`` is first read (then
  all of them).
- **Moves.** Whether the straight joint-space move between two viewpoints is free is checked
  when :meth:`ViewpointLibrary.path` first needs it; the move from home is checked while
  building, so every viewpoint can be reached from every other one, through home if need be.

The disk cache (:mod:`inspect_env.env.viewpoint_cache`) keeps the poses and, beside them, the
scans and moves computed so far. Everything is deterministic: a scan or move check gives the
same result whenever it runs.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from inspect_env.env import viewpoint_cache as cache
from inspect_env.env.coverage import NEIGHBOURS, Coverage
from inspect_env.env.motion import segment_is_free
from inspect_env.env.viewpoint_search import (
    LINE_OF_SIGHT_TOLERANCE,
    SENSOR_CLEARANCE,
    Viewpoint,
    find_viewpoints,
)
from inspect_env.layout import Layout
from inspect_env.lidar import Lidar, LidarConfig, RayHits
from inspect_env.station import Station, build_station, surface_samples

__all__ = [
    "LINE_OF_SIGHT_TOLERANCE",
    "SENSOR_CLEARANCE",
    "NominalScan",
    "Viewpoint",
    "ViewpointLibrary",
    "build_library",
    "get_library",
]

_SCAN_LOCK = threading.Lock()  # module-level: libraries pickle with the envs that hold them

NominalScan = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""One viewpoint's ideal scan of the undamaged station: per ray its geom id (R,) int32,
distance (R,) float64, normal (R, 3) float32 and seen samples (R, NEIGHBOURS) int32."""


class ViewpointLibrary:
    """The ``K`` viewpoints of a layout; their scans, visibility and moves on first use.

    Parameters
    ----------
    key : the cache key of the settings (:func:`~inspect_env.env.viewpoint_cache.library_key`).
    layout : the layout the viewpoints are for.
    viewpoints : the ``K`` entries, in action order.
    lidar : the raster the scans use (noise and dropout are ignored: scans are ideal).
    station : the undamaged station, if at hand (else built on the first scan).
    """

    def __init__(
        self,
        key: str,
        layout: Layout,
        viewpoints: tuple[Viewpoint, ...],
        lidar: LidarConfig,
        station: Station | None = None,
    ) -> None:
        self.key = key
        self.layout = layout
        self.viewpoints = viewpoints
        self.lidar = lidar
        self._station = station
        self._scanner: Lidar | None = None
        self._coverage: Coverage | None = None
        self.scans: dict[int, NominalScan] = {}
        """Ideal scans made so far, by viewpoint (a duplicate shares its original's)."""
        self.paths: dict[tuple[int, int], bool] = {}
        """Moves checked so far: ``(a, b)`` with ``a < b`` -> whether the straight move is free."""
        self.file: Path | None = None
        """The disk cache's file of this library (set by :func:`get_library`), if any."""
        self._saved = (0, 0)  # scans and moves the disk cache holds
        self._visibility: np.ndarray | None = None
        self.qpos = np.stack([v.qpos for v in viewpoints])
        self.positions = np.stack([v.position for v in viewpoints])
        axes = np.stack([v.look_at - v.position for v in viewpoints])
        self.boresights = axes / np.linalg.norm(axes, axis=1, keepdims=True)

    def __len__(self) -> int:
        return len(self.viewpoints)

    # ------------------------------------------------------------------ scans
    def _original(self, k: int) -> int:
        duplicate = self.viewpoints[k].duplicate_of
        return k if duplicate < 0 else duplicate

    def scan(self, k: int) -> NominalScan:
        """Viewpoint ``k``'s ideal scan of the undamaged station (made on first use)."""
        k = self._original(k)
        if k not in self.scans:
            with _SCAN_LOCK:  # a library's station is shared by the envs of a process
                if k not in self.scans:
                    self.scans[k] = self._scan(k)
                    self._visibility = None
        return self.scans[k]

    def _scan(self, k: int) -> NominalScan:
        if self._station is None:
            self._station = build_station(self.layout)
        if self._scanner is None:
            self._scanner = Lidar(self.lidar)
            self._coverage = Coverage(self._station.surface)
        station, scanner = self._station, self._scanner
        station.set_arm(self.qpos[k])
        origin, rotation = station.sensor_pose()
        hits = scanner.cast(station, origin, rotation)
        normal = hits.normal.astype(np.float32)
        ideal = scanner.finish(  # no rng: ideal, points are the true hits
            station, RayHits(hits.index, hits.geom_id, hits.dist, normal.astype(np.float64)),
            origin, rotation,
        )  # fmt: skip
        samples = np.full((len(hits.index), NEIGHBOURS), -1, dtype=np.int32)
        assert self._coverage is not None  # made with the scanner
        samples[ideal.ray_index] = self._coverage.samples_near(
            ideal.points_world.astype(np.float64), ideal.component_id
        )
        station.set_arm(station.kinematics.home)
        return hits.geom_id, hits.dist, normal, samples

    def nominal_hits(self, k: int) -> RayHits:
        """All rays of viewpoint ``k`` cast on the undamaged station."""
        geom, dist, normal, _ = self.scan(k)
        return RayHits(np.arange(len(geom), dtype=np.int32), geom, dist, normal.astype(np.float64))

    def nominal_samples(self, k: int) -> np.ndarray:
        """(R, NEIGHBOURS) int32: the surface samples each ray of viewpoint ``k`` sees on the
        undamaged station (-1 pads; rays that miss see none)."""
        return self.scan(k)[3]

    @property
    def visibility(self) -> np.ndarray:
        """(K, S) bool: samples each viewpoint's ideal scan sees (scans every viewpoint on
        first read)."""
        if self._visibility is None:
            n_samples = len(surface_samples(self.layout))
            visibility = np.zeros((len(self), n_samples), dtype=bool)
            for k in range(len(self)):
                near = self.scan(k)[3]
                visibility[k, near[near >= 0]] = True
            self._visibility = visibility
        return self._visibility

    # ------------------------------------------------------------------ moves
    def path(self, station: Station, start: int, goal: int) -> list[np.ndarray]:
        """Joint-space waypoints from viewpoint ``start`` (-1: home) to viewpoint ``goal``.

        Straight when that move is collision-free, else through the home pose (always free by
        construction). Results are kept per pair (they depend on the layout only).
        """
        home = station.kinematics.home
        q_start = home if start < 0 else self.qpos[start]
        q_goal = self.qpos[goal]
        if start < 0 or start == goal:
            return [q_start, q_goal]
        pair = (min(start, goal), max(start, goal))
        direct = self.paths.get(pair)
        if direct is None:
            direct = self.paths[pair] = segment_is_free(station, q_start, q_goal)
        return [q_start, q_goal] if direct else [q_start, home, q_goal]

    def warm_paths(self, station: Station) -> int:
        """Check every pair of viewpoints now (instead of on first use); returns the count."""
        for a in range(len(self)):
            for b in range(a + 1, len(self)):
                self.path(station, a, b)
        return len(self.paths)

    def load_cached(self) -> None:
        """Merge the scans and moves earlier runs wrote beside :attr:`file`, if any."""
        if self.file is None:
            return
        k, rays = len(self), self.lidar.n_rays
        for i, scan in cache.read_scans(cache.scans_path(self.file), k, rays).items():
            self.scans.setdefault(i, scan)
        for pair, free in cache.read_paths(cache.paths_path(self.file), k).items():
            self.paths.setdefault(pair, free)
        self._saved = (len(self.scans), len(self.paths))

    def save_paths(self) -> None:
        """Write the scans and moves computed so far beside :attr:`file` (merged with what
        is there), if there are new ones."""
        if self.file is None:
            return
        if len(self.scans) > self._saved[0]:
            cache.write_scans(cache.scans_path(self.file), self.scans, len(self), self.lidar.n_rays)
        if len(self.paths) > self._saved[1]:
            cache.write_paths(cache.paths_path(self.file), self.paths, len(self))
        self._saved = (len(self.scans), len(self.paths))


def build_library(
    layout: Layout,
    n_viewpoints: int,
    standoffs: Sequence[float],
    lidar: LidarConfig,
    key: str = "",
) -> ViewpointLibrary:
    """Find the viewpoints of ``layout`` (see :mod:`inspect_env.env.viewpoint_search`);
    deterministic. Scans and moves are left for first use."""
    station = build_station(layout)
    found = find_viewpoints(station, n_viewpoints, standoffs)
    return ViewpointLibrary(key, layout, tuple(found), lidar, station)


def get_library(
    layout: Layout,
    n_viewpoints: int,
    standoffs: Sequence[float],
    lidar: LidarConfig,
    disk: bool = True,
) -> ViewpointLibrary:
    """The library for these settings: from memory, from the disk cache (a damaged file is
    rebuilt, with a warning), or built and cached (:mod:`inspect_env.env.viewpoint_cache`);
    ``disk=False`` keeps it in this process's memory only."""
    key = cache.library_key(layout, n_viewpoints, standoffs, lidar)
    library = cache.recall(key)
    if isinstance(library, ViewpointLibrary):
        return library
    if not disk:
        library = build_library(layout, n_viewpoints, standoffs, lidar, key)
        cache.remember(key, library)
        return library
    path = cache.library_path(layout, key)
    viewpoints = cache.load_viewpoints(path, key) if path.exists() else None
    if viewpoints is not None:
        library = ViewpointLibrary(key, layout, viewpoints, lidar)
    else:
        library = build_library(layout, n_viewpoints, standoffs, lidar, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        cache.save_viewpoints(path, key, library.viewpoints)
    library.file = path
    library.load_cached()
    cache.remember(key, library)
    return library

"""The viewpoint library: reachable, collision-free sensor poses around a station's components.

Computed once per layout and library settings, deterministic, and cached on disk (under
``$INSPECT_ENV_CACHE``, default ``~/.cache/inspect_env``) keyed by a hash of the layout, the
settings, the LiDAR raster and :data:`LIBRARY_VERSION`.

**How it is built.** The ``K`` viewpoints are shared out among the components in proportion to
the square root of their visible surface (every component gets at least one when ``K`` allows).
A component's targets are its ground-truth surface samples in farthest-point order, so they
spread over it. For the ``j``-th target the stand-offs are tried starting at
``standoffs[j % len(standoffs)]``; at each stand-off the sensor is placed along the surface
normal, then tilted 25 and 50 degrees around it
(:func:`inspect_env.viewpoints.candidate_positions`).
A candidate is kept when the sensor position is at least :data:`SENSOR_CLEARANCE` from every
component, inverse kinematics reaches it without collision, the target is in the line of sight
(the boresight ray hits the target's component within 5 cm of it), and the straight joint-space
move from the home pose to it is collision-free (so every viewpoint can be reached from every
other one, through home if need be). Whether the straight move between two viewpoints is free
is checked on first use and kept (``*.paths.npz`` beside the library, written on ``close()``).
Components whose targets run out leave their share to the
others; if the whole station yields fewer than ``K`` views, the list is repeated cyclically
(``Viewpoint.duplicate_of`` says which).

**Visibility.** For every viewpoint the undamaged station is scanned once, ideally (no noise,
no dropout); the samples those returns see (:mod:`inspect_env.env.coverage`) are the
viewpoint's row of ``visibility`` (K, S). The raw ray hits are kept too: in viewpoint mode the
environment reuses them and recasts only the rays that land near damage
(:mod:`inspect_env.env.scanning`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import zipfile
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import mujoco
import numpy as np

from inspect_env.env.coverage import COVERAGE_RADIUS, NEIGHBOURS, Coverage
from inspect_env.env.motion import segment_is_free
from inspect_env.kinematics import IKConfig
from inspect_env.layout import Layout
from inspect_env.lidar import Lidar, LidarConfig, RayHits
from inspect_env.progress import progress
from inspect_env.station import STATION_GROUP, SURFACE_DENSITY, Station, build_station
from inspect_env.viewpoints import TILTS, candidate_positions

LIBRARY_VERSION = 2
"""Bumped whenever the construction changes, so stale cache files are never read."""

SENSOR_CLEARANCE = 0.4
"""Smallest distance from a viewpoint's sensor position to any component, metres."""

LINE_OF_SIGHT_TOLERANCE = 0.05
"""The boresight ray must hit the target's component this close to the target, metres."""

_TARGETS_PER_VIEW = 12  # targets a component may try per viewpoint it still owes
_MEMORY_CACHE = 8  # libraries kept in memory per process


@dataclass(frozen=True, eq=False)
class Viewpoint:
    """One library entry: a sensor pose the arm can reach (world frame, metres, radians)."""

    index: int
    qpos: np.ndarray = field(repr=False)
    """(7,) joint vector putting the LiDAR at ``position`` looking at ``look_at``."""
    position: np.ndarray = field(repr=False)
    look_at: np.ndarray = field(repr=False)
    component: str
    component_id: int
    standoff: float
    """Distance from ``position`` to ``look_at``, metres."""
    tilt: float
    """Angle between the view axis and the target's surface normal, radians."""
    duplicate_of: int = -1
    """Index of the entry this one repeats (only when the station has fewer views than K)."""


class ViewpointLibrary:
    """The ``K`` viewpoints of a layout, their visibility and their nominal ray hits."""

    def __init__(
        self,
        key: str,
        viewpoints: tuple[Viewpoint, ...],
        visibility: np.ndarray,
        hit_geom: np.ndarray,
        hit_dist: np.ndarray,
        hit_normal: np.ndarray,
        hit_samples: np.ndarray,
    ) -> None:
        self.key = key
        self.viewpoints = viewpoints
        self.visibility = visibility
        """(K, S) bool: samples each viewpoint sees on the undamaged layout."""
        self._hit_geom, self._hit_dist, self._hit_normal = hit_geom, hit_dist, hit_normal
        self._hit_samples = hit_samples
        self._paths: dict[tuple[int, int], bool] = {}
        self._paths_saved = 0
        self.paths_file: Path | None = None
        """Where :meth:`save_paths` keeps the checked moves (set by :func:`get_library`)."""
        self.qpos = np.stack([v.qpos for v in viewpoints])
        self.positions = np.stack([v.position for v in viewpoints])
        axes = np.stack([v.look_at - v.position for v in viewpoints])
        self.boresights = axes / np.linalg.norm(axes, axis=1, keepdims=True)

    def __len__(self) -> int:
        return len(self.viewpoints)

    def nominal_hits(self, k: int) -> RayHits:
        """All rays of viewpoint ``k`` cast on the undamaged station (read-only arrays)."""
        n = self._hit_geom.shape[1]
        return RayHits(
            np.arange(n, dtype=np.int32),
            self._hit_geom[k],
            self._hit_dist[k],
            self._hit_normal[k].astype(np.float64),
        )

    def nominal_samples(self, k: int) -> np.ndarray:
        """(R, NEIGHBOURS) int32: the surface samples each ray of viewpoint ``k`` sees on the
        undamaged station (-1 pads; rays that miss see none)."""
        return self._hit_samples[k]

    def path(self, station: Station, start: int, goal: int) -> list[np.ndarray]:
        """Joint-space waypoints from viewpoint ``start`` (-1: home) to viewpoint ``goal``.

        Straight when that move is collision-free, else through the home pose (always free by
        construction). Results are cached per pair (they depend on the layout only).
        """
        home = station.kinematics.home
        q_start = home if start < 0 else self.qpos[start]
        q_goal = self.qpos[goal]
        if start < 0 or start == goal:
            return [q_start, q_goal]
        pair = (min(start, goal), max(start, goal))
        direct = self._paths.get(pair)
        if direct is None:
            direct = self._paths[pair] = segment_is_free(station, q_start, q_goal)
        return [q_start, q_goal] if direct else [q_start, home, q_goal]

    def warm_paths(self, station: Station) -> int:
        """Check every pair of viewpoints now (instead of on first use); returns the count."""
        for a in range(len(self)):
            for b in range(a + 1, len(self)):
                self.path(station, a, b)
        return len(self._paths)

    def load_paths(self) -> None:
        """Merge the moves checked by earlier runs (``paths_file``), if any."""
        if self.paths_file is None or not self.paths_file.exists():
            return
        try:
            with np.load(self.paths_file) as data:
                pairs, free = data["pairs"], data["free"]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            return
        for (a, b), ok in zip(pairs.tolist(), free.tolist(), strict=True):
            self._paths.setdefault((a, b), bool(ok))
        self._paths_saved = len(self._paths)

    def save_paths(self) -> None:
        """Write the checked moves to ``paths_file`` (merged with what is there), if new."""
        if self.paths_file is None or len(self._paths) <= self._paths_saved:
            return
        self.load_paths()
        pairs = np.array(list(self._paths), dtype=np.int32).reshape(-1, 2)
        tmp = self.paths_file.with_name(self.paths_file.name + f".{os.getpid()}.tmp.npz")
        np.savez(tmp, pairs=pairs, free=np.array(list(self._paths.values()), dtype=bool))
        tmp.replace(self.paths_file)
        self._paths_saved = len(self._paths)

    # ------------------------------------------------------------------ persistence
    def save(self, path: Path) -> Path:
        """Write the library to ``path`` (``.npz``) atomically."""
        meta = {
            "key": self.key,
            "viewpoints": [
                {
                    "component": v.component,
                    "component_id": v.component_id,
                    "standoff": v.standoff,
                    "tilt": v.tilt,
                    "duplicate_of": v.duplicate_of,
                }
                for v in self.viewpoints
            ],
        }
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
        np.savez_compressed(
            tmp,
            meta=np.array(json.dumps(meta)),
            qpos=self.qpos,
            position=self.positions,
            look_at=np.stack([v.look_at for v in self.viewpoints]),
            visibility=np.packbits(self.visibility, axis=1),
            n_samples=np.array(self.visibility.shape[1]),
            hit_geom=self._hit_geom,
            hit_dist=self._hit_dist,
            hit_normal=self._hit_normal,
            hit_samples=self._hit_samples,
        )
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path) -> ViewpointLibrary:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            viewpoints = tuple(
                Viewpoint(
                    index=k,
                    qpos=data["qpos"][k],
                    position=data["position"][k],
                    look_at=data["look_at"][k],
                    **entry,
                )
                for k, entry in enumerate(meta["viewpoints"])
            )
            n_samples = int(data["n_samples"])
            visibility = np.unpackbits(data["visibility"], axis=1, count=n_samples).astype(bool)
            return cls(
                meta["key"],
                viewpoints,
                visibility,
                data["hit_geom"],
                data["hit_dist"],
                data["hit_normal"],
                data["hit_samples"],
            )


def library_key(
    layout: Layout, n_viewpoints: int, standoffs: Sequence[float], lidar: LidarConfig
) -> str:
    """Hash of everything a library depends on."""
    geometry = {
        k: v
        for k, v in asdict(lidar).items()
        if k not in ("range_noise", "dropout") and not k.startswith("pose_error")
    }
    blob = json.dumps(
        {
            "version": LIBRARY_VERSION,
            "layout": layout.to_dict(),
            "n_viewpoints": n_viewpoints,
            "standoffs": [float(s) for s in standoffs],
            "tilts": [float(t) for t in TILTS],
            "lidar": geometry,
            "ik": asdict(IKConfig()),
            "surface_density": SURFACE_DENSITY,
            "coverage": [COVERAGE_RADIUS, NEIGHBOURS],
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def cache_dir() -> Path:
    """Where libraries are cached: ``$INSPECT_ENV_CACHE`` or ``~/.cache/inspect_env``."""
    root = os.environ.get("INSPECT_ENV_CACHE") or Path.home() / ".cache" / "inspect_env"
    return Path(root) / "viewpoints"


_memory: OrderedDict[str, ViewpointLibrary] = OrderedDict()


def get_library(
    layout: Layout,
    n_viewpoints: int,
    standoffs: Sequence[float],
    lidar: LidarConfig,
    show_progress: bool = False,
) -> ViewpointLibrary:
    """The library for these settings: from memory, from the disk cache, or built (and cached)."""
    key = library_key(layout, n_viewpoints, standoffs, lidar)
    if key in _memory:
        _memory.move_to_end(key)
        return _memory[key]
    safe_name = re.sub(r"[^A-Za-z0-9_.-]", "_", layout.name)[:60]
    path = cache_dir() / f"{safe_name}-{key[:20]}.npz"
    library = None
    if path.exists():
        try:
            library = ViewpointLibrary.load(path)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            library = None  # a damaged cache file: rebuild it
        if library is not None and library.key != key:
            library = None
    if library is None:
        library = build_library(layout, n_viewpoints, standoffs, lidar, show_progress=show_progress)
        path.parent.mkdir(parents=True, exist_ok=True)
        library.save(path)
    library.paths_file = path.with_name(path.stem + ".paths.npz")
    library.load_paths()
    _memory[key] = library
    while len(_memory) > _MEMORY_CACHE:
        _memory.popitem(last=False)
    return library


def build_library(
    layout: Layout,
    n_viewpoints: int,
    standoffs: Sequence[float],
    lidar: LidarConfig,
    show_progress: bool = False,
) -> ViewpointLibrary:
    """Compute the library from scratch (see the module docstring); deterministic."""
    station = build_station(layout)
    found = _generate(station, n_viewpoints, tuple(standoffs), show_progress)
    scanner = Lidar(lidar)
    coverage = Coverage(station.surface)
    k, n_rays, n_samples = len(found), lidar.n_rays, len(station.surface)
    visibility = np.zeros((k, n_samples), dtype=bool)
    hit_geom = np.empty((k, n_rays), dtype=np.int32)
    hit_dist = np.empty((k, n_rays), dtype=np.float64)
    hit_normal = np.empty((k, n_rays, 3), dtype=np.float32)
    hit_samples = np.full((k, n_rays, NEIGHBOURS), -1, dtype=np.int32)
    home = station.kinematics.home
    for i, view in enumerate(found):
        station.set_arm(view.qpos)
        origin, rotation = station.sensor_pose()
        hits = scanner.cast(station, origin, rotation)
        hit_geom[i], hit_dist[i], hit_normal[i] = hits.geom_id, hits.dist, hits.normal
        hits = RayHits(hits.index, hits.geom_id, hits.dist, hit_normal[i].astype(np.float64))
        scan = scanner.finish(station, hits, origin, rotation)  # ideal: points are true hits
        near = coverage.samples_near(scan.points_world.astype(np.float64), scan.component_id)
        hit_samples[i, scan.ray_index] = near
        visibility[i, near[near >= 0]] = True
    station.set_arm(home)
    key = library_key(layout, n_viewpoints, standoffs, lidar)
    return ViewpointLibrary(
        key, tuple(found), visibility, hit_geom, hit_dist, hit_normal, hit_samples
    )


def _generate(
    station: Station, n_viewpoints: int, standoffs: tuple[float, ...], show_progress: bool
) -> list[Viewpoint]:
    surface = station.surface
    n_components = len(station.components)
    counts = np.bincount(surface.component_id, minlength=n_components)
    quota = _apportion(n_viewpoints, np.sqrt(counts))
    sources = [
        _component_views(station, c, standoffs, max(1, quota[c]) * _TARGETS_PER_VIEW)
        for c in range(n_components)
    ]
    per_component: list[list[Viewpoint]] = [[] for _ in range(n_components)]
    bar = progress(range(n_viewpoints), "viewpoints", show_progress)
    ticks = iter(bar)
    for c in range(n_components):
        for view in sources[c]:
            per_component[c].append(view)
            next(ticks, None)
            if len(per_component[c]) >= quota[c]:
                break
    live = [c for c in range(n_components) if counts[c] > 0]
    total = sum(len(v) for v in per_component)
    while total < n_viewpoints and live:  # components with views left fill the shortfall
        for c in list(live):
            view = next(sources[c], None)
            if view is None:
                live.remove(c)
                continue
            per_component[c].append(view)
            next(ticks, None)
            total += 1
            if total >= n_viewpoints:
                break
    for _ in ticks:  # close the progress bar
        pass
    views = [v for group in per_component for v in group]
    if not views:
        raise ValueError(
            f"station {station.layout.name!r}: no reachable viewpoint at standoffs {standoffs}"
        )
    n = len(views)
    return [
        replace(views[k % n], index=k, duplicate_of=-1 if k < n else k % n)
        for k in range(n_viewpoints)
    ]


def _apportion(total: int, weights: np.ndarray) -> np.ndarray:
    """Integers summing to ``total`` in proportion to ``weights`` (largest remainder), each
    positive weight getting at least one while ``total`` allows."""
    weights = np.asarray(weights, dtype=float)
    positive = np.flatnonzero(weights > 0)
    out = np.zeros(len(weights), dtype=int)
    if total <= len(positive):
        out[positive[np.argsort(-weights[positive], kind="stable")[:total]]] = 1
        return out
    out[positive] = 1
    share = (total - len(positive)) * weights / weights.sum()
    out += np.floor(share).astype(int)
    rest = total - out.sum()
    out[np.argsort(-(share - np.floor(share)), kind="stable")[:rest]] += 1
    return out


def _spread(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of up to ``count`` points in farthest-point order (starting at the first)."""
    count = min(count, len(points))
    chosen = np.empty(count, dtype=int)
    dist = np.full(len(points), np.inf)
    current = 0
    for i in range(count):
        chosen[i] = current
        dist = np.minimum(dist, np.linalg.norm(points - points[current], axis=1))
        current = int(np.argmax(dist))
    return chosen


def _component_views(
    station: Station, c: int, standoffs: tuple[float, ...], max_targets: int
) -> Iterator[Viewpoint]:
    """Viewpoints of component ``c``, one per target that has one, in target order."""
    surface = station.surface
    mine = np.flatnonzero(surface.component_id == c)
    if len(mine) == 0:
        return
    targets = mine[_spread(surface.points_world[mine].astype(float), max_targets)]
    for j, sample in enumerate(targets):
        target = surface.points_world[sample].astype(float)
        normal = surface.normals_world[sample].astype(float)
        shift = j % len(standoffs)
        order = standoffs[shift:] + standoffs[:shift]
        view = _first_view(station, c, target, normal, order)
        if view is not None:
            yield view


def _first_view(
    station: Station, c: int, target: np.ndarray, normal: np.ndarray, standoffs: Sequence[float]
) -> Viewpoint | None:
    home = station.kinematics.home
    for standoff in standoffs:
        for position in candidate_positions(target, normal, (standoff,), TILTS):
            if _clearance(station, position) < SENSOR_CLEARANCE:
                continue
            q = station.solve_ik(position, target)
            if q is None or not _in_sight(station, position, target, c):
                continue
            if not segment_is_free(station, home, q):
                continue
            axis = (position - target) / np.linalg.norm(position - target)
            tilt = float(math.acos(float(np.clip(axis @ normal, -1.0, 1.0))))
            name = station.components[c].name
            return Viewpoint(-1, q, position, target, name, c, float(standoff), tilt)
    return None


def _clearance(station: Station, position: np.ndarray) -> float:
    return min(float(comp.signed_distance(position[None])[0]) for comp in station.components)


def _in_sight(station: Station, position: np.ndarray, target: np.ndarray, c: int) -> bool:
    direction = target - position
    distance = float(np.linalg.norm(direction))
    group = np.zeros(6, dtype=np.uint8)
    group[STATION_GROUP] = 1
    geom = np.array([-1], dtype=np.int32)
    hit = mujoco.mj_ray(
        station.model, station.data, position, direction / distance, group, 1, -1, geom
    )
    if geom[0] < 0 or station.geom_component[geom[0]] != c:
        return False
    return abs(hit - distance) < LINE_OF_SIGHT_TOLERANCE

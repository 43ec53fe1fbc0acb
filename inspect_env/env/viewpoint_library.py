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
import tempfile
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO

import mujoco
import numpy as np
from tqdm import tqdm

from inspect_env.env.coverage import COVERAGE_RADIUS, NEIGHBOURS, Coverage
from inspect_env.env.motion import segment_is_free
from inspect_env.kinematics import IKConfig
from inspect_env.layout import Layout
from inspect_env.lidar import Lidar, LidarConfig, RayHits
from inspect_env.station import STATION_GROUP, SURFACE_DENSITY, Station, build_station
from inspect_env.viewpoints import TILTS, view_axes

LIBRARY_VERSION = 2
"""Bumped whenever the construction changes, so stale cache files are never read."""

SENSOR_CLEARANCE = 0.4
"""Smallest distance from a viewpoint's sensor position to any component, metres."""

LINE_OF_SIGHT_TOLERANCE = 0.05
"""The boresight ray must hit the target's component this close to the target, metres."""

SLOW_BUILD_SECONDS = 2.0
"""A build shows its progress bar once it has run this long (at once with ``show_progress``)."""

_TARGETS_PER_VIEW = 12  # targets a component may try per viewpoint it still owes
_MEMORY_CACHE = 8  # libraries kept in memory per process
_UNREADABLE = (OSError, ValueError, KeyError, IndexError, TypeError, EOFError, zipfile.BadZipFile)
"""What reading a damaged cache file raises (zip CRC and format errors, wrong arrays)."""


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
        except _UNREADABLE:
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
        free = np.array(list(self._paths.values()), dtype=bool)
        _write_atomically(self.paths_file, lambda f: np.savez(f, pairs=pairs, free=free))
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
        arrays = dict(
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
        _write_atomically(path, lambda f: np.savez_compressed(f, **arrays))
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
            k, n_rays = data["hit_geom"].shape
            shapes = {
                "qpos": (k, 7),
                "position": (k, 3),
                "look_at": (k, 3),
                "hit_dist": (k, n_rays),
                "hit_normal": (k, n_rays, 3),
                "hit_samples": (k, n_rays, NEIGHBOURS),
            }
            bad = [name for name, shape in shapes.items() if data[name].shape != shape]
            if bad or len(viewpoints) != k or visibility.shape != (k, n_samples):
                raise ValueError(f"viewpoint library {path}: inconsistent arrays {bad}")
            return cls(
                meta["key"],
                viewpoints,
                visibility,
                data["hit_geom"],
                data["hit_dist"],
                data["hit_normal"],
                data["hit_samples"],
            )


def _write_atomically(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Write ``path`` through a unique temporary file in its folder, then rename it into
    place: concurrent writers (processes or threads) never see or leave a partial file."""
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        except _UNREADABLE:
            library = None  # a damaged cache file: rebuild it (and replace it)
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
    _check_home(station)
    surface = station.surface
    n_components = len(station.components)
    counts = np.bincount(surface.component_id, minlength=n_components)
    quota = _apportion(n_viewpoints, np.sqrt(counts))
    tally = _Tally()
    sources = [
        _component_views(station, c, standoffs, max(1, quota[c]) * _TARGETS_PER_VIEW, tally)
        for c in range(n_components)
    ]
    per_component: list[list[Viewpoint]] = [[] for _ in range(n_components)]
    with tqdm(
        total=n_viewpoints,
        desc="viewpoints",
        unit="view",
        delay=0 if show_progress else SLOW_BUILD_SECONDS,
        dynamic_ncols=True,
    ) as bar:
        for c in range(n_components):
            for view in sources[c]:
                per_component[c].append(view)
                bar.update(1)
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
                bar.update(1)
                total += 1
                if total >= n_viewpoints:
                    break
    views = [v for group in per_component for v in group]
    if not views:
        raise ValueError(
            f"station {station.layout.name!r}, arm base {station.base!r}: no reachable viewpoint "
            f"of any component at standoffs {standoffs} m: {tally.describe()}"
        )
    n = len(views)
    return [
        replace(views[k % n], index=k, duplicate_of=-1 if k < n else k % n)
        for k in range(n_viewpoints)
    ]


def _check_home(station: Station) -> None:
    """Every viewpoint is reached from the home pose, so that pose must be free."""
    pairs = station.kinematics.collision_pairs(station.kinematics.home)
    if not pairs:
        return
    geoms = {name for pair in pairs for name in pair[:2]}  # a component's geoms: its name_*
    hit = [
        c.name for c in station.components if any(g.split("_collider")[0] == c.name for g in geoms)
    ]
    what = f"component(s) {', '.join(map(repr, hit))}" if hit else "the arm itself"
    raise ValueError(
        f"station {station.layout.name!r}: the arm on base {station.base!r} collides with "
        f"{what} at its home pose, so no viewpoint can be reached; the base is inside or "
        "facing into a component: move it (field 'arm_bases')"
    )


@dataclass
class _Tally:
    """Candidate sensor poses that passed each check (for the unreachable-station message)."""

    candidates: int = 0
    clear: int = 0
    reached: int = 0
    in_sight: int = 0

    def describe(self) -> str:
        return (
            f"of {self.candidates} candidate sensor poses tried, {self.clear} clear the "
            f"station by {SENSOR_CLEARANCE} m, {self.reached} are reached by inverse kinematics "
            f"without collision, {self.in_sight} see their target and none has a collision-free "
            "move from the home pose"
        )


def _component_views(
    station: Station, c: int, standoffs: tuple[float, ...], max_targets: int, tally: _Tally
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
        view = _first_view(station, c, target, normal, standoffs[shift:] + standoffs[:shift], tally)
        if view is not None:
            yield view


def _first_view(
    station: Station,
    c: int,
    target: np.ndarray,
    normal: np.ndarray,
    standoffs: Sequence[float],
    tally: _Tally,
) -> Viewpoint | None:
    """The first candidate (stand-off by stand-off, :func:`view_axes` order) that clears the
    station, is reached by IK without collision, sees the target and moves freely from home."""
    axes = view_axes(normal, TILTS)
    positions = target + np.multiply.outer(np.asarray(standoffs, dtype=float), axes)
    flat = positions.reshape(-1, 3)
    clear = _clearance(station, flat) >= SENSOR_CLEARANCE
    tally.candidates += len(flat)
    tally.clear += int(clear.sum())
    home = station.kinematics.home
    for i in np.flatnonzero(clear):
        position = flat[i]
        q = station.solve_ik(position, target)
        if q is None:
            continue
        tally.reached += 1
        if not _in_sight(station, position, target, c):
            continue
        tally.in_sight += 1
        if not segment_is_free(station, home, q):
            continue
        axis = axes[i % len(axes)]
        tilt = float(math.acos(float(np.clip(axis @ normal, -1.0, 1.0))))
        standoff = float(standoffs[i // len(axes)])
        name = station.components[c].name
        return Viewpoint(-1, q, position, target, name, c, standoff, tilt)
    return None


def _clearance(station: Station, positions: np.ndarray) -> np.ndarray:
    """(N,) distance from each position (N, 3) to the nearest component, metres."""
    return np.min([comp.signed_distance(positions) for comp in station.components], axis=0)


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

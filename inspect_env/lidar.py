"""A range-limited raster LiDAR on the arm's end effector, cast with ``mj_multiRay``.

Rays are cast by :func:`inspect_env.raycast.cast_rays`: against the components' exact shapes,
and against the damaged meshes only near damage (``LidarConfig.surfaces``), on up to
:data:`RAY_THREADS` threads; every ray's hit is the same whatever the thread count.

Sensor frame (the arm's ``lidar`` site): +z is the boresight, +x the horizontal scan axis,
+y the vertical one. Ray (row ``i``, col ``j``) has azimuth ``az_j`` about -y and elevation
``el_i`` towards +y, spread evenly over the fields of view:
``d = (cos el sin az, sin el, cos el cos az)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from detector.raster_features import Raster
from detector.validation import check_finite_fields
from inspect_env.raycast import RAY_THREADS, SURFACES, cast_rays, site_near
from inspect_env.station import Station

__all__ = ["DAMAGE_MIN_DEPTH", "RAY_THREADS", "Lidar", "LidarConfig", "RayHits", "Scan"]

DAMAGE_MIN_DEPTH = 0.001
"""A return counts as damage where the surface lies at least this far below nominal, metres.

Above the facets' largest deviation from curved surfaces (0.5 mm, ``shapes.SAGITTA``)."""


@dataclass(frozen=True)
class LidarConfig:
    """LiDAR settings, validated on construction (angles in radians, distances in metres);
    the ray grid's defaults are the raster scorer's (:class:`detector.raster_features.Raster`)."""

    rows: int = Raster.rows
    cols: int = Raster.cols
    h_fov: float = Raster.h_fov
    v_fov: float = Raster.v_fov
    min_range: float = 0.3
    max_range: float = 8.0
    range_noise: float = 0.0015
    """Standard deviation of the Gaussian range noise, metres."""
    dropout: float = 0.01
    """Probability that a return is lost at random."""
    max_incidence: float = math.radians(80.0)
    """Returns whose angle between ray and surface normal exceeds this are lost (grazing)."""
    pose_error_position: float = 0.0
    """Standard deviation of the sensor's true position about the pose the arm reports, per
    axis, metres (the arm's kinematic uncertainty; 0 = the reported pose is exact)."""
    pose_error_angle: float = 0.0
    """Standard deviation of the sensor's true orientation about the reported one, per axis
    of a small rotation vector, radians."""
    surfaces: str = "nominal"
    """What the rays hit: ``"nominal"``, the components' nominal shapes (MuJoCo's exact box
    and cylinder; cones and pyramids as meshes) with the damaged meshes near damage sites, or
    ``"mesh"``, every component's triangle mesh (the reference; up to 0.5 mm inside a
    cylinder). See :mod:`inspect_env.raycast`."""

    def __post_init__(self) -> None:
        if self.surfaces not in SURFACES:
            raise ValueError(
                f"LidarConfig.surfaces must be one of {SURFACES}, got {self.surfaces!r}"
            )
        check_finite_fields(self)
        for name in ("rows", "cols"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LidarConfig.{name} must be a positive integer, got {value!r}")
        for name in ("h_fov", "v_fov"):
            value = getattr(self, name)
            if not 0 < value < math.pi:
                raise ValueError(f"LidarConfig.{name} must be in (0, pi) radians, got {value!r}")
        if not 0 <= self.min_range < self.max_range or not math.isfinite(self.max_range):
            raise ValueError(
                f"LidarConfig.min_range/max_range need 0 <= min_range < max_range < inf, got "
                f"{self.min_range!r}, {self.max_range!r}"
            )
        if not self.range_noise >= 0:
            raise ValueError(f"LidarConfig.range_noise must be >= 0, got {self.range_noise!r}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"LidarConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if not 0 < self.max_incidence <= math.pi / 2:
            raise ValueError(
                f"LidarConfig.max_incidence must be in (0, pi/2] radians, "
                f"got {self.max_incidence!r}"
            )
        for name in ("pose_error_position", "pose_error_angle"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"LidarConfig.{name} must be a finite number >= 0, got {value!r}")

    @property
    def has_pose_error(self) -> bool:
        return self.pose_error_position > 0 or self.pose_error_angle > 0

    @property
    def n_rays(self) -> int:
        return self.rows * self.cols

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame, (rows * cols, 3), row-major (the
        convention of :class:`detector.raster_features.Raster`, which the raster scorer reads)."""
        raster = Raster(self.rows, self.cols, self.h_fov, self.v_fov)
        rows, cols = np.arange(self.rows)[:, None], np.arange(self.cols)[None, :]
        return raster.directions(rows, cols).reshape(-1, 3)


@dataclass(frozen=True)
class Scan:
    """One LiDAR scan: the returns that survived, with per-point ground truth.

    ``component_id`` and ``site_id`` are ground truth, for rewards and evaluation only.
    ``sensor_position`` / ``sensor_rotation`` are the pose the arm *reports*; with a sensor
    pose error (``LidarConfig.pose_error_*``) the rays were cast from the true pose
    (``true_sensor_position`` / ``true_sensor_rotation``), so ``points_world`` (where the
    returns really are) differs from the reported pose applied to ``points_sensor``.
    """

    points_world: np.ndarray  # (N, 3) float32
    points_sensor: np.ndarray  # (N, 3) float32
    ranges: np.ndarray  # (N,) float32, measured (noisy) range along the ray
    normals_world: np.ndarray  # (N, 3) float32, surface normal at the true hit
    component_id: np.ndarray  # (N,) int32, index into the layout's components
    site_id: np.ndarray  # (N,) int32, damage site index, -1 off damage (see DAMAGE_MIN_DEPTH)
    ray_index: np.ndarray  # (N,) int32, row * cols + col of each return
    sensor_position: np.ndarray = field(repr=False)  # (3,) world
    sensor_rotation: np.ndarray = field(repr=False)  # (3, 3) sensor -> world
    config: LidarConfig = field(repr=False)
    true_sensor_position: np.ndarray | None = field(default=None, repr=False)
    true_sensor_rotation: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.true_sensor_position is None:
            object.__setattr__(self, "true_sensor_position", self.sensor_position)
        if self.true_sensor_rotation is None:
            object.__setattr__(self, "true_sensor_rotation", self.sensor_rotation)

    def __len__(self) -> int:
        return len(self.ranges)

    def points_reported(self) -> np.ndarray:
        """(N, 3) float64: the returns placed in the world with the *reported* sensor pose
        (where the arm believes they are; ``points_world`` where they really are)."""
        points = self.points_sensor.astype(np.float64) @ self.sensor_rotation.T
        return points + self.sensor_position


@dataclass(frozen=True)
class RayHits:
    """Raw ``mj_multiRay`` results for some of a LiDAR's rays (before losses and noise)."""

    index: np.ndarray  # (M,) int32, which rays (row * cols + col)
    geom_id: np.ndarray  # (M,) int32, geom hit, -1 for none
    dist: np.ndarray  # (M,) float64, distance along the ray, metres
    normal: np.ndarray  # (M, 3) float64, surface normal at the hit, world frame
    recast: np.ndarray | None = None
    """(M,) bool, the rays cast again on the meshes near damage (``raycast.Hits.recast``):
    only they can be on a site. None: unknown (every return is tested)."""


class Lidar:
    """Raycasts scans of a :class:`~inspect_env.station.Station` from the arm's LiDAR site."""

    def __init__(self, config: LidarConfig | None = None, threads: int = RAY_THREADS) -> None:
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"Lidar threads must be a positive integer, got {threads!r}")
        self.config = config or LidarConfig()
        self.threads = threads
        self.directions_sensor = self.config.ray_directions()
        self._all = np.arange(self.config.n_rays, dtype=np.int32)
        self._cos_incidence = math.cos(self.config.max_incidence)
        self._last_directions: tuple[np.ndarray, np.ndarray] | None = None

    def scan(self, station: Station, rng: np.random.Generator | None = None) -> Scan:
        """Scan from the arm's current pose.

        Parameters
        ----------
        station : the world, with the arm where it should scan from.
        rng : source of range noise, dropout and sensor pose error. ``None`` gives an ideal
            scan (no noise, no random dropout, no pose error; range limits and grazing losses
            still apply).
        """
        origin, rotation = station.sensor_pose()
        true_origin, true_rotation = self.true_pose(origin, rotation, rng)
        hits = self.cast(station, true_origin, true_rotation)
        return self.finish(station, hits, true_origin, true_rotation, rng, origin, rotation)

    def true_pose(
        self, origin: np.ndarray, rotation: np.ndarray, rng: np.random.Generator | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The sensor's true pose about a reported one (the same without pose error or rng)."""
        cfg = self.config
        if rng is None or not cfg.has_pose_error:
            return origin, rotation
        offset = rng.normal(0.0, cfg.pose_error_position, 3)
        turn = Rotation.from_rotvec(rng.normal(0.0, cfg.pose_error_angle, 3)).as_matrix()
        return origin + offset, turn @ rotation

    def cast(
        self,
        station: Station,
        origin: np.ndarray,
        rotation: np.ndarray,
        index: np.ndarray | None = None,
    ) -> RayHits:
        """Cast all rays, or the rays ``index``, from a pose (on up to :attr:`threads` threads
        for large casts; see :func:`inspect_env.raycast.cast_rays`).

        ``rotation`` is sensor -> world. ``geom_id`` is the hit component's mesh geom.
        """
        if index is None:
            index, directions = self._all, self._world_directions(rotation)
        else:
            index = np.asarray(index, dtype=np.int32)
            directions = np.take(self.directions_sensor, index, 0) @ rotation.T
        cfg = self.config
        hits = cast_rays(station, origin, directions, cfg.max_range, cfg.surfaces, self.threads)
        return RayHits(index, hits.geom_id, hits.dist, hits.normal, hits.recast)

    def _world_directions(self, rotation: np.ndarray) -> np.ndarray:
        """All rays' directions in the world frame (the last rotation's kept: a scan's cast
        and finish share it)."""
        last = self._last_directions
        if last is None or not np.array_equal(last[0], rotation):
            directions = self.directions_sensor @ rotation.T
            directions.flags.writeable = False  # shared between calls
            last = self._last_directions = (rotation.copy(), directions)
        return last[1]

    def finish(
        self,
        station: Station,
        hits: RayHits,
        origin: np.ndarray,
        rotation: np.ndarray,
        rng: np.random.Generator | None = None,
        reported_position: np.ndarray | None = None,
        reported_rotation: np.ndarray | None = None,
    ) -> Scan:
        """Turn the hits of *all* rays cast from the true pose (``origin``, ``rotation``) into
        a :class:`Scan`: range limits, grazing and random losses, range noise, ground truth.

        ``reported_*`` is the pose the arm reports (default: the true one).
        """
        cfg = self.config
        if len(hits.index) != cfg.n_rays:
            raise ValueError(f"hits must hold all {cfg.n_rays} rays, got {len(hits.index)}")
        geomid, dist, normal = hits.geom_id, hits.dist, hits.normal
        vec = self._world_directions(rotation)
        cos_incidence = -np.einsum("ij,ij->i", normal, vec)
        keep = (geomid >= 0) & (dist >= cfg.min_range) & (dist <= cfg.max_range)
        keep &= cos_incidence >= self._cos_incidence
        if rng is not None and cfg.dropout > 0:
            keep &= rng.random(cfg.n_rays) >= cfg.dropout
        index = np.flatnonzero(keep).astype(np.int32)
        # np.take: a few times faster than fancy indexing of (n, 3) rows
        directions = np.take(self.directions_sensor, index, axis=0)
        vec = np.take(vec, index, axis=0)
        normals_world = np.take(normal, index, axis=0)
        true_range = np.take(dist, index)
        ranges = true_range
        if rng is not None and cfg.range_noise > 0:
            ranges = true_range + rng.normal(0.0, cfg.range_noise, len(index))
        component_id = np.take(station.geom_component, np.take(geomid, index))
        maybe = (
            component_id if hits.recast is None else np.where(hits.recast[index], component_id, -1)
        )
        site_id = _label_sites(station, origin, vec, true_range, normals_world, maybe)
        return Scan(
            points_world=(origin + vec * ranges[:, None]).astype(np.float32),
            points_sensor=(directions * ranges[:, None]).astype(np.float32),
            ranges=ranges.astype(np.float32),
            normals_world=normals_world.astype(np.float32),
            component_id=component_id,
            site_id=site_id,
            ray_index=index,
            sensor_position=origin if reported_position is None else reported_position,
            sensor_rotation=rotation if reported_rotation is None else reported_rotation,
            config=cfg,
            true_sensor_position=origin,
            true_sensor_rotation=rotation,
        )


def _label_sites(
    station: Station,
    origin: np.ndarray,
    vec: np.ndarray,
    true_range: np.ndarray,
    normals_world: np.ndarray,
    component_id: np.ndarray,
) -> np.ndarray:
    """Damage-site id of each return's true hit point ``origin + vec * true_range``, -1 off
    damage.

    A return is on site ``s`` when its true hit point lies in the site's region (the crater's
    own rule: within the radius, on the site's side) *and* at least :data:`DAMAGE_MIN_DEPTH`
    below the nominal surface: the flat ground between a site's pits is not damage. Returns
    whose ``component_id`` is -1 are not tested.
    """
    site_id = np.full(len(component_id), -1, dtype=np.int32)
    near_site = site_near(station, component_id, origin, vec, true_range)
    for k in np.unique(near_site[near_site >= 0]):
        site = station.sites[k]
        near = np.flatnonzero(near_site == k)
        hits_world = origin + vec[near] * true_range[near, None]
        component = station.components[site.component_id]
        inside = site.crater.region_mask(
            component.to_local(hits_world), normals_world[near] @ component.rotation
        )
        near, hits_world = near[inside], hits_world[inside]
        depth = -component.signed_distance(hits_world)
        site_id[near[depth >= DAMAGE_MIN_DEPTH]] = site.site_id
    return site_id

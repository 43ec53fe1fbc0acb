"""LiDAR captures for the detector: per-component segments of scans of random stations.

Station ``j`` of a capture is drawn from ``np.random.default_rng([seed, j])``: a procedural
layout, a damage tier (cycling through ``tiers``; a ``clean_fraction`` of stations have no
damage), damage sites, and ``scans_per_station`` views, each aimed at a damage site (with
probability ``damage_view_fraction``) or at a random surface point, reached by IK at a random
stand-off. Every scan is split by component; a segment with at least ``min_points`` returns
becomes one record, its points in the sensor frame (``sensor_pose`` maps them to the world),
its per-point damage mask from the scan's ground truth. A segment is *damaged* with at least
``min_damage_points`` returns on damage; segments with fewer but some damage returns are
ambiguous and skipped, so that labels mean what they say.

Every finished station's records are on disk (the current chunk is rewritten as it fills), so
interrupting a capture loses at most the station in progress; running it again resumes: a small
``capture_progress.json`` beside the data records how many segments each finished station gave,
so the resumed run regenerates only the station it stopped in and skips what is on disk.
Stations can run as Ray tasks (``parallel``); the driver writes them in order, so a parallel
capture is byte-identical to a serial one.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import closing
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from detector.constants import DAMAGE_TIERS, MIN_POINTS
from detector.dataset import LABELS, TIERS, CloudRecord, Dataset, DatasetWriter
from detector.parallel import RayConfig, ordered_map, preflight
from detector.validation import check_finite_fields, check_int
from inspect_env.damage import DamageConfig
from inspect_env.env.task import MIN_SITE_RETURNS
from inspect_env.lidar import Lidar, LidarConfig, Scan
from inspect_env.procedural import random_layout
from inspect_env.progress import progress
from inspect_env.station import Station, build_station
from inspect_env.viewpoints import STANDOFFS, TILTS, find_view

PROGRESS_FILE = "capture_progress.json"


@dataclass(frozen=True)
class CaptureConfig:
    """What a LiDAR capture contains (validated; see the module docstring)."""

    stations: int = 20
    scans_per_station: int = 12
    tiers: tuple[str, ...] = DAMAGE_TIERS
    n_sites: tuple[int, int] = (1, 4)
    clean_fraction: float = 0.25
    damage_view_fraction: float = 0.6
    min_points: int = 128
    min_damage_points: int = MIN_SITE_RETURNS
    seed: int = 0
    lidar: LidarConfig = field(default_factory=LidarConfig)

    def __post_init__(self) -> None:
        check_finite_fields(self)
        check_int("CaptureConfig", "stations", self.stations, 1)
        check_int("CaptureConfig", "scans_per_station", self.scans_per_station, 1)
        unknown = [t for t in self.tiers if t not in DAMAGE_TIERS]
        if not self.tiers or unknown:
            raise ValueError(
                f"CaptureConfig.tiers: {list(self.tiers)!r}; allowed: {sorted(DAMAGE_TIERS)}"
            )
        if not 1 <= self.n_sites[0] <= self.n_sites[1]:
            raise ValueError(f"CaptureConfig.n_sites must be 1 <= lo <= hi, got {self.n_sites}")
        for name in ("clean_fraction", "damage_view_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(
                    f"CaptureConfig.{name} must be in [0, 1], got {getattr(self, name)!r}"
                )
        check_int("CaptureConfig", "min_points", self.min_points, MIN_POINTS)
        check_int("CaptureConfig", "min_damage_points", self.min_damage_points, 1)

    def to_json(self) -> dict:
        data = asdict(self)
        data["tiers"] = list(self.tiers)
        data["n_sites"] = list(self.n_sites)
        return data


def _station(config: CaptureConfig, j: int, rng: np.random.Generator) -> tuple[Station, int]:
    layout = random_layout(rng, name=f"capture-{config.seed}-{j}")
    clean = rng.random() < config.clean_fraction
    tier = config.tiers[j % len(config.tiers)]
    n_sites = 0 if clean else int(rng.integers(config.n_sites[0], config.n_sites[1] + 1))
    station = build_station(
        layout, DamageConfig(n_sites=n_sites, tier=tier), seed=int(rng.integers(2**31))
    )
    return station, 0 if clean else TIERS.index(tier)


def _targets(station: Station, config: CaptureConfig, rng: np.random.Generator):
    surface = station.surface
    for _ in range(config.scans_per_station):
        if station.sites and rng.random() < config.damage_view_fraction:
            site = station.sites[int(rng.integers(len(station.sites)))]
            offset = rng.normal(size=3) * site.radius * 0.3
            yield site.center_world + offset, site.normal_world
        else:
            k = int(rng.integers(len(surface)))
            yield surface.points_world[k].astype(float), surface.normals_world[k].astype(float)


def station_scans(config: CaptureConfig, j: int) -> Iterator[tuple[Station, Scan, int]]:
    """Station ``j`` of a capture scanned from each of its views: (station, scan, tier code).

    The station's arm is at the scan's pose while the tuple is current (deterministic).
    """
    rng = np.random.default_rng([config.seed, j])
    station, tier = _station(config, j, rng)
    lidar = Lidar(config.lidar)
    for target, normal in _targets(station, config, rng):
        standoffs = tuple(rng.permutation(STANDOFFS))
        q = find_view(station, target, normal, standoffs=standoffs, tilts=TILTS[:2])
        if q is None:
            continue
        station.set_arm(q)
        yield station, lidar.scan(station, rng), tier


def segments(config: CaptureConfig, scan: Scan) -> Iterator[tuple[int, np.ndarray]]:
    """(component id, point mask) of each usable per-component segment of ``scan``.

    Segments with fewer than ``min_points`` returns, or with some but fewer than
    ``min_damage_points`` returns on damage (ambiguous), are skipped.
    """
    for cid in np.unique(scan.component_id):
        mine = scan.component_id == cid
        n_damage = int((scan.site_id[mine] >= 0).sum())
        if mine.sum() >= config.min_points and not 0 < n_damage < config.min_damage_points:
            yield int(cid), mine


def capture_station(config: CaptureConfig, j: int) -> Iterator[CloudRecord]:
    """The records of station ``j`` of a capture, in order (deterministic)."""
    for station, scan, tier in station_scans(config, j):
        position, rotation = station.sensor_pose()
        pose = np.eye(4, dtype=np.float32)
        pose[:3, :3], pose[:3, 3] = rotation, position
        for cid, mine in segments(config, scan):
            mask = scan.site_id[mine] >= 0
            yield CloudRecord(
                points=scan.points_sensor[mine],
                damage_mask=mask,
                label=LABELS.index(station.components[cid].shape),
                damaged=bool(mask.sum() >= config.min_damage_points),
                sensor_pose=pose,
                source=0,
                tier=tier,
            )


def _station_task(config: CaptureConfig, _state: None, j: int) -> list[CloudRecord]:
    """Every record of station ``j``: one unit of capture work (a Ray task when parallel)."""
    return list(capture_station(config, j))


def capture(
    root: str | Path,
    config: CaptureConfig,
    show_progress: bool = True,
    chunk_size: int = 256,
    parallel: RayConfig | None = None,
) -> Dataset:
    """Write (or resume) a LiDAR capture dataset under ``root``; returns it opened.

    Each station's records reach disk as soon as it is done (an interrupt loses at most the
    station in progress). With ``parallel`` enabled the stations are Ray tasks and this
    process writes their records in station order: the files are the same bytes as a
    serial capture's (``meta.json`` differs only in its ``created`` time).
    """
    root = Path(root)
    parallel = parallel or RayConfig()
    preflight(parallel)  # a bad --address fails before the dataset folder is made
    with DatasetWriter(
        root,
        chunk_size=chunk_size,
        generator={"name": "lidar_capture", **config.to_json()},
        seed=config.seed,
        sources=["lidar"],
        description="LiDAR segments of random stations (inspect_env.captures)",
    ) as writer:
        counts = read_progress(root)
        start, skip = resume_point(counts, writer.n_done)
        stations = range(start, config.stations)
        tasks = ordered_map(partial(_station_task, config), stations, parallel)
        with closing(tasks):  # an interrupt here stops the workers too
            for j in progress(stations, "stations", show_progress, config.stations):
                records = next(tasks)
                for record in records[skip:]:
                    writer.append(record)
                writer.flush()
                skip = 0
                counts = counts[:j] + [len(records)]
                write_progress(root, counts)
    return Dataset(root)


def resume_point(counts: list[int], n_done: int) -> tuple[int, int]:
    """(station to restart at, records of it already on disk) for ``n_done`` records."""
    total = 0
    for j, count in enumerate(counts):
        if total + count > n_done:
            return j, n_done - total
        total += count
    return len(counts), n_done - total


def read_progress(root: Path) -> list[int]:
    """Segments each finished station of the capture at ``root`` gave (empty: none yet)."""
    path = root / PROGRESS_FILE
    return json.loads(path.read_text())["segments_per_station"] if path.exists() else []


def write_progress(root: Path, counts: list[int]) -> None:
    """Record the segments per finished station, atomically (temporary file + rename)."""
    tmp = root / (PROGRESS_FILE + ".tmp")
    tmp.write_text(json.dumps({"segments_per_station": counts}) + "\n")
    tmp.replace(root / PROGRESS_FILE)

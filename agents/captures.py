"""Survey captures: detector training segments drawn from the views surveys actually take.

``inspect_env.captures`` aims most of its scans at damage sites; a survey instead walks the
env's viewpoint library with a planner, and most of its segments graze a site with a few
returns. This module records exactly those segments: each station of a capture is a fresh
procedural layout (seed ``first_layout_seed + j``, always below the held-out seeds of
:mod:`agents.pool`), surveyed in ``episodes_per_station`` episodes of ``InspectStation-v1``
(a new damage draw each) by the scripted planners in ``planners`` (in rotation), with a
sensor pose error in a ``pose_error_fraction`` share of the episodes. Every scan is split by
component; a segment with at least the env's ``min_segment_points`` returns becomes one
record, points in the sensor frame, the *reported* sensor pose, the per-point damage mask.

It lives in ``agents`` because the views come from the planners (``inspect_env`` must not
import them) and it uses only the env's public API. The env runs with a blind detector (no
point is ever evidence), so no episode ends early: every episode takes its full budget.

Labelling rule (stored in the dataset's ``generator.labelling``): a point is damage when its
return lies on a site (``Scan.site_id >= 0``); a segment is damaged when any of its points
is. No segment is skipped as ambiguous, so grazing views stay in the data.

Resumable and atomic like ``inspect_env.captures``: records go through
:class:`detector.dataset.DatasetWriter`, flushed after every station, and
``capture_progress.json`` records how many segments each finished station gave.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from agents.policies import SCRIPTED, make_policy
from agents.pool import HELD_OUT_SEED, pool_layouts
from detector.cli import CommandParser
from detector.constants import DAMAGE_TIERS
from detector.dataset import LABELS, TIERS, CloudRecord, Dataset, DatasetWriter
from inspect_env.captures import read_progress, resume_point, write_progress
from inspect_env.env.config import InspectStationConfig
from inspect_env.lidar import LidarConfig, Scan
from inspect_env.progress import progress

LABELLING = {
    "point": "return on a damage site (Scan.site_id >= 0)",
    "segment_damaged": "any point on damage",
    "ambiguous_segments": "kept",
}


@dataclass(frozen=True)
class SurveyCaptureConfig:
    """What a survey capture contains (validated; see the module docstring)."""

    stations: int = 60
    episodes_per_station: int = 4
    """Episodes per layout (one library build each layout), a new damage draw each."""
    scans: int = InspectStationConfig.scan_budget
    """Scan budget of every episode (the env's default)."""
    planners: tuple[str, ...] = ("greedy", "random")
    tiers: tuple[str, ...] = DAMAGE_TIERS
    n_sites: tuple[int, int] = (1, 4)
    clean_fraction: float = 0.2
    pose_error_fraction: float = 0.3
    pose_error_position: float = 0.01
    """Standard deviation (m) of the sensor position error in those episodes."""
    pose_error_angle: float = 0.005
    """Standard deviation (rad) of the sensor angle error in those episodes."""
    min_points: int = InspectStationConfig.min_segment_points
    seed: int = 0
    first_layout_seed: int = 100_000
    lidar: LidarConfig = field(default_factory=LidarConfig)

    def __post_init__(self) -> None:
        for name in ("stations", "episodes_per_station", "scans"):
            if getattr(self, name) < 1:
                raise ValueError(f"SurveyCaptureConfig.{name} must be >= 1")
        unknown = [p for p in self.planners if p not in SCRIPTED]
        if not self.planners or unknown:
            raise ValueError(
                f"SurveyCaptureConfig.planners: {list(self.planners)!r}; "
                f"allowed: {sorted(SCRIPTED)}"
            )
        unknown = [t for t in self.tiers if t not in DAMAGE_TIERS]
        if not self.tiers or unknown:
            raise ValueError(
                f"SurveyCaptureConfig.tiers: {list(self.tiers)!r}; allowed: {sorted(DAMAGE_TIERS)}"
            )
        if not 1 <= self.n_sites[0] <= self.n_sites[1]:
            raise ValueError(
                f"SurveyCaptureConfig.n_sites must be 1 <= lo <= hi, got {self.n_sites}"
            )
        for name in ("clean_fraction", "pose_error_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SurveyCaptureConfig.{name} must be in [0, 1]")
        for name in ("pose_error_position", "pose_error_angle"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"SurveyCaptureConfig.{name} must be >= 0")
        if self.min_points < 16:
            raise ValueError(
                "SurveyCaptureConfig.min_points must be >= 16 (the detector's minimum)"
            )
        if not 0 <= self.first_layout_seed <= HELD_OUT_SEED - self.stations:
            raise ValueError(
                f"SurveyCaptureConfig.first_layout_seed + stations must stay <= {HELD_OUT_SEED} "
                "(held-out and validation seeds are never trained on), "
                f"got {self.first_layout_seed}"
            )

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        for name in ("planners", "tiers", "n_sites"):
            data[name] = list(data[name])
        return data


@dataclass(frozen=True)
class _BlindResult:
    score: float
    is_damaged: bool
    point_scores: np.ndarray


class BlindDetector:
    """A detector that sees no damage: the map stays cold and episodes run their full budget."""

    threshold = 0.0

    def score_batch(self, clouds: list[np.ndarray], **_: Any) -> list[_BlindResult]:
        return [_BlindResult(0.0, False, np.zeros(len(c), np.float32)) for c in clouds]


def _episode_env(
    config: SurveyCaptureConfig, layout: Path, tier: str, sites: int, pose: bool, detector: Any
):
    lidar = config.lidar
    if pose:
        lidar = replace(
            lidar,
            pose_error_position=config.pose_error_position,
            pose_error_angle=config.pose_error_angle,
        )
    return gym.make(
        "InspectStation-v1",
        station=str(layout),
        damage_sites=sites,
        damage_tier=tier,
        lidar=lidar,
        detector=detector,
        scan_budget=config.scans,
        min_segment_points=config.min_points,
    )


class SurveyScan(NamedTuple):
    """One scan of a survey episode, as :func:`station_scans` walks them."""

    env: Any
    """The unwrapped env, at the scan's pose while the tuple is current."""
    scan: Scan
    tier: int
    """Code of the episode's damage tier in :data:`detector.dataset.TIERS` (0: clean)."""
    last: bool
    """The episode's last scan (the env still holds the episode's map and scan log)."""


def station_scans(
    config: SurveyCaptureConfig, j: int, layouts: Path, detector: Any = None
) -> Iterator[SurveyScan]:
    """Every scan of station ``j``'s survey episodes, in order; deterministic.

    ``detector`` is the env's (default: :class:`BlindDetector`, so every episode takes its
    full budget; a learned one fills the evidence map and may end an episode early).
    """
    import inspect_env  # noqa: F401  (registers the env)

    rng = np.random.default_rng([config.seed, j])
    layout = pool_layouts(1, layouts, first_seed=config.first_layout_seed + j)[0]
    tier = config.tiers[j % len(config.tiers)]
    for e in range(config.episodes_per_station):
        clean = rng.random() < config.clean_fraction
        sites = 0 if clean else int(rng.integers(config.n_sites[0], config.n_sites[1] + 1))
        pose = bool(rng.random() < config.pose_error_fraction)
        seed = int(rng.integers(2**31))
        planner = config.planners[(j * config.episodes_per_station + e) % len(config.planners)]
        env = _episode_env(
            config, layout, tier, sites, pose, BlindDetector() if detector is None else detector
        )
        try:
            policy = make_policy(planner)
            obs, _ = env.reset(seed=seed)
            policy.reset(env, seed=seed)
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(policy.act(obs))
                policy.observe(obs, info)
                done = terminated or truncated
                code = 0 if clean else TIERS.index(tier)
                yield SurveyScan(env.unwrapped, env.unwrapped.last_scan, code, done)
        finally:
            env.close()


def scan_records(env: Any, scan: Scan, tier: int, min_points: int) -> Iterator[CloudRecord]:
    """One record per component segment of ``scan`` with at least ``min_points`` returns."""
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3], pose[:3, 3] = scan.sensor_rotation, scan.sensor_position  # as reported
    components = env.station.components
    for cid in np.unique(scan.component_id):
        mine = scan.component_id == cid
        if mine.sum() < min_points:
            continue
        mask = scan.site_id[mine] >= 0
        yield CloudRecord(
            points=scan.points_sensor[mine],
            damage_mask=mask,
            label=LABELS.index(components[int(cid)].shape),
            damaged=bool(mask.any()),
            sensor_pose=pose,
            source=0,
            tier=tier,
        )


def capture_station(config: SurveyCaptureConfig, j: int, layouts: Path) -> list[CloudRecord]:
    """The records of station ``j``, in order (deterministic)."""
    return [
        record
        for step in station_scans(config, j, layouts)
        for record in scan_records(step.env, step.scan, step.tier, config.min_points)
    ]


def survey_capture(
    root: str | Path,
    config: SurveyCaptureConfig,
    layouts: str | Path = "runs/layouts",
    show_progress: bool = True,
    chunk_size: int = 256,
) -> Dataset:
    """Write (or resume) a survey capture under ``root``; returns it opened.

    Each station's records are flushed when it is done: an interrupt loses at most the
    station in progress, and a rerun resumes there.
    """
    return write_capture(
        root,
        lambda j: capture_station(config, j, Path(layouts)),
        config.stations,
        generator={"name": "survey_capture", "labelling": LABELLING, **config.to_json()},
        seed=config.seed,
        sources=["lidar_survey"],
        description="LiDAR segments of planner surveys of random stations (agents.captures)",
        show_progress=show_progress,
        chunk_size=chunk_size,
    )


def write_capture(
    root: str | Path,
    records_of: Callable[[int], list[CloudRecord]],
    stations: int,
    *,
    generator: dict[str, Any],
    seed: int,
    sources: list[str],
    description: str,
    show_progress: bool,
    chunk_size: int,
) -> Dataset:
    """Write (or resume) the records of stations ``0 .. stations - 1`` (``records_of(j)``,
    deterministic) under ``root``, flushed station by station; returns the dataset opened."""
    root = Path(root)
    with DatasetWriter(
        root,
        chunk_size=chunk_size,
        generator=generator,
        seed=seed,
        sources=sources,
        description=description,
    ) as writer:
        counts = read_progress(root)
        start, skip = resume_point(counts, writer.n_done)
        for j in progress(range(start, stations), "stations", show_progress, stations):
            records = records_of(j)
            for record in records[skip:]:
                writer.append(record)
            writer.flush()
            skip = 0
            counts = counts[:j] + [len(records)]
            write_progress(root, counts)
    return Dataset(root)


def add_survey_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a survey capture (``--out``, stations, episodes, planners, seeds...)."""
    d = SurveyCaptureConfig()
    parser.add_argument("--out", required=True, help="dataset folder (resumes if it exists)")
    parser.add_argument("--stations", type=int, default=d.stations, help="procedural stations")
    parser.add_argument("--episodes", type=int, default=d.episodes_per_station, help="per station")
    parser.add_argument("--scans", type=int, default=d.scans, help="scan budget per episode")
    parser.add_argument("--planners", default=",".join(d.planners), help="comma-separated")
    parser.add_argument("--tiers", default=",".join(d.tiers), help="comma-separated damage tiers")
    parser.add_argument(
        "--pose-error-fraction",
        type=float,
        default=d.pose_error_fraction,
        help="share of the episodes with a sensor pose error",
    )
    parser.add_argument("--seed", type=int, default=d.seed, help="damage draws and poses")
    parser.add_argument(
        "--first-layout-seed",
        type=int,
        default=d.first_layout_seed,
        help="station j is the procedural layout of this seed + j",
    )
    parser.add_argument("--layouts", default="runs/layouts", help="folder for layout JSON files")


def survey_config(args: argparse.Namespace) -> SurveyCaptureConfig:
    """The config of parsed :func:`add_survey_arguments` options (ValueError names a field)."""
    return SurveyCaptureConfig(
        stations=args.stations,
        episodes_per_station=args.episodes,
        scans=args.scans,
        planners=tuple(args.planners.split(",")),
        tiers=tuple(args.tiers.split(",")),
        pose_error_fraction=args.pose_error_fraction,
        seed=args.seed,
        first_layout_seed=args.first_layout_seed,
    )


def run_capture(
    capture: Callable[[argparse.Namespace], Dataset], args: argparse.Namespace, kind: str
) -> int:
    """Run ``capture(args)``, print what it wrote; exit status 2 with the error on bad input."""
    try:
        dataset = capture(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{len(dataset)} {kind} ({int(dataset.damaged.sum())} damaged) in {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.captures --out DIR``: write (or resume) a survey capture."""
    parser = CommandParser(prog="python -m agents.captures", description=__doc__.split("\n")[0])
    add_survey_arguments(parser)
    args = parser.parse_args(argv)
    return run_capture(
        lambda a: survey_capture(a.out, survey_config(a), a.layouts), args, "segments"
    )


if __name__ == "__main__":
    sys.exit(main())

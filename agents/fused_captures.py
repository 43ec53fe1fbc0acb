"""Fused captures: local clouds fused over a survey episode's scans, labelled per return.

A survey grazes most damage sites with a few returns from each of several scans. The env's
second look at a candidate (``env.unwrapped.rescore``) scores what every scan so far put
within a radius of a point (:class:`inspect_env.env.fused_cloud.FusedCloud`), a cloud no
single scan gives. This module records such clouds for training and evaluation: survey
episodes walked as :mod:`agents.captures` walks them (same layouts, planners, damage draws
and pose errors), but with a learned detector in the env, so that its evidence map holds the
candidates a policy would rescore. At each episode's end it cuts one fused cloud around:

* every damage site (its centre, on its component);
* each of the map's ``candidates`` strongest clusters, reported or not;
* ``random_anchors`` returns drawn uniformly from the episode's scans.

A cloud of fewer than ``survey.min_points`` returns is skipped. Points are given as ``rescore``
gives them to the detector: world axes, moved so that the clouds' mean sensor position (the
contributing scans' sensor positions weighted by their returns) is the origin; the record's
``sensor_pose`` is that translation. Labelling (``generator.labelling``): a return is damage
when it lies on a site in its scan (``Scan.site_id >= 0``); a cloud is damaged when any of its
returns is. With a learned detector an episode ends when the map has found every site, so
episodes may be shorter than the budget.

Resumable and atomic like every capture (:func:`agents.captures.write_capture`)::

    python -m agents.fused_captures --out data/fused-train --stations 80 --seed 7
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.captures import (
    SurveyCaptureConfig,
    add_survey_arguments,
    run_capture,
    station_scans,
    survey_config,
    write_capture,
)
from detector.cli import CommandParser
from detector.dataset import LABELS, CloudRecord, Dataset
from detector.validation import check_int, check_real
from inspect_env.env.fused_cloud import FusedCloud
from inspect_env.lidar import Scan

LABELLING = {
    "point": "return on a damage site in its scan (Scan.site_id >= 0)",
    "cloud_damaged": "any return on damage",
    "anchors": "every site centre, the map's strongest candidates, random returns",
}


@dataclass(frozen=True)
class FusedCaptureConfig:
    """What a fused capture contains (validated; see the module docstring)."""

    survey: SurveyCaptureConfig = field(default_factory=SurveyCaptureConfig)
    """The survey episodes walked (stations, planners, damage, pose error, seeds)."""
    radius: float = 0.3
    """Metres around an anchor (the default of ``env.rescore``)."""
    candidates: int = 8
    """The map's strongest clusters cut out at each episode's end."""
    random_anchors: int = 4
    """Random returns of the episode cut out at its end."""
    detector: str = "pointnet"
    """The env's detector: ``"pointnet"`` or a checkpoint path (it fills the map)."""

    def __post_init__(self) -> None:
        check_real("FusedCaptureConfig", "radius", self.radius, positive=True)
        check_int("FusedCaptureConfig", "candidates", self.candidates, 0)
        check_int("FusedCaptureConfig", "random_anchors", self.random_anchors, 0)
        if self.detector in ("oracle", "nominal") or not self.detector:
            raise ValueError(
                "FusedCaptureConfig.detector must be 'pointnet' or a checkpoint path (a learned "
                f"detector, whose map has candidates), got {self.detector!r}"
            )

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "survey": self.survey.to_json()}


def anchors(
    env: Any, scans: list[Scan], rng: np.random.Generator, config: FusedCaptureConfig
) -> list[tuple[np.ndarray, int]]:
    """(centre_world, component_id) of every anchor of an episode that has just ended, each
    once (linked clusters of one detection share its centre)."""
    out: list[tuple[np.ndarray, int]] = [
        (site.center_world, site.component_id) for site in env.station.sites
    ]
    clusters = env.evidence_map.candidates(config.candidates)
    out += [(c.center_world, c.component_id) for c in clusters]
    ends = np.cumsum([len(scan) for scan in scans])
    if not len(ends) or ends[-1] == 0:
        return _distinct(out)
    for flat in rng.integers(ends[-1], size=config.random_anchors):
        s = int(np.searchsorted(ends, flat, side="right"))
        i = int(flat - (ends[s - 1] if s else 0))
        out.append((scans[s].points_reported()[i], int(scans[s].component_id[i])))
    return _distinct(out)


def _distinct(anchors: list[tuple[np.ndarray, int]]) -> list[tuple[np.ndarray, int]]:
    seen, out = set(), []
    for centre, component in anchors:
        key = (int(component), *np.asarray(centre, np.float64).round(6).tolist())
        if key not in seen:
            seen.add(key)
            out.append((centre, component))
    return out


def fused_record(cloud: FusedCloud, scans: list[Scan], label: int, tier: int) -> CloudRecord:
    """``cloud`` as a record: points about its mean sensor position, per-return damage from
    the scans' ground truth."""
    mask = np.zeros(len(cloud), bool)
    for s in np.unique(cloud.scan):
        mine = cloud.scan == s
        mask[mine] = scans[int(s)].site_id[cloud.index[mine]] >= 0
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = cloud.sensor_world
    return CloudRecord(
        points=(cloud.points_world - cloud.sensor_world).astype(np.float32),
        damage_mask=mask,
        label=label,
        damaged=bool(mask.any()),
        sensor_pose=pose,
        source=0,
        tier=tier,
    )


def capture_station(config: FusedCaptureConfig, j: int, layouts: Path) -> list[CloudRecord]:
    """The fused records of station ``j``'s survey episodes, in order (deterministic)."""
    rng = np.random.default_rng([config.survey.seed, j, 1])
    records, scans = [], []
    for step in station_scans(config.survey, j, layouts, detector=config.detector):
        scans.append(step.scan)
        if not step.last:
            continue
        components = step.env.station.components
        for centre, component in anchors(step.env, scans, rng, config):
            cloud = step.env.fused_cloud(centre, int(component), config.radius)
            if len(cloud) >= config.survey.min_points:
                label = LABELS.index(components[int(component)].shape)
                records.append(fused_record(cloud, scans, label, step.tier))
        scans = []
    return records


def fused_capture(
    root: str | Path,
    config: FusedCaptureConfig,
    layouts: str | Path = "runs/layouts",
    show_progress: bool = True,
    chunk_size: int = 256,
) -> Dataset:
    """Write (or resume) a fused capture under ``root``; returns it opened."""
    return write_capture(
        root,
        lambda j: capture_station(config, j, Path(layouts)),
        config.survey.stations,
        generator={"name": "fused_capture", "labelling": LABELLING, **config.to_json()},
        seed=config.survey.seed,
        sources=["lidar_fused"],
        description="local clouds fused over survey episodes' scans (agents.fused_captures)",
        show_progress=show_progress,
        chunk_size=chunk_size,
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.fused_captures --out DIR``: write (or resume) a fused capture."""
    d = FusedCaptureConfig()
    parser = CommandParser(
        prog="python -m agents.fused_captures", description=__doc__.split("\n")[0]
    )
    add_survey_arguments(parser)
    parser.add_argument("--radius", type=float, default=d.radius, help="metres around an anchor")
    parser.add_argument("--candidates", type=int, default=d.candidates, help="per episode")
    parser.add_argument("--random-anchors", type=int, default=d.random_anchors, help="per episode")
    parser.add_argument("--detector", default=d.detector, help="'pointnet' or a checkpoint path")
    args = parser.parse_args(argv)

    def capture(a: argparse.Namespace) -> Dataset:
        config = FusedCaptureConfig(
            survey=survey_config(a),
            radius=a.radius,
            candidates=a.candidates,
            random_anchors=a.random_anchors,
            detector=a.detector,
        )
        return fused_capture(a.out, config, a.layouts)

    return run_capture(capture, args, "fused clouds")


if __name__ == "__main__":
    sys.exit(main())

"""The learned detector beside its baselines on the same capture segments, with and without
pose error (``python -m inspect_env baselines``).

Scorers, each giving a segment score and (where it has one) a per-return score:

* ``learned``: the detector (segment score, point probabilities; damage scored in chunks as
  the environment scores, :data:`detector.scan_scoring.SEGMENT_CHUNK_POINTS`), which sees only the
  returns in the sensor frame, so a pose error does not reach it;
* ``thesis_zscore``: the thesis's Ch. 5.1 rule, how far the classifier's confidence lies below
  its class's mean on normal training clouds (:func:`detector.evaluate.zscore_confidence`);
* ``cad``: depth below the component's nominal (CAD) surface of the returns placed with the
  *reported* sensor pose, the segment scored by the mean of its ``top_k`` deepest returns
  (the env's nominal detector);
* ``cad_registered``: the same after registering the segment to the CAD surface
  (:mod:`inspect_env.cad_registration`).

The segments are those of ``python -m inspect_env capture --seed SEED`` (the same stations,
views and labels: :func:`inspect_env.captures.station_scans` and
:func:`~inspect_env.captures.segments`), regenerated here because a stored capture keeps
neither the component's CAD model nor the true pose. Every scan is scored twice: with the
exact pose, and with a reported pose off by a draw of ``pose_error_position`` metres and
``pose_error_angle`` radians (standard deviations per axis; one draw per scan). Figures per
damage tier (that tier's damaged segments against every normal one): AUROC and recall at
5 % false positives; per-return AUROC over all tiers.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from detector.dataset import TIERS
from detector.metrics import auroc, tpr_at_fpr
from detector.scan_scoring import SEGMENT_CHUNK_EXTENT, SEGMENT_CHUNK_POINTS, score_in_chunks
from detector.validation import check_int, check_real
from inspect_env.cad_registration import registered_depth
from inspect_env.captures import CaptureConfig, segments, station_scans
from inspect_env.env.detectors import NOMINAL_TOP_K
from inspect_env.progress import progress

POSES = ("exact", "error")
"""The two reported poses every scan is scored with."""

SCORERS = ("learned", "thesis_zscore", "cad", "cad_registered")


@dataclass(frozen=True)
class BaselineConfig:
    """Which segments and pose errors the comparison uses (validated)."""

    stations: int = 40
    scans_per_station: int = CaptureConfig().scans_per_station
    seed: int = 2
    """The capture seed (2: the held-out stations of the model card's test capture)."""
    pose_error_position: float = 0.01
    pose_error_angle: float = 0.005
    top_k: int = NOMINAL_TOP_K

    def __post_init__(self) -> None:
        for name in ("stations", "scans_per_station", "top_k"):
            check_int("BaselineConfig", name, getattr(self, name), 1)
        for name in ("pose_error_position", "pose_error_angle"):
            check_real("BaselineConfig", name, getattr(self, name))

    @property
    def capture(self) -> CaptureConfig:
        return CaptureConfig(
            stations=self.stations, scans_per_station=self.scans_per_station, seed=self.seed
        )


def _top_k(depth: np.ndarray, k: int) -> float:
    k = min(k, len(depth))
    return float(np.partition(np.maximum(depth, 0.0), len(depth) - k)[-k:].mean())


def _reported_pose(
    rotation: np.ndarray, position: np.ndarray, config: BaselineConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A reported pose about the true one (what the arm believes), drawn like the LiDAR's."""
    turn = Rotation.from_rotvec(rng.normal(0.0, config.pose_error_angle, 3)).as_matrix()
    return turn @ rotation, position + rng.normal(0.0, config.pose_error_position, 3)


def score_segments(detector, config: BaselineConfig, show_progress: bool = True) -> dict:
    """Every scorer's segment and point scores on the comparison's segments (plain arrays).

    Keys: ``damaged``, ``tier`` (per segment), ``point_mask`` (per return), and
    ``<scorer>/<pose>`` with ``<scorer>/<pose>/points`` (point scores, where the scorer has
    them) for every scorer and pose.
    """
    from detector.evaluate import zscore_confidence

    capture = config.capture
    stats = detector.metadata.get("confidence_stats")
    out: dict[str, list] = {"damaged": [], "tier": [], "point_mask": []}
    for j in progress(range(config.stations), "stations", show_progress, config.stations):
        rng = np.random.default_rng([config.seed, j, 1])  # the pose errors of station j
        for station, scan, tier in station_scans(capture, j):
            reported = _reported_pose(scan.sensor_rotation, scan.sensor_position, config, rng)
            poses = {"exact": (scan.sensor_rotation, scan.sensor_position), "error": reported}
            parts = list(segments(capture, scan))
            if not parts:
                continue
            clouds = [scan.points_sensor[mine] for _, mine in parts]
            results = detector.score_batch(clouds, damage=False)  # classes; damage in chunks
            chunked = score_in_chunks(detector, clouds, SEGMENT_CHUNK_POINTS, SEGMENT_CHUNK_EXTENT)
            for (cid, mine), result, damage in zip(parts, results, chunked, strict=True):
                on_damage = scan.site_id[mine] >= 0
                out["damaged"].append(on_damage.sum() >= capture.min_damage_points)
                out["tier"].append(tier)
                out["point_mask"].append(on_damage)
                z = np.nan
                if stats:
                    probs = result.pointnet_probs  # the thesis PointNet's, as in Ch. 5.1
                    confidence, pred = np.array([probs.max()]), np.array([probs.argmax()])
                    z = float(zscore_confidence(confidence, pred, stats)[0])
                component = station.components[cid]
                points = scan.points_sensor[mine].astype(np.float64)
                for pose, (rotation, position) in poses.items():
                    world = points @ rotation.T + position
                    depths = {
                        "cad": -component.signed_distance(world),
                        "cad_registered": registered_depth(world, component),
                    }
                    for name, depth in depths.items():
                        out.setdefault(f"{name}/{pose}", []).append(_top_k(depth, config.top_k))
                        out.setdefault(f"{name}/{pose}/points", []).append(depth)
                    out.setdefault(f"learned/{pose}", []).append(damage.score)
                    out.setdefault(f"learned/{pose}/points", []).append(damage.point_scores)
                    out.setdefault(f"thesis_zscore/{pose}", []).append(z)
    return {
        key: np.concatenate(value)
        if key.endswith("points") or key == "point_mask"
        else np.asarray(value)
        for key, value in out.items()
    }


def summarize(scores: dict) -> dict:
    """Per scorer and pose: AUROC and recall at 5 % FPR per tier, and per-return AUROC."""
    damaged, tier = scores["damaged"].astype(bool), scores["tier"]
    result: dict = {"n_segments": int(len(damaged)), "n_damaged": {}}
    for code, name in enumerate(TIERS):
        if code and (damaged & (tier == code)).any():
            result["n_damaged"][name] = int((damaged & (tier == code)).sum())
    for scorer in SCORERS:
        for pose in POSES:
            key = f"{scorer}/{pose}"
            s = scores.get(key)
            if s is None or not np.all(np.isfinite(s)):
                continue
            row: dict = {}
            for code, name in enumerate(TIERS):
                positives = damaged & (tier == code)
                if code and positives.any() and (~damaged).any():
                    keep = ~damaged | positives
                    row[name] = {
                        "auroc": auroc(s[keep], damaged[keep]),
                        "recall_at_5_fpr": tpr_at_fpr(s[keep], damaged[keep]),
                    }
            points = scores.get(f"{key}/points")
            mask = scores["point_mask"]
            if points is not None and mask.any() and not mask.all():
                row["per_point_auroc"] = auroc(points, mask)
            result[key] = row
    return result


def markdown(summary: dict, config: BaselineConfig) -> str:
    """The summary as a markdown table (one row per scorer and pose)."""
    tiers = list(summary["n_damaged"])
    lines = [
        f"# Detector and baselines on {summary['n_segments']} capture segments",
        "",
        f"`capture --seed {config.seed}` stations 0-{config.stations - 1}, "
        f"{config.scans_per_station} views each; damaged segments per tier: "
        + ", ".join(f"{t} {n}" for t, n in summary["n_damaged"].items())
        + f". Pose error: {config.pose_error_position * 1000:g} mm and "
        f"{config.pose_error_angle * 1000:g} mrad (s.d. per axis, one draw per scan).",
        "",
        "| scorer | pose | "
        + " | ".join(f"{t} AUROC | {t} recall at 5% FPR" for t in tiers)
        + " | per-point AUROC |",
        "| --- | --- |" + " --- | --- |" * len(tiers) + " --- |",
    ]
    for scorer in SCORERS:
        for pose in POSES:
            row = summary.get(f"{scorer}/{pose}")
            if row is None:
                continue
            cells = []
            for t in tiers:
                r = row.get(t)
                cells += (
                    ["-", "-"]
                    if r is None
                    else [
                        f"{r['auroc']:.3f}",
                        f"{r['recall_at_5_fpr']:.1%}",
                    ]
                )
            point = row.get("per_point_auroc")
            cells.append("-" if point is None else f"{point:.3f}")
            lines.append(f"| {scorer} | {pose} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run(detector, config: BaselineConfig, out: str | Path, show_progress: bool = True) -> str:
    """Score, summarise and write ``baselines.json`` and ``baselines.md`` under ``out``."""
    summary = summarize(score_segments(detector, config, show_progress))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = markdown(summary, config)
    data = {"config": asdict(config), **summary}
    (out / "baselines.json").write_text(json.dumps(data, indent=2) + "\n")
    (out / "baselines.md").write_text(report)
    return report

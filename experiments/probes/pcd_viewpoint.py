"""Scans written as world-frame PCD files, scored as ``python -m detector score`` scores them.

The model card's figure ("Scoring a scan from a file") comes from::

    python -m experiments.probes.pcd_viewpoint --seeds 8

For each seed, ``gateway-mock`` with three medium sites; for each site the arm takes the view
``inspect_env.viewpoints.find_view`` gives of it, and each component the scan hits is written
in the world frame as a binary PCD whose ``VIEWPOINT`` is the sensor position (what a ROS or
PCL user's file holds). Each file is read with :func:`detector.scan_io.read_scan` and scored
with :func:`detector.scan_scoring.score_scan`, once with the file's ``VIEWPOINT`` as the
scanner position (the command's default) and once with the origin (``--sensor 0 0 0``). It
prints the per-point AUROC over all returns, the segment AUROC, and how many damaged and
normal segments the checkpoint's threshold flags; segments with 1-9 returns on damage are left
out, as the captures' labelling rule leaves them.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import detector
from detector.constants import MIN_POINTS
from detector.metrics import auroc
from detector.scan_io import read_scan
from detector.scan_scoring import ScanScoringConfig, score_scan
from inspect_env import DamageConfig, LidarConfig, build_station, load_layout
from inspect_env.lidar import Lidar
from inspect_env.viewpoints import find_view


def write_binary_pcd(path: Path, points: np.ndarray, viewpoint: np.ndarray) -> None:
    """``points`` (N, 3) as a PCD v0.7 file, ``DATA binary``, float32 ``x y z``."""
    n = len(points)
    tx, ty, tz = (float(v) for v in viewpoint)
    header = (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\n"
        f"HEIGHT 1\nVIEWPOINT {tx} {ty} {tz} 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    path.write_bytes(header.encode() + np.ascontiguousarray(points, "<f4").tobytes())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4, help="stations (damage seeds 0..n-1)")
    args = parser.parse_args()
    model = detector.load(device="cpu")
    lidar = Lidar(LidarConfig())
    points: dict[str, list[np.ndarray]] = {"viewpoint": [], "origin": []}
    clouds: dict[str, list[float]] = {"viewpoint": [], "origin": []}
    labels: list[np.ndarray] = []
    damaged: list[bool] = []
    with tempfile.TemporaryDirectory() as folder:
        for seed in range(args.seeds):
            station = build_station(load_layout("gateway-mock"), DamageConfig(n_sites=3), seed)
            for site in station.sites:
                q = find_view(station, site.center_world, site.normal_world)
                if q is None:
                    continue
                station.set_arm(q)
                scan = lidar.scan(station)
                for component in np.unique(scan.component_id[scan.component_id >= 0]):
                    mine = scan.component_id == component
                    on_damage = scan.site_id[mine] >= 0
                    if mine.sum() < 2 * MIN_POINTS or 0 < on_damage.sum() < 10:
                        continue  # too small, or damage grazed (neither label is fair)
                    path = Path(folder) / f"scan-{len(damaged)}.pcd"
                    write_binary_pcd(path, scan.points_world[mine], scan.sensor_position)
                    cloud = read_scan(path)
                    for name, sensor in (("viewpoint", cloud.scanner), ("origin", None)):
                        config = ScanScoringConfig(sensor=sensor or (0.0, 0.0, 0.0))
                        result = score_scan(model, cloud.points, config)
                        points[name].append(result.point_scores)
                        clouds[name].append(result.score)
                    labels.append(on_damage)
                    damaged.append(bool(on_damage.any()))
    truth, is_damaged = np.concatenate(labels), np.array(damaged)
    print(
        f"{len(damaged)} world-frame PCD segments ({is_damaged.sum()} damaged), "
        f"{truth.sum()} of {len(truth)} returns on damage; threshold {model.threshold:.3f}"
    )
    for name in points:
        scores = np.array(clouds[name])
        flags = scores > model.threshold
        print(
            f"scanner at the {name}: per-point AUROC "
            f"{auroc(np.concatenate(points[name]), truth):.3f}, segment AUROC "
            f"{auroc(scores, is_damaged):.3f}, flagged {flags[is_damaged].sum()} of "
            f"{is_damaged.sum()} damaged and {flags[~is_damaged].sum()} of "
            f"{(~is_damaged).sum()} normal"
        )


if __name__ == "__main__":
    main()

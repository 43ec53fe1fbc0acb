"""The episode's returns kept in the world, to fuse a candidate's surroundings over every scan.

The evidence map keeps cells, not returns. To judge a candidate again with everything seen of
it, the environment keeps each scan's returns placed with the *reported* sensor pose (as the
map places them) and cuts out the returns of one component within a radius of a point: a
:class:`FusedCloud`, which the learned detector scores as one cloud
(:meth:`inspect_env.env.environment.InspectStationEnv.rescore`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from detector.validation import check_int, check_real
from inspect_env.lidar import Scan

if TYPE_CHECKING:
    from detector.scan_scoring import ScanScore
    from detector.scoring import Detector


@dataclass(frozen=True)
class FusedCloud:
    """One component's returns near a point, over every scan that saw them."""

    points_world: np.ndarray
    """(N, 3) float64, metres, placed with each scan's reported pose."""
    scan: np.ndarray
    """(N,) index (0-based, in episode order) of the scan each return came from."""
    index: np.ndarray
    """(N,) each return's index within its scan (``Scan.points_sensor[index]``), so ground
    truth of the scans can be looked up (as survey captures label fused clouds)."""
    sensor_world: np.ndarray
    """(3,) the contributing scans' sensor positions, weighted by their returns here: where
    the fused cloud is seen from."""

    def __len__(self) -> int:
        return len(self.points_world)

    @property
    def n_scans(self) -> int:
        return int(len(np.unique(self.scan)))

    def score(self, model: Detector) -> ScanScore:
        """``model``'s verdict on the cloud seen from :attr:`sensor_world` (per-point
        probabilities and a cloud score, :func:`detector.scan_scoring.score_scan`)."""
        from detector.scan_scoring import ScanScoringConfig, score_scan

        x, y, z = (float(v) for v in self.sensor_world)
        return score_scan(model, self.points_world, ScanScoringConfig(sensor=(x, y, z)))


@dataclass
class ScanLog:
    """Every scan's returns in the world (reported pose) and components, in episode order."""

    points: list[np.ndarray] = field(default_factory=list)
    components: list[np.ndarray] = field(default_factory=list)
    sensors: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.points)

    def add(self, scan: Scan, points_world: np.ndarray) -> None:
        """Keep ``scan``'s returns placed at ``points_world`` (N, 3): its reported (or
        registered) placement, as the caller fused it."""
        self.points.append(np.asarray(points_world, np.float32))
        self.components.append(np.asarray(scan.component_id, np.int32))
        self.sensors.append(np.asarray(scan.sensor_position, np.float64))

    def clear(self) -> None:
        self.points.clear()
        self.components.clear()
        self.sensors.clear()

    def local_cloud(self, center_world: np.ndarray, component_id: int, radius: float) -> FusedCloud:
        """The returns on ``component_id`` within ``radius`` metres of ``center_world``."""
        check_int("local_cloud", "component_id", component_id, 0)
        check_real("local_cloud", "radius", radius, positive=True)
        center = np.asarray(center_world, np.float64).reshape(3)
        parts, scans, indices = [], [], []
        for i, (points, components) in enumerate(zip(self.points, self.components, strict=True)):
            near = np.flatnonzero(
                (components == component_id)
                & (np.einsum("ij,ij->i", points - center, points - center) <= radius * radius)
            )
            if len(near):
                parts.append(points[near].astype(np.float64))
                scans.append(np.full(len(near), i))
                indices.append(near)
        if not parts:
            return FusedCloud(np.zeros((0, 3)), np.zeros(0, int), np.zeros(0, int), center.copy())
        weights = [float(len(near)) for near in indices]
        sensor = np.average(
            np.array([self.sensors[int(s[0])] for s in scans]), axis=0, weights=weights
        )
        return FusedCloud(
            np.concatenate(parts), np.concatenate(scans), np.concatenate(indices), sensor
        )

"""The env's observation: its space, and the entries built from the last scan and the map.

Pure functions of the config and the env's state, so the shell
(:class:`~inspect_env.env.environment.InspectStationEnv`) only gathers the arrays. Nothing here
reads ground truth.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from inspect_env.env.config import InspectStationConfig
from inspect_env.env.evidence import EvidenceMap
from inspect_env.lidar import Scan

MAX_SCORE_BOUND = 1000.0
"""Upper bound of the ``max_score`` observation (scores are clipped to it; real detector
scores are metres or fractions, far below)."""

CANDIDATE_FIELDS = ("x", "y", "z", "confidence", "scans", "reported")
"""Columns of the ``obs_mode="map"`` candidate table (position in the arm-base frame, m)."""

CANDIDATE_BOUND = 100.0
"""Bound of the candidate table's entries (positions are clipped to it, metres)."""

MAX_DETECTIONS_BOUND = 1000.0
"""Upper bound of the ``open_detections`` observation entries."""


def observation_space(
    cfg: InspectStationConfig, lower: np.ndarray, upper: np.ndarray
) -> spaces.Dict:
    """The ``Dict`` observation space of a config, ``qpos`` bounded by the joint limits."""
    m, k = cfg.max_components, cfg.n_viewpoints
    entries: dict[str, spaces.Space] = {
        "qpos": spaces.Box(lower.astype(np.float32), upper.astype(np.float32)),
        "coverage": spaces.Box(0.0, 1.0, (m,), np.float32),
        "max_score": spaces.Box(0.0, MAX_SCORE_BOUND, (m,), np.float32),
        "flagged": spaces.MultiBinary(m),
        "map_seen": spaces.Box(0.0, 1.0, (m,), np.float32),
        "max_evidence": spaces.Box(0.0, 1.0, (m,), np.float32),
        "open_detections": spaces.Box(0.0, MAX_DETECTIONS_BOUND, (m,), np.float32),
        "component_mask": spaces.MultiBinary(m),
        "visited": spaces.MultiBinary(k),
        "scans_left": spaces.Box(0.0, float(cfg.scan_budget), (1,), np.float32),
    }
    if cfg.obs_mode == "pointcloud":
        r = float(cfg.lidar.max_range)
        entries["points"] = spaces.Box(-r, r, (cfg.obs_points, 3), np.float32)
        entries["points_mask"] = spaces.MultiBinary(cfg.obs_points)
    if cfg.obs_mode == "map":
        n = cfg.evidence.candidates
        b = CANDIDATE_BOUND
        entries["candidates"] = spaces.Box(-b, b, (n, len(CANDIDATE_FIELDS)), np.float32)
        entries["candidates_mask"] = spaces.MultiBinary(n)
    return spaces.Dict(entries)


def candidate_observation(
    evidence_map: EvidenceMap, size: int, base_position: np.ndarray, base_rotation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(size, 6) table of the map's strongest candidate clusters (:data:`CANDIDATE_FIELDS`,
    centres in the arm-base frame given by its world pose) and its (size,) row mask."""
    table = np.zeros((size, len(CANDIDATE_FIELDS)), dtype=np.float32)
    mask = np.zeros(size, dtype=np.int8)
    top = evidence_map.candidates(size)
    if top:
        centers = np.array([c.center_world for c in top])
        local = (centers - base_position) @ base_rotation
        table[: len(top), :3] = np.clip(local, -CANDIDATE_BOUND, CANDIDATE_BOUND)
        table[: len(top), 3] = [c.confidence for c in top]
        table[: len(top), 4] = np.minimum([c.scans for c in top], CANDIDATE_BOUND)
        table[: len(top), 5] = [float(c.id >= 0) for c in top]
        mask[: len(top)] = 1
    return table, mask


def point_observation(
    scan: Scan | None, size: int, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """(size, 3) the scan's returns in the sensor frame, evenly thinned to ``size`` and clipped
    to ``max_range``, and the (size,) row mask."""
    points = np.zeros((size, 3), dtype=np.float32)
    mask = np.zeros(size, dtype=np.int8)
    if scan is not None and len(scan):
        if len(scan) > size:
            pick = np.linspace(0, len(scan) - 1, size).astype(int)
        else:
            pick = np.arange(len(scan))
        r = float(max_range)
        points[: len(pick)] = np.clip(scan.points_sensor[pick], -r, r)
        mask[: len(pick)] = 1
    return points, mask

"""The episode's evidence map: every scan's returns fused on the station's surface.

Returns are placed in the world with the pose the arm *reports* (so a sensor pose error
smears the map as it would a real one) and binned into cubic cells of
:attr:`EvidenceConfig.resolution` metres, one cell set per component. Memory and time grow
with the surface seen, not with the scans taken: a cell exists once a return has landed in it.

Per cell the map keeps the returns, the scans that saw it, the mean position of its returns,
the mean depth residual (where the detector gives one) and the **fused damage evidence**, a
log-odds (nats; 0 = no information, > 0 damage more likely than not). Each scan adds one
observation to a cell, the log-odds its detector gives the cell's returns in that scan:

* their *mean* for detectors whose errors are correlated within a scan (the learned detector
  judges a whole patch at once, the oracle labels a whole site), so ten returns of one look
  count as one look;
* their *sum* for detectors with independent per-return errors (the nominal model's range
  noise): the sum of per-return log-likelihood ratios is the test on the cell's mean depth,
  so several looks average the noise down.

Fused evidence is the sum of a cell's observations, kept within ``±clamp`` (as occupancy maps
do) so a cell can change its mind after many looks. A cell is *hot* when its evidence exceeds
the cell threshold. **Detections** are made of hot cells of one component: a blob of touching
hot cells counts when its total evidence reaches the detection threshold (so scattered noise
never adds up) or, where a peak threshold is set, when one of its cells reaches it (a small,
sharp spot: hysteresis thresholding, hot cells grown from a strong one), and blobs within
``link_distance`` of each other are one detection (a crater field's pits, separated by
undamaged ground, are one site). Detections keep their id while they grow or merge (the
oldest id survives), so one site seen ten times is one detection.

A map may be given a **second look** (:attr:`EvidenceMap.verifier`, e.g.
:class:`inspect_env.env.second_look.SecondLook`): a strong cluster is then reported only once
the verifier accepts it (and stays reported after); until then it keeps its id but is only a
candidate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from detector.validation import check_bool, check_int, check_real
from inspect_env.env.cell_table import CellTable, fuse_returns

INITIAL_CELLS = 65536
"""Cells the map has room for before it first grows (it doubles as needed)."""

_BITS = 18
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


@dataclass(frozen=True)
class EvidenceConfig:
    """How scans are fused into the evidence map and clustered into detections (validated)."""

    resolution: float = 0.02
    """Cell edge, metres."""
    cell_threshold: float | None = None
    """Fused log-odds (nats) above which a cell belongs to a detection; None: the detector's
    own calibrated value (``SegmentDetector.cell_threshold``)."""
    link_distance: float = 0.12
    """Blobs of one component closer than this (metres, cell to cell) are one detection: a
    crater field's pits, separated by undamaged ground, make one detection."""
    detection_evidence: float | None = None
    """Total log-odds of a cluster's cells at which it is reported as a detection; None: the
    detector's own calibrated value (``SegmentDetector.detection_evidence``)."""
    peak_evidence: float | None = None
    """A blob of hot cells is also reported when one of its cells reaches this fused log-odds
    (nats), whatever its total: a small, sharp spot (hysteresis thresholding); None: the
    detector's own value (``SegmentDetector.peak_evidence``; off where it has none). A value
    above ``clamp`` turns it off."""
    clamp: float = 10.0
    """Fused log-odds of a cell are kept within ``[-clamp, clamp]``."""
    match_tolerance: float = 0.05
    """A detection finds a site when its centre lies within the site's radius plus this many
    metres of the site's centre (:func:`inspect_env.env.task.match_detections`)."""
    registration: bool = False
    """Register every scan to the map (ICP against the cells it overlaps) before fusing; for
    runs with sensor pose error (``LidarConfig.pose_error_*``)."""
    candidates: int = 16
    """``obs_mode="map"``: rows of the candidate table (the strongest clusters)."""

    def __post_init__(self) -> None:
        owner = "EvidenceConfig"
        for name in ("resolution", "link_distance", "clamp", "match_tolerance"):
            check_real(owner, name, getattr(self, name), positive=True)
        for name in ("cell_threshold", "detection_evidence", "peak_evidence"):
            if getattr(self, name) is not None:
                check_real(owner, name, getattr(self, name), positive=True)
        check_bool(owner, "registration", self.registration)
        check_int(owner, "candidates", self.candidates, 1)
        if self.cell_threshold is not None and self.cell_threshold >= self.clamp:
            raise ValueError(
                f"EvidenceConfig.cell_threshold ({self.cell_threshold}) must be below "
                f"clamp ({self.clamp}), or no cell could ever pass it"
            )


@dataclass(frozen=True)
class Detection:
    """A cluster of cells whose fused evidence says damage: what a policy would report."""

    id: int
    component_id: int
    center_world: np.ndarray
    """(3,) evidence-weighted mean position of the cluster's returns, metres."""
    extent: float
    """Largest distance from the centre to a cell of the cluster, metres (0 for one cell)."""
    evidence: float
    """Total fused log-odds of the cluster's cells, nats (what detections are ranked by)."""
    confidence: float
    """Probability of damage at the cluster's strongest cell: sigmoid of its log-odds."""
    cells: int
    returns: int
    scans: int
    """Scans that added evidence to the cluster."""
    first_scan: int
    """Scan (1-based) in which it was first reported."""

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "component_id": self.component_id,
            "center_world": [float(x) for x in self.center_world],
            "extent": self.extent,
            "evidence": self.evidence,
            "confidence": self.confidence,
            "cells": self.cells,
            "returns": self.returns,
            "scans": self.scans,
            "first_scan": self.first_scan,
        }


@dataclass
class _Track:
    """What persists of a detection between scans."""

    first_scan: int
    """Scan of the first report (that of creation until a verifier accepts it)."""
    scans: set[int] = field(default_factory=set)
    accepted: bool = False
    """Reported at least once (a verifier, where the map has one, accepted it)."""


class EvidenceMap:
    """One episode's evidence map (see the module docstring)."""

    def __init__(
        self,
        config: EvidenceConfig,
        detection_evidence: float,
        cell_threshold: float = 1.0,
        peak_evidence: float | None = None,
    ) -> None:
        self.config = config
        self.detection_evidence = float(
            detection_evidence if config.detection_evidence is None else config.detection_evidence
        )
        """Total log-odds at which a blob of hot cells counts (the config's or the default)."""
        self.cell_threshold = float(
            cell_threshold if config.cell_threshold is None else config.cell_threshold
        )
        """Log-odds above which a cell is hot (the config's or the default)."""
        peak = peak_evidence if config.peak_evidence is None else config.peak_evidence
        self.peak_evidence = math.inf if peak is None else float(peak)
        """Log-odds of one cell at which its blob counts whatever its total (inf: off)."""
        self._size = 0
        cap = INITIAL_CELLS
        self._keys = np.zeros(cap, np.int64)  # per cell, in creation order
        self._voxel = np.zeros((cap, 3), np.int32)
        self._component = np.zeros(cap, np.int32)
        self._returns = np.zeros(cap, np.int32)
        self._scans = np.zeros(cap, np.int32)
        self._last_scan = np.zeros(cap, np.int32)
        self._log_odds = np.zeros(cap, np.float32)
        self._position_sum = np.zeros((cap, 3), np.float64)
        self._depth_sum = np.zeros(cap, np.float64)
        self._depth_count = np.zeros(cap, np.int32)
        self._index = CellTable()
        self._scratch = np.full(cap, -1, np.int64)  # scratch of fuse_returns, all -1
        self._component_cells = np.zeros(0, np.int64)  # cells per component
        self._cell_track = np.zeros(cap, np.int32)  # detection id of each cell, -1 none
        self._tracked = np.zeros(0, np.int64)  # the cells with a detection id
        self._tracks: dict[int, _Track] = {}
        self._next_id = 0
        # the latest clustering of each kind (keyed by its link distance, None: touching
        # voxels) as (cells, count, labels), reused while nothing it depends on changed
        self._clusterings: dict[float | None, tuple[np.ndarray, int, np.ndarray]] = {}
        self.n_scans = 0
        self.detections: list[Detection] = []
        """The detections reported after the latest scan, strongest first."""
        self.verifier: Callable[[Detection], bool] | None = None
        """Called on a strong cluster not yet reported (its id as it will be reported); it is
        reported from the first scan the verifier returns True. None: every strong cluster is
        reported."""

    @classmethod
    def for_detector(cls, config: EvidenceConfig, detector: Any) -> EvidenceMap:
        """An empty map with ``detector``'s calibrated thresholds where ``config`` sets none
        (its ``detection_evidence``, ``cell_threshold`` and ``peak_evidence``, as
        :class:`~inspect_env.env.detectors.SegmentDetector` has them)."""
        return cls(
            config, detector.detection_evidence, detector.cell_threshold, detector.peak_evidence
        )

    # ------------------------------------------------------------------ cells
    def __len__(self) -> int:
        return self._size

    @property
    def returns(self) -> np.ndarray:
        """(C,) returns binned in each cell."""
        return self._returns[: self._size]

    @property
    def scans(self) -> np.ndarray:
        """(C,) scans that put a return in each cell."""
        return self._scans[: self._size]

    @property
    def log_odds(self) -> np.ndarray:
        """(C,) fused damage evidence of each cell, nats."""
        return self._log_odds[: self._size]

    @property
    def component(self) -> np.ndarray:
        """(C,) component index of each cell."""
        return self._component[: self._size]

    @property
    def positions(self) -> np.ndarray:
        """(C, 3) mean world position of each cell's returns."""
        n = self._size
        return self._position_sum[:n] / self._returns[:n, None]

    @property
    def depths(self) -> np.ndarray:
        """(C,) mean depth residual of each cell's returns, metres; NaN where none was given."""
        n = self._size
        count = self._depth_count[:n]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, self._depth_sum[:n] / count, np.nan)

    def cell_keys(self, points_world: np.ndarray, component_id: np.ndarray) -> np.ndarray:
        """(N,) the key of the cell each point falls into (component and voxel)."""
        voxel = np.floor(np.asarray(points_world, np.float64) / self.config.resolution)
        v = voxel.astype(np.int64) + _OFFSET
        if np.any((v < 0) | (v > _MASK)):
            raise ValueError("EvidenceMap: points lie too far from the world origin to bin")
        comp = np.asarray(component_id, np.int64)
        return (((comp << _BITS | v[:, 0]) << _BITS | v[:, 1]) << _BITS) | v[:, 2]

    @staticmethod
    def _key_voxel(keys: np.ndarray) -> np.ndarray:
        """(N, 3) integer voxel coordinates of cell keys."""
        return (
            np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1)
            - _OFFSET
        )

    # ------------------------------------------------------------------ fusion
    def add_scan(
        self,
        points_world: np.ndarray,
        component_id: np.ndarray,
        point_log_odds: np.ndarray,
        independent: bool = False,
        point_depths: np.ndarray | None = None,
    ) -> None:
        """Fuse one scan's returns and update the detections.

        Parameters
        ----------
        points_world
            (N, 3) returns in the world (placed with the reported or registered pose).
        component_id
            (N,) component of each return.
        point_log_odds
            (N,) the detector's log-odds of damage at each return (0 where not scored).
        independent
            Sum the log-odds of a cell's returns (independent per-return errors) instead of
            averaging them (see the module docstring).
        point_depths
            (N,) depth residual of each return, metres, or None; NaN entries are skipped.
        """
        self.n_scans += 1
        n = len(point_log_odds)
        if len(points_world) != n or len(component_id) != n:
            raise ValueError(
                "EvidenceMap.add_scan: points, components and log-odds differ in length"
            )
        if n == 0:
            self._update_detections()
            return
        keys = self.cell_keys(points_world, component_id)
        cells = self._cells_for(keys, np.asarray(component_id))
        depths = np.zeros(0) if point_depths is None else np.asarray(point_depths, np.float64)
        peak = fuse_returns(
            cells,
            np.asarray(point_log_odds, np.float64),
            np.asarray(points_world, np.float64),
            depths,
            independent,
            float(self.config.clamp),
            self.n_scans,
            self._scratch,
            self._log_odds,
            self._returns,
            self._scans,
            self._last_scan,
            self._position_sum,
            self._depth_sum,
            self._depth_count,
        )
        if self.verifier is None and peak <= self.cell_threshold:
            return  # no cell was or is hot: the same clusters, so the same detections
        self._update_detections()

    def _cells_for(self, keys: np.ndarray, components: np.ndarray) -> np.ndarray:
        """(N,) the cell of each key, creating the missing cells (in the order of their keys)."""
        cells = self._index.lookup(keys)
        missing = np.flatnonzero(cells < 0)
        if len(missing):
            new_keys, first, inverse = np.unique(
                keys[missing], return_index=True, return_inverse=True
            )
            start = self._size
            self._grow(start + len(new_keys))
            ids = np.arange(start, start + len(new_keys))
            self._keys[ids] = new_keys
            self._voxel[ids] = self._key_voxel(new_keys)
            new_components = components[missing[first]]
            self._component[ids] = new_components
            added = np.bincount(new_components)
            if len(added) > len(self._component_cells):
                grown = np.zeros(len(added), np.int64)
                grown[: len(self._component_cells)] = self._component_cells
                self._component_cells = grown
            self._component_cells[: len(added)] += added
            self._cell_track[ids] = -1
            self._size = start + len(new_keys)
            self._index.insert(new_keys, ids)
            cells[missing] = ids[inverse]
        return cells

    def _grow(self, needed: int) -> None:
        cap = len(self._keys)
        if needed <= cap:
            return
        while cap < needed:
            cap *= 2
        for name in (
            "_keys",
            "_voxel",
            "_component",
            "_returns",
            "_scans",
            "_last_scan",
            "_log_odds",
            "_position_sum",
            "_depth_sum",
            "_depth_count",
            "_cell_track",
        ):
            old = getattr(self, name)
            grown = np.zeros((cap, *old.shape[1:]), old.dtype)
            grown[: len(old)] = old
            setattr(self, name, grown)
        self._scratch = np.full(cap, -1, np.int64)

    # ------------------------------------------------------------------ detections
    def _clusters(self, cells: np.ndarray, distance: float | None) -> tuple[int, np.ndarray]:
        """Clusters of ``cells`` of one component: (count, label per cell). ``distance=None``
        links voxels that touch (26-neighbourhood); a distance links cells whose return
        centres lie within it."""
        if len(cells) == 0:
            return 0, np.zeros(0, np.int64)
        if distance is None:
            points = self._voxel[cells].astype(np.float64)
            distance = 1.01 * math.sqrt(3.0)
        else:
            points = self._position_sum[cells] / self._returns[cells, None]
        points[:, 0] += self._component[cells] * 1.0e7  # components never link
        pairs = cKDTree(points).query_pairs(distance, output_type="ndarray")
        graph = coo_matrix(
            (np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(len(cells),) * 2
        )
        return connected_components(graph, directed=False)

    def _cached_clusters(self, cells: np.ndarray, distance: float | None) -> tuple[int, np.ndarray]:
        """:meth:`_clusters`, reused from the previous scan where ``cells`` are the same and
        none whose position links them (``distance`` given) was seen in this scan."""
        cached = self._clusterings.get(distance)
        moved = distance is not None and bool(np.any(self._last_scan[cells] == self.n_scans))
        if cached is not None and not moved and np.array_equal(cached[0], cells):
            return cached[1], cached[2]
        count, labels = self._clusters(cells, distance)
        self._clusterings[distance] = (cells, count, labels)
        return count, labels

    def _summaries(
        self, cells: np.ndarray, labels: np.ndarray, pick: np.ndarray
    ) -> list[dict[str, Any]]:
        """Per cluster in ``pick``: its cells and figures (vectorised over clusters)."""
        lo = self._log_odds[cells].astype(np.float64)
        centres = self._position_sum[cells] / self._returns[cells, None]
        weight = np.maximum(lo, 1e-9)
        n = int(labels.max()) + 1 if len(labels) else 0
        mass = np.bincount(labels, weights=lo, minlength=n)
        wsum = np.bincount(labels, weights=weight, minlength=n)
        center = (
            np.stack(
                [
                    np.bincount(labels, weights=weight * centres[:, a], minlength=n)
                    for a in range(3)
                ],
                axis=1,
            )
            / wsum[:, None]
        )
        spread = np.sqrt(((centres - center[labels]) ** 2).sum(axis=1))
        extent = np.zeros(n)
        np.maximum.at(extent, labels, spread)
        peak = np.full(n, -np.inf)
        np.maximum.at(peak, labels, lo)
        returns = np.bincount(labels, weights=self._returns[cells], minlength=n)
        order = np.argsort(labels, kind="stable")
        bounds = np.cumsum(np.bincount(labels, minlength=n))
        out = []
        for c in pick:
            start = bounds[c - 1] if c > 0 else 0
            members = cells[order[start : bounds[c]]]
            out.append(
                {
                    "cells": members,
                    "component_id": int(self._component[members[0]]),
                    "center_world": center[c],
                    "extent": float(extent[c]),
                    "evidence": float(mass[c]),
                    "confidence": _sigmoid(float(peak[c])),
                    "returns": int(returns[c]),
                }
            )
        return out

    def _update_detections(self) -> None:
        n = self._size
        hot = np.flatnonzero(self._log_odds[:n] > self.cell_threshold)
        previous = self._cell_track
        assigned: list[tuple[np.ndarray, int]] = []
        count, labels = self._cached_clusters(hot, None)
        mass = np.bincount(labels, weights=self._log_odds[hot], minlength=count)
        keep = mass >= self.detection_evidence
        if math.isfinite(self.peak_evidence):
            peak = np.full(count, -np.inf)
            np.maximum.at(peak, labels, self._log_odds[hot])
            keep |= peak >= self.peak_evidence
        strong = hot[keep[labels]]
        count, labels = self._cached_clusters(strong, self.config.link_distance)
        reported: list[Detection] = []
        claimed: set[int] = set()
        for cluster in self._summaries(strong, labels, np.arange(count)):
            cells = cluster.pop("cells")
            # ids these cells had, oldest first; one that split keeps its id in one part only
            old = [int(i) for i in np.unique(previous[cells]) if i >= 0 and int(i) not in claimed]
            if old:
                # the oldest reported id survives a merge (the oldest at all, where none was)
                old.sort(key=lambda i: (not self._tracks[i].accepted, i))
                ident = old[0]
                track = self._tracks[ident]
                for other in old[1:]:
                    track.scans |= self._tracks.pop(other).scans
                claimed.update(old)
            else:
                ident = self._next_id
                self._next_id += 1
                track = self._tracks[ident] = _Track(first_scan=self.n_scans)
                claimed.add(ident)
            if np.any(self._last_scan[cells] == self.n_scans):
                track.scans.add(self.n_scans)
            assigned.append((cells, ident))
            detection = Detection(
                id=ident,
                cells=len(cells),
                scans=len(track.scans),
                first_scan=track.first_scan if track.accepted else self.n_scans,
                **cluster,
            )
            if not track.accepted:
                if self.verifier is not None and not self.verifier(detection):
                    continue
                track.accepted, track.first_scan = True, self.n_scans
            reported.append(detection)
        self._cell_track[self._tracked] = -1
        for cells, ident in assigned:
            self._cell_track[cells] = ident
        self._tracked = np.concatenate([c for c, _ in assigned] or [np.zeros(0, np.int64)])
        self.detections = sorted(reported, key=lambda d: -d.evidence)

    def candidates(self, limit: int) -> list[Detection]:
        """The ``limit`` strongest clusters of cells with positive evidence, reported or not
        (an unreported one has id -1 and first_scan 0; its scans are the most any of its
        cells had)."""
        n = self._size
        warm = np.flatnonzero(self._log_odds[:n] > 0.0)
        count, labels = self._clusters(warm, None)
        mass = np.bincount(labels, weights=self._log_odds[warm], minlength=count)
        top = np.argsort(-mass, kind="stable")[:limit]
        by_id = {d.id: d for d in self.detections}
        out = []
        for cluster in self._summaries(warm, labels, top):
            cells = cluster.pop("cells")
            ids = self._cell_track[cells]
            ids = ids[ids >= 0]
            if len(ids) and int(ids[0]) in by_id:
                out.append(by_id[int(ids[0])])
                continue
            out.append(
                Detection(
                    id=-1,
                    cells=len(cells),
                    scans=int(self._scans[cells].max()),
                    first_scan=0,
                    **cluster,
                )
            )
        return out

    # ------------------------------------------------------------------ summaries
    def component_summary(self, n_components: int) -> dict[str, np.ndarray]:
        """Per component: ``cells`` seen, ``max_log_odds`` (the strongest positive cell
        evidence, 0 where none) and ``detections`` open."""
        cells = np.zeros(n_components, np.int64)
        known = self._component_cells[:n_components]
        cells[: len(known)] = known
        peak = np.zeros(n_components)
        warm = np.flatnonzero(self._log_odds[: self._size] > 0.0)
        if len(warm):
            np.maximum.at(peak, self._component[warm], self._log_odds[warm])
        open_ = np.bincount([d.component_id for d in self.detections], minlength=n_components)[
            :n_components
        ]
        return {"cells": cells, "max_log_odds": peak, "detections": open_}


def _sigmoid(x: float) -> float:
    return 0.5 * (1.0 + math.tanh(0.5 * x))


def logit(p: np.ndarray, limit: float) -> np.ndarray:
    """Log-odds of probabilities ``p``, kept within ``[-limit, limit]``."""
    q = np.clip(np.asarray(p, np.float64), 1e-12, 1.0 - 1e-12)
    odds = np.log(q)
    odds -= np.log1p(np.negative(q, out=q), out=q)
    return np.clip(odds, -limit, limit, out=odds)

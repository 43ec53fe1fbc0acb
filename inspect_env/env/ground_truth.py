"""Ground-truth evaluation of an episode: which damage sites a perfect detector could find.

For evaluation only, never for policies: a noise-free scan from every library viewpoint,
labelled by the oracle, says how many returns each site can get from one look (the segment
rule's need) and whether the map rule finds it from everything the library sees. The env
keeps the answer per episode seed (:class:`FindabilityCache`), so a comparison that replays
the same episodes once per policy scans once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from inspect_env.env.detectors import OracleDetector
from inspect_env.env.evidence import EvidenceConfig, EvidenceMap
from inspect_env.env.scanning import Scanner
from inspect_env.env.task import match_sites
from inspect_env.env.viewpoint_library import ViewpointLibrary
from inspect_env.station import Station

BEST_RETURNS_KEPT = 256
"""Episodes whose findability an env keeps (oldest dropped)."""


@dataclass(frozen=True)
class SiteFindability:
    """Per damage site of one episode, what the whole viewpoint library can give a detector."""

    best_returns: np.ndarray
    """(n_sites,) int64: the most returns one library viewpoint's noise-free scan puts on it."""
    map_found: np.ndarray
    """(n_sites,) bool: the map rule finds it from oracle labels fused over every library scan."""

    def findable(self, finding: str, min_site_returns: int) -> np.ndarray:
        """Ids of the sites findable under ``finding`` (``"map"`` or ``"segment"``)."""
        if finding == "segment":
            return np.flatnonzero(self.best_returns >= min_site_returns)
        return np.flatnonzero(self.map_found)


def scan_every_viewpoint(
    station: Station,
    library: ViewpointLibrary,
    scanner: Scanner,
    evidence: EvidenceConfig,
    min_site_returns: int,
) -> SiteFindability:
    """Scan ``station`` noise-free from every distinct library viewpoint (about 0.3 s).

    Each scan's returns are labelled by the oracle (damage or not) and fused into one
    evidence map, whose detections are matched to the sites by the map rule. The arm is put
    back where it was.
    """
    n_sites = len(station.sites)
    most = np.zeros(n_sites, dtype=np.int64)
    if not n_sites:
        return SiteFindability(most, np.zeros(0, bool))
    oracle = OracleDetector(min_site_returns)
    fused = EvidenceMap.for_detector(evidence, oracle)
    q_now = station.arm_q
    for k, viewpoint in enumerate(library.viewpoints):
        if viewpoint.duplicate_of >= 0:
            continue
        station.set_arm(viewpoint.qpos)
        scan, _ = scanner.scan(station, None, library.nominal_hits(k), library.nominal_samples(k))
        on_site = scan.site_id[scan.site_id >= 0]
        most = np.maximum(most, np.bincount(on_site, minlength=n_sites))
        fused.add_scan(
            scan.points_world,
            scan.component_id,
            np.where(scan.site_id >= 0, 1.0, -1.0) * oracle.detection_evidence,
        )
    station.set_arm(q_now)
    centers = np.array([d.center_world for d in fused.detections]).reshape(-1, 3)
    match = match_sites(centers, station.sites, evidence.match_tolerance)
    return SiteFindability(most, np.isin(np.arange(n_sites), match[match >= 0]))


class FindabilityCache:
    """:class:`SiteFindability` per episode seed, the ``kept`` latest episodes."""

    def __init__(self, kept: int = BEST_RETURNS_KEPT) -> None:
        self.kept = kept
        self._by_seed: dict[int, SiteFindability] = {}

    def get(self, episode_seed: int, compute: Callable[[], SiteFindability]) -> SiteFindability:
        """The episode's findability, computed with ``compute()`` the first time."""
        if episode_seed not in self._by_seed:
            self._by_seed[episode_seed] = compute()
            while len(self._by_seed) > self.kept:
                self._by_seed.pop(next(iter(self._by_seed)))
        return self._by_seed[episode_seed]

    def __len__(self) -> int:
        return len(self._by_seed)

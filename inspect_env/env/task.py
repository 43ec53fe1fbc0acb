"""The task's rules: when a damage site counts as found and what counts as a false alarm.

Two rules, one module; the environment, the oracle detector, ``findable_sites`` and the
evaluation all call these functions.

* ``finding="map"`` (default): a site is **found** when a detection of the evidence map has
  its centre within the site's radius plus ``tolerance`` of the site's centre
  (:func:`match_detections`); a detection that matches no site when it is first reported is
  **one false alarm**, paid once.
* ``finding="segment"`` (the rule of ``InspectStation-v0``, kept for comparison): a site is
  found when one scan puts at least ``min_site_returns`` returns on it and the detector flags
  that component's segment in that scan; a flagged segment with no return on damage is a
  false alarm (:func:`segment_verdict`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from inspect_env.station import DamageSite

FINDING_RULES = ("map", "segment")
"""The ``InspectStationConfig.finding`` values."""

MIN_SITE_RETURNS = 10
"""Default returns on a site that one flagged segment needs under the segment rule
(``InspectStationConfig.min_site_returns``), and the captures' labelling rule
(``CaptureConfig.min_damage_points``): a segment is damaged from this many returns on damage.
A learned detector trained on another value is warned about
(:func:`inspect_env.env.detectors.check_labelling`)."""


def match_detections(
    centers_world: np.ndarray,
    site_centers_world: np.ndarray,
    site_radii: np.ndarray | Sequence[float],
    tolerance: float,
) -> np.ndarray:
    """(D,) the site each detection centre finds (index into the sites), -1 for none.

    A centre finds a site when it lies within the site's radius plus ``tolerance`` of the
    site's centre; where several qualify, the nearest centre-to-centre wins.
    """
    centers = np.asarray(centers_world, dtype=np.float64).reshape(-1, 3)
    site_centers = np.asarray(site_centers_world, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(centers), -1, dtype=np.int64)
    if not len(site_centers) or not len(centers):
        return out
    reach = np.asarray(site_radii, dtype=np.float64).reshape(-1) + tolerance
    dist = np.linalg.norm(centers[:, None, :] - site_centers[None, :, :], axis=2)
    dist[dist > reach[None, :]] = np.inf
    nearest = dist.argmin(axis=1)
    ok = np.isfinite(dist[np.arange(len(centers)), nearest])
    out[ok] = nearest[ok]
    return out


def segment_site_counts(site_id: np.ndarray, n_sites: int) -> np.ndarray:
    """(n_sites,) returns of a segment (or scan) on each damage site."""
    sites = np.asarray(site_id)
    on_damage = sites[sites >= 0]
    return np.bincount(on_damage, minlength=n_sites)[:n_sites] if n_sites else np.zeros(0, int)


@dataclass(frozen=True)
class SegmentVerdict:
    """What the segment rule makes of one scored segment."""

    found: tuple[int, ...]
    """Sites with at least ``min_site_returns`` returns in a flagged segment."""
    false_alarm: bool
    """Flagged, with no return on damage."""


def segment_verdict(
    site_id: np.ndarray, flagged: bool, n_sites: int, min_site_returns: int
) -> SegmentVerdict:
    """The segment rule applied to one segment's returns (``site_id`` per return)."""
    if not flagged:
        return SegmentVerdict((), False)
    counts = segment_site_counts(site_id, n_sites)
    if not counts.any():
        return SegmentVerdict((), True)
    return SegmentVerdict(tuple(int(i) for i in np.flatnonzero(counts >= min_site_returns)), False)


def segment_has_findable_site(site_id: np.ndarray, n_sites: int, min_site_returns: int) -> bool:
    """Some site has enough returns in the segment for the segment rule (the oracle's flag)."""
    counts = segment_site_counts(site_id, n_sites)
    return bool(len(counts) and counts.max() >= min_site_returns)


def site_arrays(sites: Sequence[DamageSite]) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3) centres and (S,) radii of damage sites, for :func:`match_detections`."""
    centers = np.array([s.center_world for s in sites], dtype=np.float64).reshape(-1, 3)
    return centers, np.array([s.radius for s in sites], dtype=np.float64)


def match_sites(
    centers_world: np.ndarray, sites: Sequence[DamageSite], tolerance: float
) -> np.ndarray:
    """(D,) the site each detection centre finds among ``sites`` (:func:`match_detections`)."""
    site_centers, radii = site_arrays(sites)
    return match_detections(centers_world, site_centers, radii, tolerance)


@dataclass(frozen=True)
class MapVerdict:
    """What the map rule makes of the map's detections after one scan."""

    found: tuple[tuple[int, int], ...]
    """``(site id, detection index)`` for each site found for the first time, in detection
    order."""
    false_alarms: tuple[int, ...]
    """Indices of the detections first reported now that match no site (one false alarm each)."""


class FindingTally:
    """One episode's sites found and false alarms under both finding rules.

    Every scan is judged under both rules (``info["by_rule"]``); the env's ``finding`` picks
    which one pays the reward and ends the episode.

    Parameters
    ----------
    sites
        The episode's damage sites (ground truth).
    match_tolerance
        Metres beyond a site's radius that a detection centre may lie (the map rule).
    min_site_returns
        Returns on a site that one flagged segment needs (the segment rule).
    """

    def __init__(
        self, sites: Sequence[DamageSite], match_tolerance: float, min_site_returns: int
    ) -> None:
        self.sites = tuple(sites)
        self.match_tolerance = float(match_tolerance)
        self.min_site_returns = int(min_site_returns)
        self.found: dict[str, set[int]] = {rule: set() for rule in FINDING_RULES}
        """Per rule, the ids of the sites found so far."""
        self.false_alarms: dict[str, int] = dict.fromkeys(FINDING_RULES, 0)
        """Per rule, the false alarms so far."""
        self._judged: dict[int, int] = {}  # detection id -> site matched when first reported

    def judge_map(self, detection_ids: Sequence[int], centers_world: np.ndarray) -> MapVerdict:
        """Judge the map's detections now (ids and centres, in the map's order).

        A detection is judged once, when first reported: matching no site, it is one false
        alarm. A site is found the first time any detection matches it.
        """
        matched = match_sites(centers_world, self.sites, self.match_tolerance)
        found, false = [], []
        for i, (det_id, site_id) in enumerate(zip(detection_ids, matched, strict=True)):
            if det_id not in self._judged:
                self._judged[det_id] = int(site_id)
                if site_id < 0:
                    false.append(i)
            if site_id >= 0 and int(site_id) not in self.found["map"]:
                self.found["map"].add(int(site_id))
                found.append((int(site_id), i))
        self.false_alarms["map"] += len(false)
        return MapVerdict(tuple(found), tuple(false))

    def judge_segment(self, site_id: np.ndarray, flagged: bool) -> SegmentVerdict:
        """Judge one scored segment (``site_id`` per return) under the segment rule.

        Returns the sites it finds for the first time and whether it is a false alarm.
        """
        verdict = segment_verdict(site_id, flagged, len(self.sites), self.min_site_returns)
        new = tuple(sid for sid in verdict.found if sid not in self.found["segment"])
        self.found["segment"].update(new)
        self.false_alarms["segment"] += int(verdict.false_alarm)
        return SegmentVerdict(new, verdict.false_alarm)

    def all_found(self, rule: str) -> bool:
        """Every site found under ``rule`` (never with no sites): the episode terminates."""
        return len(self.sites) > 0 and len(self.found[rule]) == len(self.sites)


def average_precision(evidence: np.ndarray, matched_site: np.ndarray, n_sites: int) -> float:
    """Average precision of detections ranked by ``evidence`` against ``n_sites`` sites.

    A detection is a true positive when it matches a site (``matched_site >= 0``) that no
    stronger detection matched; a second detection of one site counts as a false positive,
    as in object detection. All-point interpolated (the precision envelope); NaN without
    sites, 0 without detections.
    """
    if n_sites == 0:
        return float("nan")
    order = np.argsort(-np.asarray(evidence, dtype=np.float64), kind="stable")
    used: set[int] = set()
    tp = np.zeros(len(order))
    for rank, i in enumerate(order):
        site = int(matched_site[i])
        if site >= 0 and site not in used:
            used.add(site)
            tp[rank] = 1.0
    if not tp.any():
        return 0.0
    hits = np.cumsum(tp)
    precision = hits / np.arange(1, len(tp) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float((envelope * tp).sum() / n_sites)

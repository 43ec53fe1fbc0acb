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


def match_detections(
    centers_world: np.ndarray,
    site_centers_world: np.ndarray,
    site_radii: np.ndarray,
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

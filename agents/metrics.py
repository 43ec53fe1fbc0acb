"""Per-episode figures of merit for scan planning."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from agents.episode import EpisodeRecord
from agents.policies.base import segment_flagged
from inspect_env.env.task import average_precision, match_detections


@dataclass(frozen=True)
class EpisodeMetrics:
    """What the comparison table reports for one episode.

    ``recall`` and the damage AUC are NaN for an episode without damage (nothing to find);
    ``scans_to_all`` is NaN where not every site was found within the budget.
    """

    recall: float
    """Fraction of the damage sites found within the scan budget (the env's finding rule)."""
    recall_segment: float
    """The same under the per-scan segment rule (``v0``'s), counted in the same episodes; an
    episode ends when the env's own rule has found every site, so under the map rule this
    undercounts: compare rules with ``evaluate --finding map,segment`` instead."""
    recall_at_10: float
    """Fraction found within the first 10 scans."""
    findable_recall: float
    """Fraction of the *findable* sites found within the budget: those some library viewpoint
    can find (``env.findable_sites()``); NaN where none is findable or the env does not say."""
    scans_to_all: float
    auc_found: float
    """Mean over scans 1..budget of the fraction of sites found so far (1 = all at once)."""
    auc_coverage: float
    """Mean over scans 1..budget of the station coverage so far."""
    coverage: float
    false_alarms: int
    """False alarms the env counted under its rule (map: detections matching no site when
    first reported; segment: flagged segments with no damage)."""
    false_alarms_segment: int
    """Flagged segments with no damage (the segment rule) in the same episodes."""
    precision: float
    """Fraction of the final detections that match a site; NaN without detections."""
    average_precision: float
    """Average precision of the final detections ranked by evidence against the sites
    (:func:`inspect_env.env.task.average_precision`); NaN without damage."""
    localisation_error: float
    """Median distance (m) from each found site's centre to the nearest final detection
    centre matching it; NaN where none is matched."""
    reported_false_alarms: int
    """Components the policy reports as damaged that carry no found damage."""
    arm_travel: float
    """Total joint travel, radians."""
    motion_time: float
    scans: int

    def to_dict(self) -> dict:
        return asdict(self)


METRIC_NAMES: tuple[str, ...] = tuple(EpisodeMetrics.__dataclass_fields__)


def episode_metrics(episode: EpisodeRecord, damaged_components: set[str]) -> EpisodeMetrics:
    """Figures of one episode.

    Parameters
    ----------
    episode
        The record from :func:`agents.episode.run_episode`.
    damaged_components
        Names of the components that carry damage (ground truth, known to the evaluator only),
        used to score what the policy reported.
    """
    total = episode.total_sites
    found = episode.found_curve()
    cover = episode.coverage_curve()
    if total > 0:
        frac = found / total
        recall = float(frac[-1])
        recall10 = float(frac[min(10, episode.budget)])
        auc_found = float(frac[1:].mean())
        hit = np.flatnonzero(found >= total)
        scans_to_all = float(hit[0]) if len(hit) else float("nan")
    else:
        recall = recall10 = auc_found = scans_to_all = float("nan")
    seg = episode.found_curve_by_rule("segment")
    recall_segment = float(seg[-1] / total) if total > 0 else float("nan")
    detection_figures = _detection_figures(episode)
    findable = set(episode.findable_sites or ())
    findable_recall = (
        len(episode.found_site_ids & findable) / len(findable) if findable else float("nan")
    )
    return EpisodeMetrics(
        recall=recall,
        recall_segment=recall_segment,
        recall_at_10=recall10,
        findable_recall=findable_recall,
        scans_to_all=scans_to_all,
        auc_found=auc_found,
        auc_coverage=float(cover[1:].mean()),
        coverage=float(cover[-1]),
        false_alarms=episode.false_alarms,
        false_alarms_segment=int(
            episode.steps[-1].by_rule.get("segment", {}).get("false_alarms", 0)
            if episode.steps
            else 0
        ),
        **detection_figures,
        reported_false_alarms=len(set(reported_components(episode)) - damaged_components),
        arm_travel=episode.arm_travel,
        motion_time=episode.motion_time,
        scans=episode.scans,
    )


def reported_components(episode: EpisodeRecord) -> list[str]:
    """Components the policy reports as damaged: its own list, or every flagged one."""
    if episode.reported is not None:
        return list(episode.reported)
    flagged = {
        s["component"] for step in episode.steps for s in step.segments if segment_flagged(s)
    }
    return sorted(flagged)


def detection_curves(episode: EpisodeRecord) -> dict[str, np.ndarray]:
    """(budget + 1,) per scan: ``average_precision`` and ``precision`` of the detections
    after each scan (AP 0 and precision NaN before any detection, AP NaN without damage; held
    after the episode ends) and the env's ``false_alarms`` so far."""
    ap = [0.0 if episode.total_sites else np.nan]
    precision = [np.nan]
    for step in episode.steps:
        figures = _detection_figures(episode, step.detections)
        ap.append(figures["average_precision"])
        precision.append(figures["precision"])
    alarms = [0, *(s.false_alarms for s in episode.steps)]
    return {
        "average_precision": _held_curve(ap, episode.budget),
        "precision": _held_curve(precision, episode.budget),
        "false_alarms": _held_curve(alarms, episode.budget),
    }


def _held_curve(values: list, budget: int) -> np.ndarray:
    out = np.asarray(values, dtype=float)[: budget + 1]
    return np.concatenate([out, np.full(budget + 1 - len(out), out[-1])])


def _detection_figures(episode: EpisodeRecord, detections: list[dict] | None = None) -> dict:
    """Precision, average precision and localisation error of ``detections`` (default: the
    final ones)."""
    detections = episode.detections if detections is None else detections
    centers = np.array([d["center_world"] for d in detections], dtype=float).reshape(-1, 3)
    sites = np.array(episode.site_centers, dtype=float).reshape(-1, 3)
    match = match_detections(centers, sites, episode.site_radii, episode.match_tolerance)
    precision = float((match >= 0).mean()) if len(match) else float("nan")
    evidence = np.array([d["evidence"] for d in detections], dtype=float)
    ap = average_precision(evidence, match, len(sites))
    errors = []
    for site in np.unique(match[match >= 0]):
        distance = np.linalg.norm(centers[match == site] - sites[site], axis=1)
        errors.append(distance.min())
    error = float(np.median(errors)) if errors else float("nan")
    return {"precision": precision, "average_precision": ap, "localisation_error": error}
